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


def angular_step(directions: np.ndarray, patch_rays: int = 4000, patch_deg: float = 3.0) -> float:
    """The scan's angular sampling step (radians): the median angle between a scan ray and its
    nearest neighbour, over patches of the scan (the `patch_rays` rays nearest a few sample
    rays, within `patch_deg`), probed at their inner half.

    directions: (M, 3) unit vectors of the scan's returns (the scanner's frame).
    """
    u = np.asarray(directions)
    if len(u) < 3:
        return 0.0
    rng = np.random.default_rng(0)
    centres = u[rng.choice(len(u), min(8, len(u)), replace=False)].astype(np.float64)
    cos = u @ centres.T.astype(u.dtype)  # one pass over the scan
    steps = []
    for j in range(len(centres)):
        idx = np.flatnonzero(cos[:, j] > math.cos(math.radians(patch_deg)))
        if len(idx) > patch_rays:  # a bounded patch: a scan seen from afar crowds into one
            idx = idx[np.argpartition(-cos[idx, j], patch_rays)[:patch_rays]]
        if len(idx) < 3:
            continue
        inner = idx[np.argsort(-cos[idx, j], kind="stable")][: max(len(idx) // 2, 2)]
        # repeated directions (returns that coincide in float32) are one ray: scipy's tree
        # also builds badly on many duplicates
        patch = np.unique(u[idx].astype(np.float64), axis=0)
        if len(patch) < 3:
            continue
        tree = cKDTree(patch, balanced_tree=False)
        d, _ = tree.query(np.unique(u[inner].astype(np.float64), axis=0), k=2)
        steps.append(d[:, 1])
    return float(np.median(np.concatenate(steps))) if steps else 0.0


@dataclass(frozen=True)
class ScanRays:
    """A scan as its rays: points (M, 3) metres in the scanner's frame (the scanner at the
    origin), their unit directions (M, 3) float32 and ranges (M,) float32, and its angular
    step (radians, `angular_step`). Built once per station (`ScanRays.of`)."""

    points: np.ndarray
    directions: np.ndarray
    ranges: np.ndarray
    step_rad: float

    @classmethod
    def of(cls, points: np.ndarray) -> ScanRays:
        pts = np.asarray(points, np.float64)
        p32 = pts.astype(np.float32)  # a direction needs no more, and a 10 M-point scan is big
        r = np.sqrt(np.einsum("ij,ij->i", p32, p32))
        keep = np.flatnonzero(r > 0)
        u, r = p32[keep] / r[keep, None], r[keep]
        return cls(pts, u, r, angular_step(u))


def angular_cells(u: np.ndarray, step: float) -> np.ndarray:
    """(N, 2) int64 (azimuth, elevation) cell indices of unit directions on a `step` grid."""
    az = np.arctan2(u[:, 1], u[:, 0])
    el = np.arcsin(np.clip(u[:, 2], -1.0, 1.0))
    return np.stack([np.floor(az / step), np.floor(el / step)], axis=1).astype(np.int64)


def _keys(cells: np.ndarray) -> np.ndarray:
    off = 1 << (_BITS - 1)
    return ((cells[:, 0] + off) << _BITS) | (cells[:, 1] + off)


def ray_check(points_tls: np.ndarray, scan: ScanRays, tolerance_m: float) -> RayCheck:
    """Classify points (tls frame) against the scan's rays (see the module).

    points_tls: (N, 3) metres, the MEMS points placed in the tls frame by the alignment.
    tolerance_m: how far along a ray a point may lie from where the rays stopped and still be
    explained (a few sigma of both sensors' combined range noise).
    """
    p = np.asarray(points_tls, np.float64)
    step = scan.step_rad
    if len(p) == 0 or step <= 0:
        return RayCheck(0, 0, 0, len(p))
    u, rho = _directions(p)
    # only the scan's rays near the points' directions matter: a cone around them
    axis = u.mean(axis=0)
    axis = axis / max(float(np.linalg.norm(axis)), 1e-12)
    half = float(np.arccos(np.clip(u @ axis, -1.0, 1.0)).max()) + 3 * step
    inside = scan.directions @ axis.astype(np.float32) > math.cos(min(half, math.pi))
    keys = _keys(angular_cells(scan.directions[inside].astype(np.float64), step))
    ranges = scan.ranges[inside].astype(np.float64)
    order = np.argsort(keys, kind="stable")
    keys, ranges = keys[order], ranges[order]
    if len(keys) == 0:
        return RayCheck(0, 0, 0, len(p))
    cell_keys, start = np.unique(keys, return_index=True)
    near = np.minimum.reduceat(ranges, start)
    far = np.maximum.reduceat(ranges, start)
    lo = np.full(len(p), np.inf)
    hi = np.full(len(p), -np.inf)
    cells = angular_cells(u, step)
    for da in (-1, 0, 1):
        for de in (-1, 0, 1):
            k = _keys(cells + np.array([da, de]))
            i = np.minimum(np.searchsorted(cell_keys, k), len(cell_keys) - 1)
            found = cell_keys[i] == k
            lo = np.where(found, np.minimum(lo, near[i]), lo)
            hi = np.where(found, np.maximum(hi, far[i]), hi)
    seen = np.isfinite(lo)
    explained = seen & (rho >= lo - tolerance_m) & (rho <= hi + tolerance_m)
    contradicted = seen & (rho < lo - tolerance_m)
    hidden = seen & (rho > hi + tolerance_m)
    return RayCheck(
        int(explained.sum()), int(contradicted.sum()), int(hidden.sum()), int((~seen).sum())
    )
