"""Materials of the simulated street: for every surface sample, its visible albedo (linear RGB,
what the camera sees) and its near-infrared reflectance (what the Tele-15 at 905 nm and the
VZ-2000 measure), both in [0, 1].

The two differ the way they do on real surfaces: foliage and grass are dark green in the visible
but bright in the near infrared, glass and tyres are dark in both, lane paint is bright in both,
traffic signs are retro-reflective (Livox reflectivity above 150).

`MATERIALS` is the explicit registry, name -> Material; a scene part names its material.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rig.sim import textures as tx


@dataclass(frozen=True)
class Surface:
    """Surface samples of one material.

    points: (N, 3) float64, metres, world frame (mover frame for moving objects, so that their
    texture moves with them). normals: (N, 3) float32, unit, facing the viewer. footprint: (N,)
    metres covered by one sample. tint: (N, 3) per-object colour. variant: (N,) int per-object
    style. instance: (N,) int object id (seeds per-object patterns).
    """

    points: np.ndarray
    normals: np.ndarray
    footprint: np.ndarray
    tint: np.ndarray
    variant: np.ndarray
    instance: np.ndarray


@dataclass(frozen=True)
class RoadMarkings:
    """Where the paint is on the road (world frame, x along the street, y left)."""

    centre_dash_m: tuple[float, float]  # (period, painted length) of the dashed centre line
    edge_y: tuple[float, ...]  # solid lines at these |y|
    zebra_x: tuple[float, ...]  # start x of 4 m wide zebra crossings
    line_width: float = 0.12


Albedo = Callable[[Surface, RoadMarkings], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class Material:
    name: str
    albedo: Albedo
    glass: bool = False  # the camera adds a sky reflection
    retro: bool = False  # retro-reflector: Livox reflectivity 151..255


def _lum(rgb: np.ndarray) -> np.ndarray:
    return np.einsum("ij,j->i", rgb, np.array([0.2126, 0.7152, 0.0722], np.float32))


def _mix(a, b, w):
    w = np.asarray(w, np.float32)[:, None] if np.ndim(w) == 1 else w
    return a * (1.0 - w) + b * w


def _const(rgb, n) -> np.ndarray:
    return np.broadcast_to(np.asarray(rgb, np.float32), (n, 3)).copy()


def _asphalt(s: Surface, m: RoadMarkings):
    x, y = s.points[:, 0], s.points[:, 1]
    n = len(x)
    noise = tx.fbm2(x, y, s.footprint, scale=2.0, octaves=4, seed=11)
    patches = tx.fbm2(x, y, s.footprint, scale=15.0, octaves=2, seed=12)
    g = 0.085 * (1.0 + 0.22 * noise + 0.25 * patches)
    rgb = _const((1.0, 1.0, 1.06), n) * g[:, None]
    nir = 0.11 * (1.0 + 0.15 * noise + 0.2 * patches)
    period, on = m.centre_dash_m
    paint = tx.band(y, 0.0, m.line_width, s.footprint) * tx.dashes(x, period, on)
    for ey in m.edge_y:
        paint = np.maximum(paint, tx.band(np.abs(y), ey, m.line_width, s.footprint))
    for zx in m.zebra_x:
        inside = (x >= zx) & (x < zx + 4.0)
        stripes = tx.band(np.mod(y, 1.0), 0.5, 0.5, s.footprint)
        paint = np.maximum(paint, inside * stripes)
    wear = 0.85 + 0.15 * tx.value_noise2(x * 3.0, y * 3.0, seed=13)
    paint = paint * wear
    rgb = _mix(rgb, _const((0.72, 0.72, 0.70), n), paint)
    nir = nir * (1.0 - paint) + 0.65 * paint
    return rgb, nir


def _concrete(s: Surface, m: RoadMarkings):
    u, v = tx.planar_coords(s.points, s.normals)
    noise = tx.fbm2(u, v, s.footprint, scale=0.8, octaves=3, seed=21)
    g = (0.42 * (1.0 + 0.12 * noise))[:, None]
    return _const((1.0, 0.98, 0.95), len(u)) * g * s.tint, 0.42 * (1.0 + 0.1 * noise)


def _pavers(s: Surface, m: RoadMarkings):
    x, y = s.points[:, 0], s.points[:, 1]
    joint = np.empty(len(x), np.float32)
    rnd = np.empty(len(x), np.float32)
    for variant, size in ((0, 0.3), (1, 0.4)):
        sel = (s.variant != 0) if variant else (s.variant == 0)
        if sel.any():
            joint[sel], rnd[sel] = tx.tiles(x[sel], y[sel], s.footprint[sel], size, seed=31)
    base = 0.34 * (0.85 + 0.3 * rnd) * (1.0 - 0.5 * joint)
    rgb = s.tint * base[:, None]
    return rgb, 0.36 * (0.85 + 0.3 * rnd) * (1.0 - 0.4 * joint)


def _grass(s: Surface, m: RoadMarkings):
    u, v = s.points[:, 0], s.points[:, 1]
    noise = tx.fbm2(u, v, s.footprint, scale=3.0, octaves=3, seed=41)
    dry = np.clip(0.5 + 0.8 * tx.fbm2(u, v, s.footprint, scale=40.0, octaves=2, seed=42), 0, 1)
    green = _const((0.07, 0.14, 0.04), len(u))
    brown = _const((0.16, 0.13, 0.07), len(u))
    rgb = _mix(green, brown, dry) * (1.0 + 0.3 * noise)[:, None]
    return rgb, (0.42 - 0.12 * dry) * (1.0 + 0.2 * noise)


def _terrain(s: Surface, m: RoadMarkings):
    rgb, nir = _grass(s, m)
    u, v = s.points[:, 0], s.points[:, 1]
    rock = np.clip(2.0 * tx.fbm2(u, v, s.footprint, scale=60.0, octaves=2, seed=43), 0, 1)
    rgb = _mix(rgb, _const((0.3, 0.28, 0.25), len(u)), rock)
    return rgb, nir * (1.0 - rock) + 0.3 * rock


def _wall(s: Surface, m: RoadMarkings):
    """Facades: variant 0 brick, 1 plaster, 2 concrete panels; the tint is the building's colour."""
    u, v = tx.planar_coords(s.points, s.normals)
    n = len(u)
    rgb = np.empty((n, 3), np.float32)
    nir = np.empty(n, np.float32)
    brick = s.variant == 0
    if brick.any():
        mortar, rnd = tx.bricks(u[brick], v[brick], s.footprint[brick], seed=51)
        col = s.tint[brick] * (0.8 + 0.4 * rnd)[:, None]
        rgb[brick] = _mix(col, _const((0.55, 0.53, 0.5), int(brick.sum())), mortar)
        nir[brick] = (0.45 + 0.1 * rnd) * (1.0 - mortar) + 0.5 * mortar
    plaster = s.variant == 1
    if plaster.any():
        noise = tx.fbm2(u[plaster], v[plaster], s.footprint[plaster], scale=1.5, seed=52)
        grime = np.clip(1.0 - 0.04 * v[plaster], 0.75, 1.0)
        rgb[plaster] = s.tint[plaster] * ((1.0 + 0.08 * noise) * grime)[:, None]
        nir[plaster] = 0.62 * (1.0 + 0.06 * noise) * grime
    panel = s.variant >= 2
    if panel.any():
        joint, rnd = tx.tiles(u[panel], v[panel], s.footprint[panel], 1.5, seed=53)
        rgb[panel] = s.tint[panel] * ((0.9 + 0.15 * rnd) * (1.0 - 0.6 * joint))[:, None]
        nir[panel] = 0.5 * (0.9 + 0.15 * rnd) * (1.0 - 0.5 * joint)
    return rgb, nir


def _glass(s: Surface, m: RoadMarkings):
    u, v = tx.planar_coords(s.points, s.normals)
    curtain = tx.value_noise2(u * 0.7, v * 0.2, seed=61)  # curtains / interiors behind the panes
    rgb = _const((0.035, 0.04, 0.05), len(u)) * (0.6 + 0.9 * curtain)[:, None]
    return rgb, 0.04 + 0.05 * curtain


def _trim(s: Surface, m: RoadMarkings):
    u, v = tx.planar_coords(s.points, s.normals)
    noise = tx.fbm2(u, v, s.footprint, scale=0.5, octaves=2, seed=71)
    g = (1.0 + 0.06 * noise)[:, None]
    return _const((0.66, 0.64, 0.6), len(u)) * g * s.tint, 0.62 * (1.0 + 0.05 * noise)


def _metal(s: Surface, m: RoadMarkings):
    return _const((0.28, 0.29, 0.3), len(s.points)) * s.tint, np.full(
        len(s.points), 0.3, np.float32
    )


def _sign(s: Surface, m: RoadMarkings):
    # a blue sign face of retro-reflective sheeting (Livox reflectivity above 150)
    return _const((0.1, 0.25, 0.65), len(s.points)) * s.tint, np.full(
        len(s.points), 0.9, np.float32
    )


def _bark(s: Surface, m: RoadMarkings):
    u, v = tx.planar_coords(s.points, s.normals)
    noise = tx.fbm2(u * 4.0, v, s.footprint, scale=0.3, octaves=2, seed=81)
    return _const((0.18, 0.13, 0.09), len(u)) * (1.0 + 0.3 * noise)[:, None], 0.33 * (
        1.0 + 0.2 * noise
    )


def _foliage(s: Surface, m: RoadMarkings):
    p = s.points
    noise = tx.fbm2(
        p[:, 0] + p[:, 2], p[:, 1] - p[:, 2], s.footprint, scale=0.4, octaves=3, seed=91
    )
    clumps = tx.value_noise2(p[:, 0] * 1.3 + p[:, 2], p[:, 1] * 1.3, seed=92)
    g = (0.7 + 0.35 * noise + 0.35 * clumps)[:, None]
    return s.tint * g, 0.48 * (0.8 + 0.2 * noise + 0.2 * clumps)


def _paint(s: Surface, m: RoadMarkings):
    return s.tint.copy(), 0.06 + 0.6 * _lum(s.tint)


def _dark(rgb: tuple[float, float, float], nir: float) -> Albedo:
    def albedo(s: Surface, m: RoadMarkings):
        n = len(s.points)
        return _const(rgb, n), np.full(n, nir, np.float32)

    return albedo


def _far_building(s: Surface, m: RoadMarkings):
    """Tall distant buildings: curtain walls painted as a window grid on the box faces."""
    u, v = tx.planar_coords(s.points, s.normals)
    wall = s.normals[:, 2] < 0.7
    inside, rnd = tx.grid_cells(u, v, s.footprint, 2.0, 3.6, 1.3, 2.2, seed=101)
    inside = inside * wall
    frame = s.tint
    pane = _const((0.05, 0.06, 0.08), len(u)) * (0.7 + 0.8 * rnd)[:, None]
    rgb = _mix(frame, pane, inside)
    nir = 0.5 * (1.0 - inside) + (0.05 + 0.05 * rnd) * inside
    return rgb, nir


def _tower(s: Surface, m: RoadMarkings):
    z = s.points[:, 2]
    stripes = (np.floor(z / 12.0).astype(np.int64) & 1) * (s.variant == 1)
    w = tx.detail_weight(s.footprint, 12.0)
    red = stripes * w + (1.0 - w) * 0.5 * (s.variant == 1)
    rgb = _mix(_const((0.6, 0.6, 0.58), len(z)), _const((0.55, 0.08, 0.05), len(z)), red)
    return rgb, 0.5 - 0.1 * red


MATERIALS: dict[str, Material] = {
    m.name: m
    for m in (
        Material("asphalt", _asphalt),
        Material("concrete", _concrete),
        Material("pavers", _pavers),
        Material("grass", _grass),
        Material("terrain", _terrain),
        Material("wall", _wall),
        Material("glass", _glass, glass=True),
        Material("trim", _trim),
        Material("metal", _metal),
        Material("sign", _sign, retro=True),
        Material("bark", _bark),
        Material("foliage", _foliage),
        Material("paint", _paint),
        Material("car_glass", _dark((0.02, 0.025, 0.03), 0.05), glass=True),
        Material("tyre", _dark((0.03, 0.03, 0.03), 0.04)),
        Material("far_building", _far_building),
        Material("tower", _tower),
    )
}


def albedo(
    material: str, surface: Surface, markings: RoadMarkings
) -> tuple[np.ndarray, np.ndarray]:
    """(rgb (N, 3), nir (N,)) float32 in [0, 1] of surface samples of one material."""
    rgb, nir = MATERIALS[material].albedo(surface, markings)
    return (
        np.clip(np.asarray(rgb, np.float32), 0.0, 1.0),
        np.clip(np.asarray(nir, np.float32), 0.0, 1.0),
    )
