"""What a terrestrial scan can show about an alignment, ray by ray: the scanner sent a ray in
every direction of its grid and measured where it stopped. A MEMS point placed by the
alignment (tls frame, the scanner at the origin) is

  explained     where the rays around its direction stopped (within the sensors' noise),
  contradicted  nearer than all of them: the scanner saw through the place it claims,
  hidden        farther than all of them: something nearer blocks the scanner's view of it,
  unseen        in a direction where the scan has no return (sky, beyond its range, outside
                its field of view).

The rays "around" a direction are those of its cell and the 8 neighbouring cells of the scan's
own angular grid (`angular_step`, measured from the scan): the span of their ranges carries
the surface's slope between samples, so a coarse scan of a street at grazing angles explains
its points as well as a dense one. A correct alignment explains nearly every point the
scanner could see, whatever the scan's density; only moving objects, vegetation and thin
structures between the rays contradict it. A wrong one (another street, a pose off by a
degree) is contradicted wherever the scanner saw through its points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

_BITS = 31  # per angular cell index (more than 2^31 cells per turn is never needed)


@dataclass(frozen=True)
class RayCheck:
    """Counts of MEMS points by what the scan's rays say about them (see the module)."""

    explained: int
    contradicted: int
    hidden: int
    unseen: int

    @property
    def consistency(self) -> float:
        """explained / (explained + contradicted): of the points the scanner's rays pass or
        stop at, the fraction where they stop (0 when none)."""
        seen = self.explained + self.contradicted
        return self.explained / seen if seen else 0.0

    @property
    def explained_fraction(self) -> float:
        total = self.explained + self.contradicted + self.hidden + self.unseen
        return self.explained / total if total else 0.0


def _directions(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r = np.linalg.norm(points, axis=1)
    return points / np.maximum(r, 1e-12)[:, None], r


def angular_step(scan_tls: np.ndarray, sample: int = 2000, patch_deg: float = 3.0) -> float:
    """The scan's angular sampling step (radians): the median angle between a scan point and
    its nearest neighbour in direction, over a patch of the scan around a few sample rays.

    scan_tls: (M, 3) metres, the scanner's frame (the scanner at the origin).
    """
    u, r = _directions(np.asarray(scan_tls, np.float64))
    u = u[r > 0]
    if len(u) < 3:
        return 0.0
    rng = np.random.default_rng(0)
    centres = u[rng.choice(len(u), min(8, len(u)), replace=False)]
    cos = math.cos(math.radians(patch_deg))
    steps = []
    for c in centres:
        patch = u[u @ c > cos]
        if len(patch) < 3:
            continue
        tree = cKDTree(patch)
        probe = patch[rng.choice(len(patch), min(sample // 8, len(patch)), replace=False)]
        d, _ = tree.query(probe, k=2)
        steps.append(d[:, 1])
    return float(np.median(np.concatenate(steps))) if steps else 0.0


def _cells(u: np.ndarray, step: float) -> np.ndarray:
    """(N, 2) int64 (azimuth, elevation) cell indices of unit directions on a `step` grid."""
    az = np.arctan2(u[:, 1], u[:, 0])
    el = np.arcsin(np.clip(u[:, 2], -1.0, 1.0))
    return np.stack([np.floor(az / step), np.floor(el / step)], axis=1).astype(np.int64)


def _keys(cells: np.ndarray) -> np.ndarray:
    off = 1 << (_BITS - 1)
    return ((cells[:, 0] + off) << _BITS) | (cells[:, 1] + off)


def ray_check(
    points_tls: np.ndarray, scan_tls: np.ndarray, step_rad: float, tolerance_m: float
) -> RayCheck:
    """Classify points (tls frame) against the scan's rays (see the module).

    points_tls: (N, 3) metres, the MEMS points placed in the tls frame by the alignment.
    scan_tls: (M, 3) metres, the scan (scanner at the origin). step_rad: its angular step
    (`angular_step`). tolerance_m: how far along a ray a point may lie from where the rays
    stopped and still be explained (a few sigma of both sensors' combined range noise).
    """
    p = np.asarray(points_tls, np.float64)
    if len(p) == 0 or step_rad <= 0:
        return RayCheck(0, 0, 0, len(p))
    u, rho = _directions(p)
    # only the scan's rays near the points' directions matter: a cone around them
    axis = u.mean(axis=0)
    axis = axis / max(float(np.linalg.norm(axis)), 1e-12)
    half = float(np.arccos(np.clip(u @ axis, -1.0, 1.0)).max()) + 3 * step_rad
    scan = np.asarray(scan_tls, np.float64)
    us, rs = _directions(scan)
    inside = (us @ axis > math.cos(min(half, math.pi))) & (rs > 0)
    keys = _keys(_cells(us[inside], step_rad))
    ranges = rs[inside]
    order = np.argsort(keys, kind="stable")
    keys, ranges = keys[order], ranges[order]
    cell_keys, start = np.unique(keys, return_index=True)
    near = np.minimum.reduceat(ranges, start) if len(ranges) else np.zeros(0)
    far = np.maximum.reduceat(ranges, start) if len(ranges) else np.zeros(0)
    lo = np.full(len(p), np.inf)
    hi = np.full(len(p), -np.inf)
    cells = _cells(u, step_rad)
    for da in (-1, 0, 1):
        for de in (-1, 0, 1):
            k = _keys(cells + np.array([da, de]))
            i = np.clip(np.searchsorted(cell_keys, k), 0, max(len(cell_keys) - 1, 0))
            found = cell_keys[i] == k if len(cell_keys) else np.zeros(len(k), bool)
            lo = np.where(found, np.minimum(lo, near[i] if len(near) else lo), lo)
            hi = np.where(found, np.maximum(hi, far[i] if len(far) else hi), hi)
    seen = np.isfinite(lo)
    explained = seen & (rho >= lo - tolerance_m) & (rho <= hi + tolerance_m)
    contradicted = seen & (rho < lo - tolerance_m)
    hidden = seen & (rho > hi + tolerance_m)
    return RayCheck(
        int(explained.sum()), int(contradicted.sum()), int(hidden.sum()), int((~seen).sum())
    )
