"""The procedural urban street every simulated sensor looks at, different for every seed.

World frame (see `rig.geometry`): x along the street (the drive direction), y to the left, z up,
metres; origin on the road's centre line at the start of the drive, the road surface at z = 0.

The street: a two-lane road with dashed centre line, edge lines, zebra crossings and optional
parking strips; kerbs and paved sidewalks; building facades on both sides with recessed windows,
sills, cornices, pilasters, balconies and arcades (depth relief, so that ICP on them is well
conditioned); street lights, traffic signs, trees and parked cars. Beyond the built-up part the
road runs on into open land with far structures from ~100 m out to ~1 km along the street axis
(tall buildings, towers, a range of hills), so that the LiDAR's range limit matters. There is no
sky geometry: rays that miss everything have no return.

Moving cars (`Mover`) are separate: each is a mesh in its own frame plus a straight constant-speed
track, so that each sensor sees it where it is at that sensor's own time stamp.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import ClassVar

import numpy as np

from rig.sim.materials import RoadMarkings
from rig.sim.meshes import (
    CarShape,
    Part,
    PartBuilder,
    add_car,
    add_lamp_post,
    add_sign,
    add_tree,
    heightfield,
    pose2d,
)

FAR_END_X = 1400.0  # the open land and the hills end here
TERRAIN_START_X = 560.0


@dataclass(frozen=True)
class Street:
    """The street's layout numbers (metres, world frame)."""

    x_start: float  # built-up part from x_start to x_end
    x_end: float
    lane_width: float
    road_half_width: float  # kerb line at |y| = road_half_width
    parking: tuple[bool, bool]  # (right, left) parking strips
    kerb_height: float
    sidewalk_width: float

    @property
    def ego_lane_y(self) -> float:
        return -0.5 * self.lane_width

    @property
    def oncoming_lane_y(self) -> float:
        return 0.5 * self.lane_width

    def ground_z(self, y: np.ndarray) -> np.ndarray:
        """Ground height at lateral position y inside the built-up part (road or sidewalk)."""
        return np.where(np.abs(y) > self.road_half_width, self.kerb_height, 0.0)


@dataclass(frozen=True)
class Mover:
    """A moving object: parts in its own frame (x forward, y left, z up, origin on the ground at
    its centre) on a straight track: at time t it is at origin + speed (t - t0) heading."""

    name: str
    parts: tuple[Part, ...]
    origin: tuple[float, float, float]
    yaw: float  # heading, radians about z
    speed_mps: float
    t0_ns: int
    radius: float  # bounding sphere around position + (0, 0, centre_height)
    centre_height: float

    @property
    def R_world_mover(self) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def positions(self, t_ns: np.ndarray) -> np.ndarray:
        """(N, 3) float64 world positions of the mover's origin at times t_ns (N,) int64."""
        dt = (np.asarray(t_ns, np.int64) - self.t0_ns).astype(np.float64) * 1e-9
        heading = self.R_world_mover[:, 0]
        return np.asarray(self.origin) + (self.speed_mps * dt)[:, None] * heading


@dataclass(frozen=True)
class Scene:
    """Static parts (world frame), movers, road paint, sun direction, and the footprints
    (xmin, ymin, xmax, ymax) of everything a tripod cannot stand in."""

    street: Street
    parts: tuple[Part, ...]
    markings: RoadMarkings
    sun: np.ndarray  # (3,) unit vector towards the sun, world frame
    obstacles: np.ndarray  # (M, 4)
    movers: tuple[Mover, ...] = ()
    far_objects: tuple[dict, ...] = field(default=())  # kind, x, y, height beyond the street

    @property
    def n_triangles(self) -> int:
        return sum(p.n_faces for p in self.parts)

    def with_movers(self, movers: tuple[Mover, ...]) -> Scene:
        return replace(self, movers=tuple(movers))


# --- the street ----------------------------------------------------------------------------------


class _Builders(dict):
    """One PartBuilder per class name, created on first use."""

    MATERIAL: ClassVar[dict[str, str]] = {
        "road": "asphalt",
        "kerb": "concrete",
        "sidewalk": "pavers",
        "ground": "grass",
        "terrain": "terrain",
        "facade": "wall",
        "window": "glass",
        "trim": "trim",
        "pole": "metal",
        "sign": "sign",
        "trunk": "bark",
        "crown": "foliage",
        "car": "paint",
        "car_window": "car_glass",
        "tyre": "tyre",
        "far_building": "far_building",
        "tower": "tower",
    }

    def __missing__(self, name: str) -> PartBuilder:
        b = PartBuilder(name, self.MATERIAL[name])
        self[name] = b
        return b


_WALL_TINTS = {
    0: [(0.48, 0.2, 0.13), (0.55, 0.27, 0.17), (0.42, 0.24, 0.2), (0.6, 0.42, 0.3)],  # brick
    1: [
        (0.78, 0.72, 0.6),
        (0.72, 0.62, 0.5),
        (0.7, 0.7, 0.68),
        (0.8, 0.66, 0.45),
        (0.62, 0.68, 0.7),
    ],
    2: [(0.55, 0.55, 0.53), (0.48, 0.47, 0.45), (0.62, 0.6, 0.56)],  # concrete panels
}
_CAR_TINTS = [
    (0.6, 0.6, 0.62), (0.05, 0.05, 0.06), (0.75, 0.75, 0.74), (0.5, 0.04, 0.03),
    (0.05, 0.12, 0.35), (0.3, 0.3, 0.32), (0.12, 0.25, 0.14), (0.7, 0.55, 0.1),
]  # fmt: skip


def build_street(
    rng: np.random.Generator, length_m: float, clear_x: tuple[float, ...] = ()
) -> Scene:
    """A new street with `length_m` of built-up frontage ahead of the origin (static parts only;
    `with_movers` adds the traffic). The parking strips stay free from 4 m before to 9 m after
    each x in `clear_x` (the stations: room for the scanner's tripod)."""
    lane = rng.uniform(3.0, 3.5)
    parking = (bool(rng.random() < 0.7), bool(rng.random() < 0.6))
    if not any(parking):
        parking = (True, False)
    half = lane + 2.2 * max(parking)  # keep the road symmetric: both kerbs at the same |y|
    street = Street(
        x_start=-50.0,
        x_end=float(length_m),
        lane_width=float(lane),
        road_half_width=float(half),
        parking=parking,
        kerb_height=float(rng.uniform(0.11, 0.16)),
        sidewalk_width=float(rng.uniform(2.8, 4.5)),
    )
    b = _Builders()
    obstacles: list[tuple[float, float, float, float]] = []
    _ground(b, street)
    for side in (-1, 1):
        _buildings(b, rng, street, side, obstacles)
        _street_furniture(b, rng, street, side, obstacles)
        _parked_cars(b, rng, street, side, obstacles, clear_x)
    far = _far_structures(b, rng, street)
    zebras = tuple(
        float(x) for x in rng.uniform(street.x_start + 20, street.x_end - 10, rng.integers(1, 3))
    )
    markings = RoadMarkings(
        centre_dash_m=(6.0, 3.0),
        edge_y=(lane,) if max(parking) else (half - 0.3,),
        zebra_x=zebras,
    )
    elev = np.radians(rng.uniform(25.0, 55.0))
    azim = rng.uniform(0, 2 * np.pi)
    sun = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    parts = tuple(bld.build() for name, bld in sorted(b.items()) if not bld.empty)
    return Scene(
        street, parts, markings, sun, np.array(obstacles, np.float64).reshape(-1, 4), (), far
    )


def _tiled(
    b: PartBuilder, obj: int, x0: float, x1: float, y0: float, y1: float, z: float, tile: float
):
    """A horizontal rectangle cut into tiles of at most `tile` metres: long thin triangles
    spanning the whole scene would slow every ray's BVH traversal."""
    xs = np.linspace(x0, x1, max(2, int(np.ceil(abs(x1 - x0) / tile)) + 1))
    ys = np.linspace(y0, y1, max(2, int(np.ceil(abs(y1 - y0) / tile)) + 1))
    X, Y = np.meshgrid(xs[:-1], ys[:-1], indexing="ij")
    o = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], axis=1)
    du = np.array([xs[1] - xs[0], 0.0, 0.0])
    dv = np.array([0.0, ys[1] - ys[0], 0.0])
    b.add_quads(o, du, dv, obj)


def _ground(b: _Builders, s: Street) -> None:
    x0, x1, h, k = -400.0, TERRAIN_START_X, s.road_half_width, s.kerb_height
    _tiled(b["road"], b["road"].new_object(), x0, x1, -h, h, 0.0, 10.0)
    grass = b["ground"].new_object()
    for sy in (-1, 1):
        y_in = sy * h
        _tiled(b["ground"], grass, x0, x1, y_in, y_in + sy * 40.0, 0.0, 20.0)
        _tiled(b["ground"], grass, x0, x1, y_in + sy * 40.0, sy * 1500.0, 0.0, 150.0)
    kerb = b["kerb"].new_object()
    walk = b["sidewalk"].new_object(tint=(1.0, 0.97, 0.93), variant=0)
    depth = s.sidewalk_width + 18.0  # runs on under the buildings
    xs = np.linspace(s.x_start, s.x_end, int(np.ceil((s.x_end - s.x_start) / 10.0)) + 1)
    for sy in (-1, 1):
        y = sy * h
        o = np.stack([xs[:-1], np.full(len(xs) - 1, y), np.zeros(len(xs) - 1)], axis=1)
        b["kerb"].add_quads(o, [xs[1] - xs[0], 0, 0], [0, 0, k], kerb)
        _tiled(b["sidewalk"], walk, s.x_start, s.x_end, y, y + sy * depth, k, 10.0)
        for xe in (s.x_start, s.x_end):  # end faces of the raised sidewalk
            b["kerb"].add_quads([[xe, y, 0.0]], [[0, sy * depth, 0]], [[0, 0, k]], kerb)


# --- facades -------------------------------------------------------------------------------------


@dataclass
class _Facade:
    """Local facade frame: u along the street (+x), v up (+z), w out of the wall towards the
    street. Collects quads and boxes per class in local coordinates."""

    origin: np.ndarray  # world position of local (0, 0, 0)
    axes: np.ndarray  # (3, 3) columns: u, v, w directions in the world
    quads: dict = field(default_factory=dict)
    boxes: dict = field(default_factory=dict)

    def quad(self, cls: str, o, u, v) -> None:
        self.quads.setdefault(cls, []).append((o, u, v))

    def box(self, cls: str, lo, hi) -> None:
        self.boxes.setdefault(cls, []).append((lo, hi))

    def emit(self, b: _Builders, objs: dict[str, int]) -> None:
        A, o = self.axes, self.origin
        for cls, items in self.quads.items():
            arr = np.array(items, np.float64)  # (N, 3, 3): origin, u, v
            b[cls].add_quads(arr[:, 0] @ A.T + o, arr[:, 1] @ A.T, arr[:, 2] @ A.T, objs[cls])
        for cls, items in self.boxes.items():
            arr = np.array(items, np.float64)
            lo, hi = arr[:, 0] @ A.T + o, arr[:, 1] @ A.T + o
            b[cls].add_boxes(lo, hi, objs[cls])


def _wall_with_windows(
    f: _Facade, W: float, vb: float, vt: float, wins, depth: float, w0: float = 0.0
):
    """Wall band [0, W] x [vb, vt] at w = w0 with rectangular recessed openings
    wins = [(u0, u1, v0, v1)] (all within one row, sorted by u)."""
    if not wins:
        f.quad("facade", (0, vb, w0), (W, 0, 0), (0, vt - vb, 0))
        return
    v0 = min(w[2] for w in wins)
    v1 = max(w[3] for w in wins)
    if v0 > vb:
        f.quad("facade", (0, vb, w0), (W, 0, 0), (0, v0 - vb, 0))
    if vt > v1:
        f.quad("facade", (0, v1, w0), (W, 0, 0), (0, vt - v1, 0))
    edges = [0.0] + [x for w in wins for x in (w[0], w[1])] + [W]
    for a, c in zip(edges[0::2], edges[1::2]):
        if c > a:
            f.quad("facade", (a, v0, w0), (c - a, 0, 0), (0, v1 - v0, 0))
    for u0, u1, wv0, wv1 in wins:
        if wv0 > v0:  # a shorter opening in a taller row: wall above/below it
            f.quad("facade", (u0, v0, w0), (u1 - u0, 0, 0), (0, wv0 - v0, 0))
        if wv1 < v1:
            f.quad("facade", (u0, wv1, w0), (u1 - u0, 0, 0), (0, v1 - wv1, 0))
        d = w0 - depth
        f.quad("trim", (u0, wv0, w0), (u1 - u0, 0, 0), (0, 0, -depth))  # sill reveal
        f.quad("trim", (u0, wv1, w0), (u1 - u0, 0, 0), (0, 0, -depth))  # lintel reveal
        f.quad("facade", (u0, wv0, w0), (0, wv1 - wv0, 0), (0, 0, -depth))
        f.quad("facade", (u1, wv0, w0), (0, wv1 - wv0, 0), (0, 0, -depth))
        f.quad("window", (u0, wv0, d), (u1 - u0, 0, 0), (0, wv1 - wv0, 0))
        uc = 0.5 * (u0 + u1)
        f.box("trim", (uc - 0.03, wv0, d), (uc + 0.03, wv1, d + 0.06))  # mullion


def _building(
    b: _Builders, rng: np.random.Generator, u0: float, W: float, y_face: float, side: int
):
    """One building with its front face at y = y_face, occupying x in [u0, u0 + W]."""
    variant = int(rng.choice([0, 1, 1, 2]))
    tints = _WALL_TINTS[variant]
    wall_tint = np.array(tints[rng.integers(len(tints))]) * rng.uniform(0.85, 1.1)
    objs = {
        "facade": b["facade"].new_object(wall_tint, variant),
        "window": b["window"].new_object(),
        "trim": b["trim"].new_object(rng.uniform(0.85, 1.05, 3)),
    }
    # left side (side=+1, y > 0): w towards the street is -y; right side: +y
    axes = np.column_stack([(1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -float(side), 0.0)])
    f = _Facade(np.array([u0, y_face, 0.0]), axes)
    floor_h = rng.uniform(2.9, 3.5)
    gf_h = rng.uniform(3.6, 4.6)
    n_up = int(rng.integers(1, 7))
    H = gf_h + n_up * floor_h
    D = rng.uniform(9.0, 15.0)
    bay = rng.uniform(2.3, 3.4)
    n_cols = max(1, int((W - 1.2) // bay))
    margin = 0.5 * (W - n_cols * bay)
    win_w = rng.uniform(0.9, min(1.7, bay - 0.7))
    win_h = rng.uniform(1.3, 1.9)
    depth = rng.uniform(0.12, 0.35)
    centres = margin + bay * (np.arange(n_cols) + 0.5)
    balconies = rng.random() < 0.35
    pilasters = rng.random() < 0.35
    ground = rng.choice(["shop", "plain", "arcade"], p=[0.45, 0.35, 0.2])

    # ground floor
    if ground == "arcade":
        a = rng.uniform(2.2, 3.0)
        wins = [(c - 0.45 * bay, c + 0.45 * bay, 0.3, gf_h - 0.6) for c in centres]
        _wall_with_windows(f, W, 0.0, gf_h, wins, 0.08, w0=-a)
        f.quad("trim", (0, gf_h, -a), (W, 0, 0), (0, 0, a))  # arcade ceiling
        for ue in (0.0, W):
            f.quad("facade", (ue, 0, -a), (0, 0, a), (0, gf_h, 0))
        for c in np.concatenate([[0.25], centres[:-1] + 0.5 * bay, [W - 0.25]]):
            f.box("trim", (c - 0.25, 0.0, -0.5), (c + 0.25, gf_h, 0.0))
    elif ground == "shop":
        wins = []
        for c in centres:
            door = rng.random() < 0.3
            lo = 0.05 if door else 0.45
            wins.append((c - 0.42 * bay, c + 0.42 * bay, lo, gf_h - 0.7))
        _wall_with_windows(f, W, 0.0, gf_h, wins, 0.15)
        f.box("trim", (-0.05, gf_h - 0.55, 0.0), (W + 0.05, gf_h - 0.35, 0.25))  # shop sign band
    else:
        wins = [(c - win_w / 2, c + win_w / 2, 1.0, 1.0 + win_h) for c in centres]
        _wall_with_windows(f, W, 0.0, gf_h, wins, depth)
    # upper floors
    for k in range(n_up):
        vb = gf_h + k * floor_h
        sill = vb + 0.9
        wins = []
        for i, c in enumerate(centres):
            has_balcony = balconies and (i % 2 == 0)
            lo = vb + 0.05 if has_balcony else sill
            hi = min(sill + win_h, vb + floor_h - 0.35)
            wins.append((c - win_w / 2, c + win_w / 2, lo, hi))
            if has_balcony:
                bw, bd = win_w + 1.2, rng.uniform(0.9, 1.4)
                f.box("trim", (c - bw / 2, vb - 0.18, 0.0), (c + bw / 2, vb, bd))
                f.box("trim", (c - bw / 2, vb, bd - 0.06), (c + bw / 2, vb + 1.0, bd))
                for e in (c - bw / 2, c + bw / 2 - 0.06):
                    f.box("trim", (e, vb, 0.0), (e + 0.06, vb + 1.0, bd))
            else:
                f.box(
                    "trim",
                    (c - win_w / 2 - 0.06, sill - 0.07, 0.0),
                    (c + win_w / 2 + 0.06, sill, 0.07),
                )
        _wall_with_windows(f, W, vb, vb + floor_h, wins, depth)
        if rng.random() < 0.5:  # string course
            f.box("trim", (0.0, vb - 0.12, 0.0), (W, vb + 0.02, 0.06))
    if pilasters:
        for c in np.concatenate([[0.2], centres[:-1] + 0.5 * bay, [W - 0.2]]):
            f.box("trim", (c - 0.2, gf_h, 0.0), (c + 0.2, H - 0.35, 0.14))
    f.box("trim", (-0.15, H - 0.4, 0.0), (W + 0.15, H, 0.32))  # cornice
    # body: sides, roof, back
    for ue in (0.0, W):
        f.quad("facade", (ue, 0, 0), (0, 0, -D), (0, H, 0))
    f.quad("facade", (0, H, 0), (W, 0, 0), (0, 0, -D))
    f.quad("facade", (0, 0, -D), (W, 0, 0), (0, H, 0))
    f.emit(b, objs)


def _buildings(b: _Builders, rng, s: Street, side: int, obstacles: list) -> None:
    x = s.x_start - rng.uniform(0, 6)
    while x < s.x_end:
        W = rng.uniform(8.0, 24.0)
        setback = rng.uniform(0.3, 2.0) if rng.random() < 0.3 else 0.0
        y_face = side * (s.road_half_width + s.sidewalk_width + setback)
        _building(b, rng, x, W, y_face, side)
        y_back = y_face + side * 15.0
        obstacles.append((x, min(y_face, y_back), x + W, max(y_face, y_back)))
        x += W + (rng.uniform(2.0, 7.0) if rng.random() < 0.35 else 0.0)


def _street_furniture(b: _Builders, rng, s: Street, side: int, obstacles: list) -> None:
    k = s.kerb_height
    y_pole = side * (s.road_half_width + 0.45)
    lamp = b["pole"].new_object()
    x = s.x_start + rng.uniform(0, 20)
    while x < s.x_end:
        add_lamp_post(b["pole"], lamp, rng, x, y_pole, k, toward_y=-side)
        obstacles.append((x - 0.3, y_pole - 0.3, x + 0.3, y_pole + 0.3))
        x += rng.uniform(22.0, 34.0)
    if side == -1:  # signs on the right, facing the ego vehicle
        for xs in rng.uniform(s.x_start + 10, s.x_end, rng.integers(2, 5)):
            y = side * (s.road_half_width + 0.3)
            add_sign(b["pole"], b["sign"], (lamp, b["sign"].new_object()), float(xs), y, k)
            obstacles.append((xs - 0.3, y - 0.3, xs + 0.3, y + 0.3))
    if rng.random() < 0.8:
        y_tree = side * (s.road_half_width + min(1.6, 0.5 * s.sidewalk_width))
        objs = (b["trunk"].new_object(), b["crown"].new_object())
        x = s.x_start + rng.uniform(0, 10)
        spacing = rng.uniform(8.0, 16.0)
        while x < s.x_end:
            if rng.random() < 0.85:
                tint = (0.06, 0.13, 0.04) * rng.uniform(0.7, 1.3, 3)
                objs = (objs[0], b["crown"].new_object(tint))
                add_tree(b["trunk"], b["crown"], objs, rng, x, y_tree, k)
                obstacles.append((x - 0.5, y_tree - 0.5, x + 0.5, y_tree + 0.5))
            x += spacing * rng.uniform(0.8, 1.2)


def _parked_cars(b: _Builders, rng, s: Street, side: int, obstacles: list, clear_x) -> None:
    if not s.parking[0 if side < 0 else 1]:
        return
    y = side * (s.road_half_width - 1.1)
    x = s.x_start + rng.uniform(0, 5)
    while x < s.x_end:
        shape = CarShape.random(rng, "van" if rng.random() < 0.15 else "car")
        free = any(x < c + 9.0 and x + shape.length > c - 4.0 for c in clear_x)
        if rng.random() < 0.75 and not free:
            tint = _CAR_TINTS[rng.integers(len(_CAR_TINTS))]
            objs = (b["car"].new_object(tint), b["car_window"].new_object(), b["tyre"].new_object())
            yaw = (0.0 if side < 0 else np.pi) + rng.normal(0, 0.02)
            xc = x + shape.length / 2
            add_car(b["car"], b["car_window"], b["tyre"], objs, shape, pose2d(xc, y, yaw))
            obstacles.append((x, y - 1.0, x + shape.length, y + 1.0))
        x += shape.length + rng.uniform(0.7, 4.0)


# --- beyond the street ---------------------------------------------------------------------------


def _far_structures(b: _Builders, rng, s: Street) -> tuple[dict, ...]:
    """Tall buildings, towers and hills from just past the street to ~1.4 km."""
    far: list[dict] = []
    x_near = s.x_end + 20.0
    n = int(rng.integers(8, 16))
    for i in range(n):
        x = rng.uniform(x_near, 900.0)
        # a third of them near the street axis, where the Tele-15 looks
        spread = np.tan(np.radians(6.0)) * x if i % 3 == 0 else rng.uniform(30, 250)
        y = rng.uniform(-spread, spread) if i % 3 == 0 else rng.choice([-1, 1]) * spread
        w, d = rng.uniform(14, 40, 2)
        h = rng.uniform(25, 110) if x > 300 else rng.uniform(18, 45)
        tint = np.array(_WALL_TINTS[2][rng.integers(3)]) * rng.uniform(0.8, 1.2)
        obj = b["far_building"].new_object(tint)
        T = pose2d(x, y, rng.uniform(-0.3, 0.3))
        b["far_building"].add_boxes([-d / 2, -w / 2, 0.0], [d / 2, w / 2, h], obj, T)
        far.append({"kind": "building", "x": float(x), "y": float(y), "height": float(h)})
    import trimesh

    for _ in range(int(rng.integers(1, 4))):
        x, y = rng.uniform(350, 1100), rng.uniform(-200, 200)
        mast = rng.random() < 0.5
        obj = b["tower"].new_object(variant=int(mast))
        if mast:
            h = rng.uniform(80, 160)
            shaft = trimesh.creation.cylinder(radius=1.6, height=h, sections=8)
            b["tower"].add_mesh(shaft, obj, pose2d(x, y, 0.0, h / 2))
        else:
            h = rng.uniform(120, 220)
            shaft = trimesh.creation.cylinder(radius=rng.uniform(4, 7), height=h, sections=16)
            b["tower"].add_mesh(shaft, obj, pose2d(x, y, 0.0, h / 2))
            pod = trimesh.creation.cylinder(radius=rng.uniform(10, 15), height=12, sections=20)
            b["tower"].add_mesh(pod, obj, pose2d(x, y, 0.0, 0.75 * h))
            spire = trimesh.creation.cylinder(radius=0.8, height=40, sections=6)
            b["tower"].add_mesh(spire, obj, pose2d(x, y, 0.0, h + 20))
        far.append({"kind": "tower", "x": float(x), "y": float(y), "height": float(h)})
    # hills: a smooth height field rising from the plain at TERRAIN_START_X
    xs = np.linspace(TERRAIN_START_X, FAR_END_X, 57)
    ys = np.linspace(-1500.0, 1500.0, 61)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    Z = np.zeros_like(X)
    for _ in range(int(rng.integers(3, 6))):
        cx, cy = rng.uniform(750, 1300), rng.uniform(-600, 600)
        sx, sy, a = rng.uniform(120, 300), rng.uniform(150, 500), rng.uniform(30, 130)
        Z += a * np.exp(-(((X - cx) / sx) ** 2 + ((Y - cy) / sy) ** 2))
    ramp = np.clip((X - TERRAIN_START_X) / 150.0, 0.0, 1.0)
    Z = Z * ramp + 25.0 * np.clip((X - 1150) / 250.0, 0.0, 1.0)  # a ridge closes the valley
    v, f = heightfield(xs, ys, Z)
    b["terrain"].add(v, f, b["terrain"].new_object())
    far.append({"kind": "hills", "x": float(TERRAIN_START_X), "height": float(Z.max())})
    return tuple(far)


# --- traffic -------------------------------------------------------------------------------------


def make_car_mover(
    rng: np.random.Generator, name: str, origin, yaw: float, speed: float, t0_ns: int
) -> Mover:
    b = _Builders()
    shape = CarShape.random(rng, "van" if rng.random() < 0.2 else "car")
    tint = _CAR_TINTS[rng.integers(len(_CAR_TINTS))]
    objs = (b["car"].new_object(tint), b["car_window"].new_object(), b["tyre"].new_object())
    add_car(b["car"], b["car_window"], b["tyre"], objs, shape, np.eye(4))
    parts = tuple(bld.build() for _, bld in sorted(b.items()))
    radius = float(np.hypot(np.hypot(shape.length / 2, shape.width / 2), shape.roof / 2)) + 0.1
    x, y, z = (float(c) for c in origin)
    return Mover(
        name, parts, (x, y, z), float(yaw), float(speed), int(t0_ns), radius, shape.roof / 2
    )


def ego_vehicle_parts() -> tuple[Part, ...]:
    """The rig's own vehicle (a van), in the vehicle frame: only the TLS ever sees it."""
    b = _Builders()
    shape = CarShape(length=4.9, width=1.95, body_top=1.05, roof=1.95, wheel_r=0.34)
    objs = (
        b["car"].new_object((0.75, 0.75, 0.74)),
        b["car_window"].new_object(),
        b["tyre"].new_object(),
    )
    # the vehicle frame's origin is under the rear axle; the body centre is 1.4 m ahead of it
    add_car(b["car"], b["car_window"], b["tyre"], objs, shape, pose2d(1.4, 0.0, 0.0))
    return tuple(bld.build() for _, bld in sorted(b.items()))


def ego_mover(T_world_vehicle: np.ndarray, t0_ns: int, name: str = "ego") -> Mover:
    """The parked rig vehicle as a (standing) mover at a station pose."""
    yaw = float(np.arctan2(T_world_vehicle[1, 0], T_world_vehicle[0, 0]))
    return Mover(
        name, ego_vehicle_parts(), tuple(T_world_vehicle[:3, 3]), yaw, 0.0, int(t0_ns), 4.0, 1.0
    )
