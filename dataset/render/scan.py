"""A terrestrial scan seen from its scanner: its angular step, the spacing of its points on
their surfaces, and its range image (`ScanView`: the nearest return per direction, which tells
the space the scanner saw empty from the space it never looked into).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from dataset.errors import RenderError


def spherical(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(range, azimuth in (-pi, pi], elevation) (N,) of points (N, 3), radians; the elevation
    of a point at the origin is 0."""
    r = np.linalg.norm(p, axis=1)
    az = np.arctan2(p[:, 1], p[:, 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        el = np.arcsin(np.clip(p[:, 2] / r, -1.0, 1.0))
    return r, az, np.nan_to_num(el)


def estimate_angular_step(points_tls: np.ndarray, *, cell_deg: float = 0.5) -> float:
    """Mean angular spacing (radians) between the points of a scan, seen from its origin.

    points_tls: (N, 3) metres in the scanner frame (origin = the scanner). The occupied solid
    angle is measured on an azimuth x elevation grid of `cell_deg` cells; the spacing is
    sqrt(solid angle / N) (exact for a uniform grid of directions).
    """
    p = np.asarray(points_tls, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2:
        raise RenderError(f"estimate_angular_step: expected >= 2 points (N, 3), got {p.shape}")
    p = p[np.linalg.norm(p, axis=1) > 0]
    _, az, el = spherical(p)
    cell = math.radians(cell_deg)
    n_az, n_el = math.ceil(2 * math.pi / cell), math.ceil(math.pi / cell)
    ia = np.minimum(((az + math.pi) / cell).astype(np.int64), n_az - 1)
    ie = np.minimum(((el + math.pi / 2) / cell).astype(np.int64), n_el - 1)
    occupied = np.unique(ie * n_az + ia)
    lo = occupied // n_az * cell - math.pi / 2
    solid = cell * (np.sin(np.minimum(lo + cell, math.pi / 2)) - np.sin(lo))
    return float(math.sqrt(solid.sum() / p.shape[0]))


def tls_point_spacing(points_tls: np.ndarray, angular_step_rad: float) -> np.ndarray:
    """Spacing (N,) float32, metres, of each TLS point: its range times the angular step."""
    if not (math.isfinite(angular_step_rad) and angular_step_rad > 0):
        raise RenderError(f"angular step must be positive, got {angular_step_rad}")
    p = np.asarray(points_tls)
    return (np.linalg.norm(p, axis=1) * angular_step_rad).astype(np.float32)


@dataclass(frozen=True)
class ScanView:
    """A scan as its scanner saw it: the nearest range per (elevation, azimuth) cell.

    ranges: (n_el, n_az) float32 metres; inf where the scanner got no return (sky: empty space)
    and NaN in the rows outside the elevation band the scan covers (never looked at). Each cell
    holds the minimum over its 3 x 3 neighbourhood, so a direction counts as seen up to the
    nearest surface around it (conservative at silhouettes and between irregular beams).
    step: cell size, radians; el_min: elevation of the first row's lower edge, radians.
    """

    ranges: np.ndarray
    step: float
    el_min: float

    @classmethod
    def of(cls, points_tls: np.ndarray, step_rad: float) -> ScanView:
        """Bin a scan (N, 3) (metres, scanner frame, origin at the scanner) at `step_rad`."""
        p = np.asarray(points_tls, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
            raise RenderError(f"ScanView: expected points (N, 3), got shape {p.shape}")
        if not (math.isfinite(step_rad) and step_rad > 0):
            raise RenderError(f"ScanView: step must be positive, got {step_rad}")
        r, az, el = spherical(p)
        n_az = max(1, math.ceil(2 * math.pi / step_rad))
        el_min, el_max = float(el.min()), float(el.max())
        n_el = max(1, math.ceil((el_max - el_min) / step_rad) + 1)
        ia = np.minimum(((az + math.pi) / step_rad).astype(np.int64), n_az - 1)
        ie = np.minimum(((el - el_min) / step_rad).astype(np.int64), n_el - 1)
        nearest = np.full(n_el * n_az, np.inf, dtype=np.float32)
        np.minimum.at(nearest, ie * n_az + ia, r.astype(np.float32))
        ranges = ndimage.minimum_filter(
            nearest.reshape(n_el, n_az), size=3, mode=("nearest", "wrap")
        )
        return cls(ranges, float(step_rad), el_min)

    def seen_empty(
        self, points_tls: np.ndarray, *, margin_rel: float = 0.02, margin_m: float = 0.1
    ) -> np.ndarray:
        """Whether points (M, 3) (scanner frame) lie in space the scanner saw empty: in front
        of the nearest surface in their direction (within the margins), or where it got no
        return. Points outside the scanned elevation band are not (unknown space)."""
        r, az, el = spherical(np.asarray(points_tls))
        n_el, n_az = self.ranges.shape
        ia = np.clip(((az + math.pi) / self.step).astype(np.int64), 0, n_az - 1)
        ie_f = np.floor((el - self.el_min) / self.step)
        inside = (ie_f >= 0) & (ie_f < n_el)
        ie = np.clip(ie_f, 0, n_el - 1).astype(np.int64)
        wall = self.ranges[ie, ia]
        return inside & (r <= wall * np.float32(1.0 + margin_rel) + np.float32(margin_m))
