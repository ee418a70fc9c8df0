"""Ray casting against the simulated street with Open3D's RaycastingScene (Embree), for every
sensor alike: the camera's pixels, the Tele-15's beams, the VZ-2000's panorama.

Static parts live in one scene; each moving object has its own small scene in its own frame, and
every ray meets it where it is at that ray's time (the ray is moved into the object's frame), so a
LiDAR point, a camera pixel and a TLS column each see a moving car at their own time stamp. A
cheap bounding-sphere test keeps the rays that cannot reach a mover away from its scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import open3d.core as o3c

from rig.sim.materials import MATERIALS, RoadMarkings, Surface, albedo
from rig.sim.meshes import Part
from rig.sim.scene import Mover

_INVALID = np.iinfo(np.uint32).max


@dataclass(frozen=True)
class Hits:
    """First hits of N rays.

    t: (N,) float32 ray parameter (in units of the ray direction's length), inf where nothing
    was hit. part: (N,) int32 index into `Caster.parts`, -1 for no hit. face: (N,) int32 face of
    that part. normal: (N, 3) float32 unit normal facing back along the ray, world frame.
    mover: (N,) int16 index into `Caster.movers` (-1: static). tex_point: (N, 3) float64 hit point
    in the frame its texture is attached to (world; the mover's own frame for movers).
    """

    t: np.ndarray
    part: np.ndarray
    face: np.ndarray
    normal: np.ndarray
    mover: np.ndarray
    tex_point: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.part >= 0


_CPU = o3c.Device(
    "CPU:0"
)  # Open3D's default device, named (its stub makes dtype and device required)


def _scene_of(parts) -> tuple[o3d.t.geometry.RaycastingScene, dict[int, int]]:
    scene = o3d.t.geometry.RaycastingScene()
    ids: dict[int, int] = {}
    for i, part in parts:
        if part.n_faces == 0:
            continue
        gid = scene.add_triangles(
            o3c.Tensor(np.ascontiguousarray(part.vertices, np.float32), o3c.float32, _CPU),
            o3c.Tensor(np.ascontiguousarray(part.faces, np.uint32), o3c.uint32, _CPU),
        )
        ids[int(gid)] = i
    return scene, ids


def _lookup(ids: dict[int, int], gids: np.ndarray) -> np.ndarray:
    table = np.full(max(ids) + 2 if ids else 1, -1, np.int32)
    for g, i in ids.items():
        table[g] = i
    out = np.full(gids.shape, -1, np.int32)
    ok = gids != _INVALID
    out[ok] = table[gids[ok].astype(np.int64)]
    return out


def _rays(origins: np.ndarray, dirs: np.ndarray) -> o3c.Tensor:
    rays = np.empty((len(origins), 6), np.float32)
    rays[:, :3] = origins
    rays[:, 3:] = dirs
    return o3c.Tensor(rays, o3c.float32, _CPU)


class Caster:
    """The static scene plus movers; `parts` lists the static parts, then each mover's parts."""

    def __init__(self, static_parts: tuple[Part, ...], movers: tuple[Mover, ...] = ()) -> None:
        self.parts: list[Part] = list(static_parts)
        self._static, self._static_ids = _scene_of(enumerate(static_parts))
        self._movers: list[tuple[Mover, o3d.t.geometry.RaycastingScene, dict[int, int]]] = []
        for m in movers:
            self.add_mover(m)

    @property
    def movers(self) -> list[Mover]:
        return [m for m, _, _ in self._movers]

    def add_mover(self, mover: Mover) -> None:
        base = len(self.parts)
        self.parts.extend(mover.parts)
        scene, ids = _scene_of((base + i, p) for i, p in enumerate(mover.parts))
        self._movers.append((mover, scene, ids))

    def without_movers(self, keep: int) -> None:
        """Forget movers added after the first `keep` (their parts stay listed, unused)."""
        del self._movers[keep:]

    def cast(self, origins: np.ndarray, dirs: np.ndarray, t_ns=None, movers: bool = True) -> Hits:
        """First hits of rays origins + t dirs (both (N, 3), world frame). `t_ns` is each ray's
        time (an int or (N,) int64) for placing the movers; None leaves movers out."""
        n = len(origins)
        res = self._static.cast_rays(_rays(origins, dirs))
        t = res["t_hit"].numpy().astype(np.float32)
        part = _lookup(self._static_ids, res["geometry_ids"].numpy())
        face = res["primitive_ids"].numpy().astype(np.int64)
        face[part < 0] = 0
        normal = res["primitive_normals"].numpy().astype(np.float32)
        mover = np.full(n, -1, np.int16)
        if movers and t_ns is not None:
            for k, (m, scene, ids) in enumerate(self._movers):
                sel, o_l, d_l, R = self._mover_rays(m, origins, dirs, t_ns, t)
                if sel.size == 0:
                    continue
                r = scene.cast_rays(_rays(o_l, d_l))
                tm = r["t_hit"].numpy()
                closer = tm < t[sel]
                idx = sel[closer]
                t[idx] = tm[closer]
                part[idx] = _lookup(ids, r["geometry_ids"].numpy()[closer])
                face[idx] = r["primitive_ids"].numpy()[closer]
                normal[idx] = np.einsum(
                    "ij,kj->ik", r["primitive_normals"].numpy()[closer], R.astype(np.float32)
                )
                mover[idx] = k
        miss = part < 0
        t[miss] = np.inf
        flip = np.einsum("ij,ij->i", normal, dirs.astype(np.float32)) > 0
        normal[flip] *= -1.0
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        normal[miss] = 0.0
        with np.errstate(invalid="ignore"):
            tex = origins.astype(np.float64) + np.where(miss, 0.0, t)[:, None] * dirs.astype(
                np.float64
            )
        for k, (m, _, _) in enumerate(self._movers):
            on = np.flatnonzero(mover == k)
            if on.size:
                tt = t_ns if np.ndim(t_ns) == 0 else np.asarray(t_ns)[on]
                pos = m.positions(np.broadcast_to(np.asarray(tt, np.int64), on.shape))
                tex[on] = np.einsum("ij,jk->ik", tex[on] - pos, m.R_world_mover)
        return Hits(t, part, face.astype(np.int32), normal, mover, tex)

    @staticmethod
    def _mover_rays(m: Mover, origins, dirs, t_ns, t_now):
        """Rays that may hit mover m before their current hit, moved into m's frame."""
        n = len(origins)
        tt = np.broadcast_to(np.asarray(t_ns, np.int64), (n,))
        lift = np.array([0.0, 0.0, m.centre_height])
        cand = _sphere_candidates(m, origins, dirs, t_ns, lift)
        if cand.size == 0:
            return cand, None, None, m.R_world_mover
        o, d = origins[cand], dirs[cand]
        pos = m.positions(tt[cand]) if np.ndim(t_ns) else m.positions(np.array([int(t_ns)]))
        oc = o - (pos + lift)
        a = np.einsum("ij,ij->i", d, d)
        b = np.einsum("ij,ij->i", oc, d)
        c = np.einsum("ij,ij->i", oc, oc) - m.radius**2
        disc = b * b - a * c
        ok = disc >= 0
        sq = np.sqrt(np.where(ok, disc, 0.0))
        keep = ok & ((-b + sq) / a > 0) & ((-b - sq) / a < t_now[cand])
        sel = cand[keep]
        R = m.R_world_mover
        if sel.size == 0:
            return sel, None, None, R
        pos = pos[keep] if len(pos) > 1 else pos
        o_l = np.einsum("ij,jk->ik", o[keep] - pos, R)
        d_l = np.einsum("ij,jk->ik", d[keep], R)
        return sel, o_l, d_l, R

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, t_ns=None) -> np.ndarray:
        """(N,) bool: does anything lie along origins + t dirs for t > 0 (shadow rays)?"""
        hit = self._static.test_occlusions(_rays(origins, dirs)).numpy().astype(bool)
        if t_ns is not None and self._movers:
            rest = np.flatnonzero(~hit)
            if rest.size:
                tt = t_ns if np.ndim(t_ns) == 0 else np.asarray(t_ns)[rest]
                inf = np.full(rest.size, np.inf, np.float32)
                # shadow rays share one direction: keep it a broadcast for the cheap test
                d_rest = np.broadcast_to(dirs[0], (rest.size, 3)) if _shared(dirs) else dirs[rest]
                for m, scene, _ in self._movers:
                    sel, o_l, d_l, _ = self._mover_rays(m, origins[rest], d_rest, tt, inf)
                    if sel.size:
                        occ = scene.test_occlusions(_rays(o_l, d_l)).numpy().astype(bool)
                        hit[rest[sel[occ]]] = True
        return hit


def _shared(a: np.ndarray) -> bool:
    """Is this (N, 3) array one row broadcast N times (stride 0)?"""
    return a.ndim == 2 and len(a) > 1 and a.strides[0] == 0


def _sphere_candidates(m: Mover, origins, dirs, t_ns, lift) -> np.ndarray:
    """Indices of the rays that may pass through the mover's bounding sphere: a cheap cone test
    for rays from one origin (camera pixels), a cylinder test for parallel rays (shadow rays),
    everything otherwise (the exact test follows on the candidates)."""
    n = len(origins)
    if np.ndim(t_ns) != 0:
        return np.arange(n)
    c = m.positions(np.array([int(t_ns)]))[0] + lift
    r = m.radius
    if _shared(origins):
        v = c - origins[0]
        dist = float(np.linalg.norm(v))
        if dist <= r:
            return np.arange(n)
        cos2 = (1.0 - (r / dist) ** 2) * (1.0 - 1e-6)
        dv = np.einsum("ij,j->i", dirs, v.astype(dirs.dtype))
        dd = np.einsum("ij,ij->i", dirs, dirs)
        return np.flatnonzero((dv > 0) & (dv * dv >= cos2 * dd * dist * dist))
    if _shared(dirs):
        s = dirs[0] / np.linalg.norm(dirs[0])
        ox, oy, oz = (origins[:, i] - c[i] for i in range(3))
        along = ox * s[0] + oy * s[1] + oz * s[2]
        perp2 = ox * ox + oy * oy + oz * oz - along * along
        return np.flatnonzero((perp2 < r * r * (1.0 + 1e-6)) & (along < r))
    return np.arange(n)


def surface_albedo(
    caster: Caster, hits: Hits, footprint: np.ndarray, markings: RoadMarkings
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb (N, 3), nir (N,), flags (N,) uint8) of the hit surfaces; 0 where nothing was hit.

    flags: bit 0 glass (the camera adds a sky reflection), bit 1 retro-reflector.
    """
    n = len(hits.t)
    rgb = np.zeros((n, 3), np.float32)
    nir = np.zeros(n, np.float32)
    flags = np.zeros(n, np.uint8)
    order = np.argsort(hits.part, kind="stable")
    parts_sorted = hits.part[order]
    bounds = np.searchsorted(parts_sorted, np.arange(len(caster.parts) + 1))
    for i, part in enumerate(caster.parts):
        idx = order[bounds[i] : bounds[i + 1]]
        if idx.size == 0:
            continue
        obj = part.face_object[hits.face[idx]]
        surf = Surface(
            hits.tex_point[idx],
            hits.normal[idx],
            footprint[idx].astype(np.float32),
            part.tints[obj],
            part.variants[obj],
            obj,
        )
        rgb[idx], nir[idx] = albedo(part.material, surf, markings)
        mat = MATERIALS[part.material]
        flags[idx] = int(mat.glass) | (int(mat.retro) << 1)
    return rgb, nir, flags
