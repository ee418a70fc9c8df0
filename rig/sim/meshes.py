"""Triangle-mesh building blocks of the simulated street: quads, boxes, trimesh primitives, cars,
trees and poles, collected per material into `Part`s.

A `Part` is all the triangles of one class of object (one material), with a per-face object index
so that each object (a building, a car) keeps its own colour and style: a ray hit's primitive id
gives its face, the face its object, the object its tint. Coordinates are metres in the frame the
part is built in (the world for static parts, the object's own frame for moving ones).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh


@dataclass(frozen=True)
class Part:
    """The triangles of one class of object.

    vertices: (V, 3) float32 metres; faces: (F, 3) int32; face_object: (F,) int32 index into
    `tints` ((n_objects, 3) float32 RGB colour multipliers) and `variants` ((n_objects,) int32
    style codes of the material, e.g. brick / plaster / panels for walls).
    """

    name: str
    material: str
    vertices: np.ndarray
    faces: np.ndarray
    face_object: np.ndarray
    tints: np.ndarray
    variants: np.ndarray

    @property
    def n_faces(self) -> int:
        return len(self.faces)


class PartBuilder:
    """Accumulates triangles of one material, object by object."""

    def __init__(self, name: str, material: str) -> None:
        self.name = name
        self.material = material
        self._vertices: list[np.ndarray] = []
        self._faces: list[np.ndarray] = []
        self._objects: list[np.ndarray] = []
        self._tints: list[tuple[float, float, float]] = []
        self._variants: list[int] = []
        self._n = 0

    def new_object(self, tint=(1.0, 1.0, 1.0), variant: int = 0) -> int:
        r, g, b = (float(c) for c in tint)
        self._tints.append((r, g, b))
        self._variants.append(int(variant))
        return len(self._tints) - 1

    def add(self, vertices: np.ndarray, faces: np.ndarray, obj: int) -> None:
        vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
        faces = np.asarray(faces, np.int64).reshape(-1, 3)
        self._vertices.append(vertices)
        self._faces.append(faces + self._n)
        self._objects.append(np.full(len(faces), obj, np.int32))
        self._n += len(vertices)

    def add_mesh(
        self, mesh: trimesh.Trimesh, obj: int, transform: np.ndarray | None = None
    ) -> None:
        v = np.asarray(mesh.vertices, np.float64)
        if transform is not None:
            v = v @ transform[:3, :3].T + transform[:3, 3]
        self.add(v, mesh.faces, obj)

    def add_quads(self, origins, us, vs, obj: int) -> None:
        """Parallelograms origin + a us + b vs, (a, b) in [0, 1]^2; inputs (N, 3)."""
        verts, faces = quads(origins, us, vs)
        self.add(verts, faces, obj)

    def add_boxes(self, lo, hi, obj: int, transform: np.ndarray | None = None) -> None:
        """Axis-aligned boxes [lo, hi] (N, 3), optionally moved by a (4, 4) transform."""
        verts, faces = boxes(lo, hi)
        if transform is not None:
            verts = verts @ transform[:3, :3].T + transform[:3, 3]
        self.add(verts, faces, obj)

    @property
    def empty(self) -> bool:
        return not self._faces

    def build(self) -> Part:
        if self.empty:
            v, f, o = np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int32)
        else:
            v = np.concatenate(self._vertices)
            f = np.concatenate(self._faces)
            o = np.concatenate(self._objects)
        tints = np.array(self._tints or [(1.0, 1.0, 1.0)], np.float32).reshape(-1, 3)
        return Part(
            self.name,
            self.material,
            v.astype(np.float32),
            f.astype(np.int32),
            o,
            tints,
            np.array(self._variants or [0], np.int32),
        )


def quads(origins, us, vs) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (4N, 3) and faces (2N, 3) of N parallelograms."""
    o = np.asarray(origins, np.float64).reshape(-1, 3)
    u = np.broadcast_to(np.asarray(us, np.float64), o.shape)
    v = np.broadcast_to(np.asarray(vs, np.float64), o.shape)
    verts = np.stack([o, o + u, o + u + v, o + v], axis=1).reshape(-1, 3)
    base = 4 * np.arange(len(o))[:, None]
    faces = np.concatenate([base + np.array([0, 1, 2]), base + np.array([0, 2, 3])], axis=1)
    faces = faces.reshape(-1, 3)
    return verts, faces


_BOX_CORNERS = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
    np.float64,
)
_BOX_FACES = np.array(
    [
        [0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
        [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7],
    ]
)  # fmt: skip


def boxes(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (8N, 3) and faces (12N, 3) of N axis-aligned boxes."""
    lo = np.asarray(lo, np.float64).reshape(-1, 3)
    hi = np.asarray(hi, np.float64).reshape(-1, 3)
    lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
    verts = lo[:, None, :] + _BOX_CORNERS[None] * (hi - lo)[:, None, :]
    faces = (8 * np.arange(len(lo)))[:, None, None] + _BOX_FACES[None]
    return verts.reshape(-1, 3), faces.reshape(-1, 3)


def pose2d(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    """(4, 4) transform of a frame at (x, y, z) turned by yaw about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (x, y, z)
    return T


@dataclass(frozen=True)
class CarShape:
    """Dimensions (metres) of a simple car: body box, cabin frustum, four wheels."""

    length: float = 4.4
    width: float = 1.8
    body_top: float = 0.95  # height of the body box's top, above the road
    roof: float = 1.45  # height of the cabin's roof
    wheel_r: float = 0.32

    @staticmethod
    def random(rng: np.random.Generator, kind: str = "car") -> CarShape:
        if kind == "van":
            return CarShape(
                rng.uniform(4.8, 5.3), rng.uniform(1.9, 2.0), 1.05, rng.uniform(1.9, 2.1), 0.34
            )
        return CarShape(
            rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.85), rng.uniform(0.85, 1.0),
            rng.uniform(1.38, 1.55), 0.31,
        )  # fmt: skip


_WHEEL = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=12)
_WHEEL.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))


def add_car(
    paint: PartBuilder,
    glass: PartBuilder,
    tyre: PartBuilder,
    objs: tuple[int, int, int],
    shape: CarShape,
    T: np.ndarray,
) -> None:
    """Add a car in its own frame (x forward, y left, z up, origin on the ground under its
    centre) moved by T (4, 4) into the builders' frame."""
    L, W = shape.length, shape.width
    clearance = 0.3
    paint.add_boxes([-L / 2, -W / 2, clearance], [L / 2, W / 2, shape.body_top], objs[0], T)
    # cabin: a frustum whose sloped faces are windows, roof painted
    zb, zt = shape.body_top, shape.roof
    xr, xf = -0.38 * L, 0.18 * L
    xr2, xf2 = -0.32 * L, 0.0 * L
    wb, wt = 0.47 * W, 0.40 * W
    bottom = np.array([[xr, -wb, zb], [xf, -wb, zb], [xf, wb, zb], [xr, wb, zb]])
    top = np.array([[xr2, -wt, zt], [xf2, -wt, zt], [xf2, wt, zt], [xr2, wt, zt]])
    v = np.concatenate([bottom, top]) @ T[:3, :3].T + T[:3, 3]
    sides = np.array(
        [[0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]]
    )
    glass.add(v, sides, objs[1])
    paint.add(v, np.array([[4, 5, 6], [4, 6, 7]]), objs[0])
    r = shape.wheel_r
    for wx in (-0.32 * L, 0.3 * L):
        for wy in (-W / 2 + 0.12, W / 2 - 0.12):
            S = np.diag([r, 0.22, r, 1.0])
            S[:3, 3] = (wx, wy, r)
            tyre.add_mesh(_WHEEL, objs[2], T @ S)


_CROWN = trimesh.creation.icosphere(subdivisions=2)


def add_tree(
    bark: PartBuilder,
    leaves: PartBuilder,
    objs: tuple[int, int],
    rng: np.random.Generator,
    x: float,
    y: float,
    z0: float,
) -> tuple[float, float]:
    """A tree: a trunk and a lumpy crown. Returns (trunk radius, crown bottom height)."""
    radii = np.array([rng.uniform(1.4, 2.6), rng.uniform(1.4, 2.6), rng.uniform(1.6, 3.0)])
    # street trees are pruned clear of pedestrians and vans: the crown starts 2.8 m up or higher
    centre_z = z0 + rng.uniform(2.8, 3.6) + 1.2 * radii[2]
    trunk_h = centre_z - z0
    trunk_r = rng.uniform(0.12, 0.22)
    trunk = trimesh.creation.cylinder(radius=trunk_r, height=trunk_h, sections=10)
    bark.add_mesh(trunk, objs[0], pose2d(x, y, 0.0, z0 + trunk_h / 2))
    dirs = _CROWN.vertices
    lumps = (
        1.0 + 0.18 * np.sin(dirs @ rng.normal(size=(3, 4)) * 3.0 + rng.uniform(0, 6, 4)).sum(1) / 2
    )
    verts = dirs * radii * lumps[:, None] + [x, y, centre_z]
    leaves.add(verts, _CROWN.faces, objs[1])
    return trunk_r, centre_z - radii[2] * 1.2


def add_lamp_post(
    metal: PartBuilder,
    obj: int,
    rng: np.random.Generator,
    x: float,
    y: float,
    z0: float,
    toward_y: float,
) -> None:
    """A street light: pole, arm over the road, lamp head."""
    h = rng.uniform(6.0, 8.0)
    r = rng.uniform(0.07, 0.1)
    pole = trimesh.creation.cylinder(radius=r, height=h, sections=10)
    metal.add_mesh(pole, obj, pose2d(x, y, 0.0, z0 + h / 2))
    arm = rng.uniform(1.2, 2.0) * np.sign(toward_y)
    lo = np.array([x - 0.05, min(y, y + arm), z0 + h - 0.1])
    hi = np.array([x + 0.05, max(y, y + arm), z0 + h])
    metal.add_boxes(lo, hi, obj)
    metal.add_boxes(
        [x - 0.25, y + arm - 0.15, z0 + h - 0.25], [x + 0.25, y + arm + 0.15, z0 + h - 0.05], obj
    )


def add_sign(
    metal: PartBuilder, sign: PartBuilder, objs: tuple[int, int], x: float, y: float, z0: float
) -> None:
    """A traffic sign facing -x (the oncoming view of a vehicle driving +x)."""
    post = trimesh.creation.cylinder(radius=0.035, height=2.6, sections=8)
    metal.add_mesh(post, objs[0], pose2d(x, y, 0.0, z0 + 1.3))
    sign.add_boxes([x - 0.06, y - 0.32, z0 + 1.95], [x - 0.035, y + 0.32, z0 + 2.6], objs[1])


def heightfield(xs: np.ndarray, ys: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a grid surface z[i, j] at (xs[i], ys[j])."""
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    verts = np.stack([X, Y, z], axis=-1).reshape(-1, 3)
    nx, ny = len(xs), len(ys)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    faces = np.concatenate(
        [np.stack([a, a + ny, a + ny + 1], 1), np.stack([a, a + ny + 1, a + 1], 1)]
    )
    return verts, faces
