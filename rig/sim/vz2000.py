"""The Riegl VZ-2000 terrestrial laser scanner: a 360 x 100 degree panorama (elevation -40 to +60
degrees) from a tripod, and its LAS 1.4 and PLY exports in the scanner's own frame.

The scanner turns about its vertical axis column by column while a mirror sweeps each column, so
each column has its own time: a car driving through the street is caught wherever it is when the
column passes it (or not at all). Range noise 5 mm (1 sigma, growing on weak echoes), minimum
range 2.5 m, detection falling with signal (S = rho cos(incidence) exp(-alpha r) / r^2, fitted
to ~2,500 m on 90 % and ~1,300 m on 20 % targets). Each point carries RIEGL-style amplitude and
reflectance in dB and its GPS time.
"""

from __future__ import annotations

import datetime as dt
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import laspy
import numpy as np

from rig.files import OutputFile
from rig.sim.raycast import Caster, surface_albedo
from rig.sim.scene import Scene
from rig.timebase import unix_ns_to_adjusted_gps


@dataclass(frozen=True)
class VZ2000Model:
    min_range_m: float = 2.5
    max_range_m: float = 2500.0
    range_sigma_m: float = 0.005
    sigma_ref_signal: float = 1.97e-5  # a 20 % target at 100 m: noise grows below it
    extinction_per_m: float = 1.635e-4
    signal_threshold: float = 9.57e-8
    threshold_softness: float = 0.3
    elevation_deg: tuple[float, float] = (-40.0, 60.0)

    def signal(self, range_m, reflectance):
        r = np.maximum(range_m, 1e-3)
        return reflectance * np.exp(-self.extinction_per_m * r) / (r * r)


@dataclass(frozen=True)
class TlsScan:
    """Points of one scan."""

    xyz: np.ndarray  # (N, 3) float64, metres, the scanner's frame
    amplitude: np.ndarray  # (N,) float32, dB
    reflectance: np.ndarray  # (N,) float32, dB
    gps_time: np.ndarray  # (N,) float64, LAS adjusted standard GPS seconds

    def __len__(self) -> int:
        return len(self.xyz)


def scan_grid(step_deg: float, model: VZ2000Model = VZ2000Model()) -> tuple[np.ndarray, np.ndarray]:
    """(azimuths (n_az,), elevations (n_el,)) in degrees of the panorama's beams."""
    az = np.arange(0.0, 360.0, step_deg)
    lo, hi = model.elevation_deg
    el = np.linspace(lo, hi, round((hi - lo) / step_deg) + 1)
    return az, el


def scan(
    model: VZ2000Model,
    caster: Caster,
    scene: Scene,
    T_world_tls: np.ndarray,
    start_ns: int,
    end_ns: int,
    step_deg: float,
    rng: np.random.Generator,
    columns_per_block: int = 240,
) -> Iterator[tuple[int, int, TlsScan]]:
    """Scan column block by column block: yields (columns done, total columns, points)."""
    az, el = scan_grid(step_deg, model)
    ce, se = np.cos(np.radians(el)), np.sin(np.radians(el))
    R, origin = T_world_tls[:3, :3], T_world_tls[:3, 3]
    col_ns = (end_ns - start_ns) / len(az)
    for c0 in range(0, len(az), columns_per_block):
        a = np.radians(az[c0 : c0 + columns_per_block])
        d_s = np.stack(
            [
                np.outer(np.cos(a), ce),
                np.outer(np.sin(a), ce),
                np.broadcast_to(se, (len(a), len(el))),
            ],
            axis=-1,
        ).reshape(-1, 3)
        t_ns = (start_ns + np.round((c0 + np.arange(len(a))) * col_ns).astype(np.int64)).repeat(
            len(el)
        )
        d_w = np.einsum("ij,kj->ik", d_s, R)
        hits = caster.cast(
            np.broadcast_to(origin, d_w.shape).astype(np.float32), d_w.astype(np.float32), t_ns
        )
        r = np.where(hits.hit, hits.t, 0.0).astype(np.float64)
        _, nir, flags = surface_albedo(
            caster, hits, (r * 3e-4 + 0.002).astype(np.float32), scene.markings
        )
        cos_i = np.clip(-np.einsum("ij,ij->i", hits.normal, d_w.astype(np.float32)), 0.0, 1.0)
        rho = np.where(flags & 2, 3.0, nir * cos_i)
        s = np.maximum(model.signal(r, rho), 1e-30)
        z = (np.log(s) - np.log(model.signal_threshold)) / model.threshold_softness
        p_det = 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))
        sigma = model.range_sigma_m * np.sqrt(np.maximum(1.0, model.sigma_ref_signal / s))
        r_meas = r + np.minimum(sigma, 0.2) * rng.standard_normal(len(r))
        ok = hits.hit & (r_meas >= model.min_range_m) & (r_meas <= model.max_range_m)
        ok &= rng.random(len(r)) < p_det
        idx = np.flatnonzero(ok)
        amp = 10.0 * np.log10(s[idx] / model.signal_threshold)
        refl_db = 10.0 * np.log10(np.maximum(rho[idx], 1e-4)) + 0.3 * rng.standard_normal(idx.size)
        yield (
            min(len(az), c0 + columns_per_block),
            len(az),
            TlsScan(
                d_s[idx] * r_meas[idx, None],
                amp.astype(np.float32),
                refl_db.astype(np.float32),
                unix_ns_to_adjusted_gps(t_ns[idx]),
            ),
        )


def concat(scans: list[TlsScan]) -> TlsScan:
    return TlsScan(
        np.concatenate([s.xyz for s in scans]) if scans else np.zeros((0, 3)),
        np.concatenate([s.amplitude for s in scans]) if scans else np.zeros(0, np.float32),
        np.concatenate([s.reflectance for s in scans]) if scans else np.zeros(0, np.float32),
        np.concatenate([s.gps_time for s in scans]) if scans else np.zeros(0),
    )


def write_las(path: str | os.PathLike, scan_: TlsScan, date: dt.date) -> None:
    """LAS 1.4, point format 6, millimetre integer coordinates, amplitude and reflectance as
    extra bytes (float32 dB), intensity = reflectance mapped from [-25, 5] dB to [0, 65535].
    Header dates and ids are fixed, so the same scan gives the same bytes."""
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.zeros(3)
    header.creation_date = date
    header.system_identifier = "RIEGL VZ-2000 (simulated)"
    header.generating_software = "lead-simulate"
    header.global_encoding.gps_time_type = laspy.header.GpsTimeType.STANDARD
    header.add_extra_dims(
        [
            laspy.ExtraBytesParams("amplitude", np.float32, description="echo amplitude [dB]"),
            laspy.ExtraBytesParams("reflectance", np.float32, description="reflectance [dB]"),
        ]
    )
    las = laspy.LasData(header)
    las.x, las.y, las.z = scan_.xyz[:, 0], scan_.xyz[:, 1], scan_.xyz[:, 2]
    las.intensity = np.round(np.clip((scan_.reflectance + 25.0) / 30.0, 0, 1) * 65535).astype(
        np.uint16
    )
    las.return_number = np.ones(len(scan_), np.uint8)
    las.number_of_returns = np.ones(len(scan_), np.uint8)
    las.gps_time = scan_.gps_time
    las.amplitude = scan_.amplitude
    las.reflectance = scan_.reflectance
    with OutputFile(path) as out:
        las.write(out.file)


_PLY_FIELDS = [
    ("x", "<f8"),
    ("y", "<f8"),
    ("z", "<f8"),
    ("amplitude", "<f4"),
    ("reflectance", "<f4"),
    ("gps_time", "<f8"),
]
_PLY_DTYPE = np.dtype(_PLY_FIELDS)


def write_ply(path: str | os.PathLike, scan_: TlsScan) -> None:
    """Binary little-endian PLY: double x, y, z (metres, scanner frame), float amplitude and
    reflectance (dB), double gps_time (LAS adjusted standard GPS seconds)."""
    rec = np.empty(len(scan_), _PLY_DTYPE)
    rec["x"], rec["y"], rec["z"] = scan_.xyz.T
    rec["amplitude"] = scan_.amplitude
    rec["reflectance"] = scan_.reflectance
    rec["gps_time"] = scan_.gps_time
    props = "".join(
        f"property {'double' if kind == '<f8' else 'float'} {name}\n" for name, kind in _PLY_FIELDS
    )
    head = (
        "ply\nformat binary_little_endian 1.0\n"
        "comment simulated RIEGL VZ-2000 scan, scanner's own frame, metres\n"
        f"element vertex {len(scan_)}\n{props}end_header\n"
    )
    with OutputFile(path) as out:
        out.file.write(head.encode("ascii"))
        out.file.write(rec.tobytes())


def read_ply_xyz(path: str | os.PathLike) -> np.ndarray:
    """The x, y, z (N, 3) of a PLY written by `write_ply` (for tests and tools without open3d)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    rec = np.frombuffer(data[end:], _PLY_DTYPE)
    return np.stack([rec["x"], rec["y"], rec["z"]], axis=1)


# The simulated camera's field of view (`simulate.camera_intrinsics`: 3:2, square pixels).
CAMERA_FOV_DEG = (41.3, 28.2)


def place_tripod(
    rng: np.random.Generator,
    scene: Scene,
    caster: Caster,
    T_world_vehicle: np.ndarray,
    T_world_lidar: np.ndarray,
    window_ns: tuple[int, int],
    spots: int = 24,
) -> np.ndarray:
    """`T_world_tls` of a levelled tripod where a surveyor would put it to match the camera's
    view: beside the front of the parked vehicle, close to the sensors (1.8 to 3.5 m to one
    side of the vehicle's axis, from 0.5 m behind to 2 m ahead of the Tele-15), never inside
    the camera's field of view (legs included), with the head raised to about the camera's
    height (1.75 to 1.95 m), on a free spot of road or sidewalk where no car passes during the
    scan (`window_ns`), random heading. Of up to `spots` such spots it takes the one that sees
    the most of what the camera sees within 300 m: the nearer the scanner's viewpoint to the
    camera's, the fewer surfaces the camera sees that the scan misses (its shadows)."""
    from rig.errors import RigError
    from rig.geometry import invert, make_T, rotation_from_rpy

    s = scene.street
    targets = _camera_view(caster, T_world_lidar)
    T_lidar_world = invert(T_world_lidar)
    x_lidar = float((invert(T_world_vehicle) @ T_world_lidar)[0, 3])
    # The camera sits beside the Tele-15, looking along its x axis: a tripod (legs 0.6 m
    # out) stays outside its horizontal field of view with a margin.
    tan_edge = np.tan(np.radians(CAMERA_FOV_DEG[0] / 2 + 4.0))
    best: tuple[float, np.ndarray] | None = None
    tried = 0
    for _ in range(400):
        local = np.array(
            [
                x_lidar + rng.uniform(-0.5, 2.0),
                rng.choice([-1.0, 1.0]) * rng.uniform(1.8, 3.5),
                0.0,
                1.0,
            ]
        )
        x, y = (T_world_vehicle @ local)[:2]
        if (
            abs(y) > s.road_half_width + s.sidewalk_width - 0.6
            or abs(abs(y) - s.road_half_width) < 0.3
        ):
            continue
        in_lidar = T_lidar_world @ np.array([x, y, float(T_world_lidar[2, 3]), 1.0])
        if in_lidar[0] > 0 and abs(in_lidar[1]) - 0.6 < in_lidar[0] * tan_edge:
            continue  # the camera would see it
        o = scene.obstacles
        if len(o) and np.any(
            (x > o[:, 0] - 0.4) & (x < o[:, 2] + 0.4) & (y > o[:, 1] - 0.4) & (y < o[:, 3] + 0.4)
        ):
            continue
        if _run_over(scene, x, y, window_ns):
            continue
        z = float(s.ground_z(np.array(y))) + rng.uniform(1.75, 1.95)
        tilt = rng.normal(0.0, np.radians(0.03), 2)
        T = make_T(rotation_from_rpy(tilt[0], tilt[1], rng.uniform(0, 2 * np.pi)), [x, y, z])
        seen = _visible_fraction(caster, np.array([x, y, z]), targets)
        if best is None or seen > best[0]:
            best = (seen, T)
        tried += 1
        if tried >= spots:
            break
    if best is None or best[0] < 0.3:
        raise RigError("found no spot for the TLS tripod that sees what the camera sees")
    return best[1]


def _run_over(scene: Scene, x: float, y: float, window_ns: tuple[int, int]) -> bool:
    """Does a moving car come within 3.5 m of (x, y) during the window?"""
    t = np.linspace(window_ns[0], window_ns[1], 41).astype(np.int64)
    for m in scene.movers:
        p = m.positions(t)
        if np.any(np.hypot(p[:, 0] - x, p[:, 1] - y) < 3.5):
            return True
    return False


def _camera_view(caster: Caster, T_world_lidar: np.ndarray) -> np.ndarray:
    """Surface points (M, 3) the camera sees within 300 m, on a coarse grid of its field of
    view (seen from the Tele-15, 10 cm from the camera and looking the same way)."""
    half_w, half_h = (np.radians(a / 2) for a in CAMERA_FOV_DEG)
    az, el = np.meshgrid(np.linspace(-half_w, half_w, 31), np.linspace(-half_h, half_h, 23))
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
    d_w = np.einsum("ij,kj->ik", d, T_world_lidar[:3, :3])
    o = np.broadcast_to(T_world_lidar[:3, 3], d_w.shape)
    hits = caster.cast(o.astype(np.float32), d_w.astype(np.float32))
    ok = hits.t < 300.0
    return o[ok] + hits.t[ok, None] * d_w[ok]


def _visible_fraction(caster: Caster, origin: np.ndarray, targets: np.ndarray) -> float:
    if len(targets) == 0:
        return 1.0
    v = targets - origin
    dist = np.linalg.norm(v, axis=1)
    hits = caster.cast(
        np.broadcast_to(origin, v.shape).astype(np.float32), (v / dist[:, None]).astype(np.float32)
    )
    return float(np.mean(hits.t > dist - 0.05))
