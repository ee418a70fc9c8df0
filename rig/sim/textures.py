"""Procedural textures: integer hashing, value noise and the periodic patterns (bricks, tiles,
window grids, stripes) the materials are made of, all vectorised over (N,) sample arrays.

Every pattern takes a `footprint` (N,) in metres, the size of the surface patch one sample
covers (a camera pixel or the LiDAR beam spot): detail finer than the footprint fades to its mean,
which is what a real pixel or beam integrates, so far surfaces do not alias into noise.
"""

from __future__ import annotations

import numpy as np

_M1 = np.uint32(0x85EBCA6B)
_M2 = np.uint32(0xC2B2AE35)
_K = (np.uint32(0x9E3779B1), np.uint32(0x7FEB352D), np.uint32(0x846CA68B), np.uint32(0x68E31DA4))


def hash_u32(*ints: np.ndarray, seed: int = 0) -> np.ndarray:
    """A well-mixed uint32 hash of integer lattice coordinates (broadcast arrays) and a seed."""
    h = np.full(
        np.broadcast_shapes(*(np.shape(a) for a in ints)),
        (seed * 0x27D4EB2F + 1) & 0xFFFFFFFF,
        np.uint32,
    )
    for k, a in zip(_K, ints):
        h = h ^ (np.asarray(a, np.int64).astype(np.uint32) * k)
        h = (h << np.uint32(13)) | (h >> np.uint32(19))
        h = h * np.uint32(5) + np.uint32(0xE6546B64)
    # murmur3's finaliser: every input bit reaches every output bit
    h ^= h >> np.uint32(16)
    h *= _M1
    h ^= h >> np.uint32(13)
    h *= _M2
    h ^= h >> np.uint32(16)
    return h


def hash_unit(*ints: np.ndarray, seed: int = 0) -> np.ndarray:
    """`hash_u32` mapped to floats in [0, 1)."""
    return hash_u32(*ints, seed=seed).astype(np.float32) * np.float32(1.0 / 4294967296.0)


def _smooth(t: np.ndarray) -> np.ndarray:
    return t * t * (3.0 - 2.0 * t)


def value_noise2(u: np.ndarray, v: np.ndarray, seed: int = 0) -> np.ndarray:
    """Smooth value noise in [0, 1] on a unit lattice of the plane (u, v)."""
    iu, iv = np.floor(u), np.floor(v)
    fu, fv = _smooth(u - iu), _smooth(v - iv)
    iu, iv = iu.astype(np.int64), iv.astype(np.int64)
    a = hash_unit(iu, iv, seed=seed)
    b = hash_unit(iu + 1, iv, seed=seed)
    c = hash_unit(iu, iv + 1, seed=seed)
    d = hash_unit(iu + 1, iv + 1, seed=seed)
    return (a + (b - a) * fu) * (1.0 - fv) + (c + (d - c) * fu) * fv


def fbm2(
    u: np.ndarray,
    v: np.ndarray,
    footprint: np.ndarray,
    *,
    scale: float,
    octaves: int = 3,
    seed: int = 0,
) -> np.ndarray:
    """Fractal value noise in about [-1, 1] with features of `scale` metres and finer octaves.

    Octaves whose feature size is below the footprint fade out (their mean is 0).
    """
    out = np.zeros(np.shape(u), np.float32)
    amp, freq, norm = 1.0, 1.0 / scale, 0.0
    for k in range(octaves):
        w = np.clip(1.5 - footprint * freq * 2.0, 0.0, 1.0)
        out += (amp * w) * (2.0 * value_noise2(u * freq, v * freq, seed=seed + 101 * k) - 1.0)
        norm += amp
        amp *= 0.5
        freq *= 2.0
    return out / norm


def detail_weight(footprint: np.ndarray, feature_m: float) -> np.ndarray:
    """How much of a pattern with features of `feature_m` metres survives a footprint: 1 for a
    footprint well below the feature, falling to 0 once the footprint is twice as large."""
    return np.clip(2.0 - footprint / (0.5 * feature_m), 0.0, 1.0)


def bricks(
    u: np.ndarray, v: np.ndarray, footprint: np.ndarray, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Running-bond brickwork (0.24 x 0.075 m bricks, 1 cm joints) on facade coordinates.

    Returns (mortar weight in [0, 1], per-brick random value in [0, 1)).
    """
    row = np.floor(v / 0.075)
    uu = u / 0.25 + 0.5 * (row.astype(np.int64) & 1)
    col = np.floor(uu)
    fu = (uu - col) * 0.25
    fv = v - row * 0.075
    joint = (np.minimum(fu, 0.25 - fu) < 0.005) | (np.minimum(fv, 0.075 - fv) < 0.005)
    mortar = joint.astype(np.float32)
    w = detail_weight(footprint, 0.075)
    # unresolved: the joints' area share (about 20 %) blends in as mortar
    mortar = w * mortar + (1.0 - w) * 0.2
    rnd = hash_unit(col.astype(np.int64), row.astype(np.int64), seed=seed)
    return mortar, w * rnd + (1.0 - w) * 0.5


def tiles(
    u: np.ndarray, v: np.ndarray, footprint: np.ndarray, size: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Square paving tiles of `size` metres with 6 mm joints: (joint weight, per-tile random)."""
    cu, cv = np.floor(u / size), np.floor(v / size)
    fu, fv = u - cu * size, v - cv * size
    joint = ((np.minimum(fu, size - fu) < 0.003) | (np.minimum(fv, size - fv) < 0.003)).astype(
        np.float32
    )
    w = detail_weight(footprint, size * 0.5)
    share = 4 * 0.003 / size
    rnd = hash_unit(cu.astype(np.int64), cv.astype(np.int64), seed=seed)
    return w * joint + (1.0 - w) * share, w * rnd + (1.0 - w) * 0.5


def grid_cells(
    u: np.ndarray,
    v: np.ndarray,
    footprint: np.ndarray,
    cell_u: float,
    cell_v: float,
    fill_u: float,
    fill_v: float,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """A regular grid of rectangles (e.g. windows painted on a far building): each cell of
    cell_u x cell_v metres holds a centred rectangle of fill_u x fill_v metres.

    Returns (inside weight in [0, 1], per-cell random value in [0, 1)).
    """
    cu, cv = np.floor(u / cell_u), np.floor(v / cell_v)
    fu = np.abs(u - (cu + 0.5) * cell_u)
    fv = np.abs(v - (cv + 0.5) * cell_v)
    inside = ((fu < 0.5 * fill_u) & (fv < 0.5 * fill_v)).astype(np.float32)
    w = detail_weight(footprint, min(fill_u, fill_v, cell_u - fill_u, cell_v - fill_v) * 2.0)
    share = (fill_u * fill_v) / (cell_u * cell_v)
    rnd = hash_unit(cu.astype(np.int64), cv.astype(np.int64), seed=seed)
    return w * inside + (1.0 - w) * share, w * rnd + (1.0 - w) * 0.5


def band(x: np.ndarray, centre: float, width: float, footprint: np.ndarray) -> np.ndarray:
    """Coverage in [0, 1] of a straight stripe of `width` around `centre`, antialiased over the
    footprint (a box filter of the footprint's width)."""
    half = 0.5 * width
    f = np.maximum(footprint, 1e-4)
    overlap = np.minimum(x + 0.5 * f, centre + half) - np.maximum(x - 0.5 * f, centre - half)
    return np.clip(overlap / f, 0.0, 1.0)


def dashes(x: np.ndarray, period: float, on: float, offset: float = 0.0) -> np.ndarray:
    """1 on the first `on` metres of every `period` along x, else 0 (dashed lines)."""
    return (np.mod(x - offset, period) < on).astype(np.float32)


def planar_coords(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """2D texture coordinates (u, v) of points on surfaces: the two world axes most nearly in the
    surface plane (x, y on ground-like faces; along-wall and z on walls). Metres."""
    a = np.abs(normals)
    up = a[:, 2] >= np.maximum(a[:, 0], a[:, 1])
    facing_x = a[:, 0] > a[:, 1]
    u = np.where(up, points[:, 0], np.where(facing_x, points[:, 1], points[:, 0]))
    v = np.where(up, points[:, 1], points[:, 2])
    return u.astype(np.float64), v.astype(np.float64)
