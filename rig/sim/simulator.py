"""`simulate`: a whole capture (Tele-15 + camera + VZ-2000 + GNSS) of a procedural street, plus
its ground truth, in the capture layout of `rig.capture`.

Steps: street -> drive -> rig mounting -> traffic -> LiDAR stream (pcap / LVX) -> camera frames
(+ true depth of the station frames) -> a TLS scan per station (LAS + PLY) -> GNSS log -> truth ->
rig.yaml. Everything is drawn from numpy Generators seeded by `seed` alone (one stream per part,
`presets.STREAMS`), and no file carries a wall-clock date, so the same seed gives the same bytes.

The capture is written into a temporary folder beside `out_dir` and renamed at the end: an
interrupted run leaves nothing partial behind.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import os
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from rig.camera import Intrinsics
from rig.capture import (
    LAYOUT,
    CameraSpec,
    GnssSpec,
    IntrinsicsSpec,
    LidarSpec,
    RigSpec,
    StationSpec,
    save_rig,
)
from rig.errors import RigError
from rig.files import TEMP_MARK, OutputFile, replace_folder, temp_path
from rig.frames import write_frames
from rig.geometry import invert, make_T, random_perturbation
from rig.livox import TimestampType
from rig.recording import (
    DEVICE_TYPE_TELE15,
    LIVOX_DATA_PORT,
    LIVOX_IMU_SOURCE_PORT,
    LIVOX_POINT_SOURCE_PORT,
    LvxDevice,
    LvxWriter,
    PcapWriter,
)
from rig.sim import camera as simcam
from rig.sim import tele15, vz2000
from rig.sim.nmea import GeoOrigin, rmc_log
from rig.sim.presets import Preset, get_preset, rng_for
from rig.sim.raycast import Caster
from rig.sim.scene import Scene, build_street, ego_mover
from rig.sim.traffic import plan_traffic
from rig.sim.trajectory import Trajectory, plan_drive
from rig.sim.truth import (
    TRUTH_DIR,
    FrameTruth,
    MoverTruth,
    StationTruth,
    Truth,
    save_truth,
    write_trajectory,
)

SimulateCallback = Callable[[str, int, int], None]  # (stage, done, total)

FULL_WIDTH, FULL_HEIGHT = 1536, 1024
HFOV_DEG = 41.3
FRAME_PERIOD_NS = 100_000_000
LIDAR_IP, HOST_IP = "192.168.1.112", "192.168.1.50"
BROADCAST_CODE = "0TFDG3U99101431"  # a made-up Tele-15 serial + suffix 1
FORMATS = ("pcap", "lvx")
WINDOW_MARGIN_NS = 100_000_000  # rig.yaml's windows sit this far inside the exact stops
LIDAR_CHUNK_S = 0.25  # LiDAR rays cast per batch (memory vs. overhead)


@dataclass(frozen=True)
class StageStats:
    """One step of a simulation: what it made (`items` of `unit`) in `seconds` of wall-clock time
    and `cpu_seconds` of the process's CPU time (every thread)."""

    name: str
    seconds: float
    items: int
    unit: str
    cpu_seconds: float = 0.0

    @property
    def rate(self) -> float:
        return self.items / self.seconds if self.seconds > 0 else float("inf")


@dataclass(frozen=True)
class SimulationResult:
    out_dir: Path
    preset: str
    seed: int
    stages: tuple[StageStats, ...]
    counts: dict[str, int] = field(default_factory=dict)

    def stage(self, name: str) -> StageStats:
        return next(s for s in self.stages if s.name == name)


def _noop(stage: str, done: int, total: int) -> None:
    pass


def simulate(
    out_dir: str | os.PathLike,
    preset: str | Preset = "tiny",
    seed: int = 0,
    *,
    formats: Sequence[str] = FORMATS,
    bayer: str | None = None,
    time_sync: str = "ptp",
    force: bool = False,
    progress: SimulateCallback | None = None,
) -> SimulationResult:
    """Simulate a capture into `out_dir` (which must be absent or empty unless `force`).

    formats: LiDAR containers to write, the first is rig.yaml's `lidar.recording`.
    bayer: None for RGB PNG frames, or a pattern ("RG", ...) for single-channel Bayer PNGs.
    time_sync: "ptp" (timestamp type 1) or "gps" (type 3, PPS + GPRMC).
    """
    p = get_preset(preset) if isinstance(preset, str) else preset
    formats = tuple(formats)
    if not formats or any(f not in FORMATS for f in formats) or len(set(formats)) != len(formats):
        raise RigError(f"formats must be distinct entries of {list(FORMATS)}, got {list(formats)}")
    if time_sync not in ("ptp", "gps"):
        raise RigError(f"time_sync must be 'ptp' or 'gps', got {time_sync!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise RigError(f"seed must be a non-negative integer, got {seed!r}")
    # normalised, so that "." or "a/.." name a folder with a parent to put the temporary beside
    out = Path(os.path.abspath(out_dir))
    if not out.name:
        raise RigError(f"{out_dir}: cannot simulate into the file system's root")
    if out.exists() and not out.is_dir():
        raise RigError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise RigError(f"{out}: folder is not empty (use --force to replace it)")
    created = _make_parents(out)
    _remove_stale_partials(out)
    tmp = temp_path(out)
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir()
    except OSError as err:
        _remove_created(created)
        raise RigError(f"{out}: cannot create the folder ({err.strerror})") from None
    try:
        stages, counts = _simulate_into(
            tmp, p, int(seed), formats, bayer, time_sync, progress or _noop
        )
        replace_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_created(created)
        raise
    return SimulationResult(out, p.name, int(seed), stages, counts)


def _make_parents(out: Path) -> Path | None:
    """Create OUT's missing parent folders; returns the topmost one created (None if all were
    there), for removal when the run fails. RigError if a parent is a file or not writable."""
    missing = [a for a in out.parents if not a.exists()]
    blocking = [a for a in out.parents if a.exists() and not a.is_dir()]
    if blocking:
        raise RigError(f"{out}: cannot create the folder, {blocking[-1]} is not a folder")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise RigError(f"{out}: cannot create the folder ({err.strerror})") from None
    return missing[-1] if missing else None


def _remove_created(top: Path | None) -> None:
    """Remove the parent folders `_make_parents` created (only while they are still empty)."""
    if top is None:
        return
    for d in [*sorted((p for p in top.rglob("*") if p.is_dir()), reverse=True), top]:
        try:
            d.rmdir()
        except OSError:
            return


def _remove_stale_partials(out: Path) -> None:
    """Temporary folders of earlier runs for the same OUT whose process is gone (killed hard)."""
    for tmp in out.parent.glob(f".{out.name}{TEMP_MARK}*"):
        try:
            pid = int(tmp.name.rsplit("-", 1)[1])
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(tmp, ignore_errors=True)
        except (ValueError, PermissionError):
            continue


# --- the pieces ------------------------------------------------------------------------------------


def start_time_ns(seed: int) -> int:
    """A plausible UTC start (spring/summer 2024, daytime), different per seed."""
    rng = rng_for(seed, "time")
    day = dt.datetime(2024, 4, 1, tzinfo=dt.UTC) + dt.timedelta(days=int(rng.integers(0, 150)))
    start = day + dt.timedelta(seconds=int(rng.integers(7 * 3600, 15 * 3600)))
    return int(start.timestamp()) * 1_000_000_000 + int(rng.integers(0, 1_000_000_000))


def camera_intrinsics(rng: np.random.Generator, scale: float) -> Intrinsics:
    """The FLIR camera (1536 x 1024, 41.3 degrees wide, square pixels, mild barrel distortion),
    as calibrated, resized by `scale`. Square pixels on a 3:2 sensor make it 28.2 degrees high:
    the 41.3 x 31.3 often quoted for this lens is a 4:3 sensor's and cannot hold at 1536 x 1024."""
    f = FULL_WIDTH / (2.0 * np.tan(np.radians(HFOV_DEG) / 2.0)) * rng.uniform(0.995, 1.005)
    k = Intrinsics(
        FULL_WIDTH,
        FULL_HEIGHT,
        float(f),
        float(f * rng.uniform(0.999, 1.001)),
        float((FULL_WIDTH - 1) / 2 + rng.normal(0, 4.0)),
        float((FULL_HEIGHT - 1) / 2 + rng.normal(0, 4.0)),
        (float(rng.uniform(-0.1, -0.05)), float(rng.uniform(0.0, 0.03)), 0.0, 0.0, 0.0),
    )
    return k if scale == 1.0 else k.scaled(scale)


def frame_times(rng: np.random.Generator, start_ns: int, end_ns: int) -> np.ndarray:
    """Exposure instants (LiDAR clock): 10 Hz with the trigger's ~0.3 ms jitter."""
    first = start_ns + int(rng.integers(0, FRAME_PERIOD_NS))
    n = (end_ns - first - 2_000_000) // FRAME_PERIOD_NS + 1
    jitter = np.round(rng.normal(0.0, 300_000, n)).astype(np.int64)
    return first + FRAME_PERIOD_NS * np.arange(n, dtype=np.int64) + jitter


@dataclass(frozen=True)
class World:
    """What a seed simulates, before any sensor: the street with its traffic, the drive, the
    sensors' mounting on the vehicle, and the ray caster of it all."""

    scene: Scene
    traj: Trajectory
    caster: Caster
    T_vehicle_lidar: np.ndarray
    T_vehicle_cam: np.ndarray


def build_world(p: Preset, seed: int) -> World:
    """Street, drive, mounting and traffic of a seed (no files)."""
    stations_x = tuple(k * p.station_gap_m for k in range(p.n_stations))
    scene = build_street(rng_for(seed, "scene"), p.street_length_m, stations_x)
    traj = plan_drive(
        rng_for(seed, "trajectory"),
        start_time_ns(seed),
        lead_in_m=0.0,
        station_gap_m=p.station_gap_m,
        lead_out_m=0.0,
        n_stations=p.n_stations,
        dwell_s=p.dwell_s,
        cruise_mps=p.cruise_mps,
        lane_y=scene.street.ego_lane_y,
    )
    T_vl, T_vc = tele15.mounting(rng_for(seed, "rig"))
    movers = plan_traffic(
        rng_for(seed, "scene", 1), scene.street, traj, p.n_moving_cars, p.cruise_mps
    )
    scene = scene.with_movers(movers)
    return World(scene, traj, Caster(scene.parts, movers), T_vl, T_vc)


def _write_lidar(root: Path, w: World, p: Preset, seed: int, formats, time_sync, progress) -> dict:
    ts_type = TimestampType.GPS if time_sync == "gps" else TimestampType.PTP
    rng = rng_for(seed, "tele15")
    setup = tele15.LidarSetup(
        model=tele15.Tele15Model(),
        T_vehicle_lidar=w.T_vehicle_lidar,
        start_ns=w.traj.t0_ns + int(rng.integers(0, 400_000)),
        end_ns=w.traj.end_ns,
        power_on_ns=w.traj.t0_ns - int(rng.integers(60, 600)) * 1_000_000_000,
        timestamp_type=int(ts_type),
        seed=seed,
        chunk_packets=max(50, int(LIDAR_CHUNK_S * 1e9 / tele15.PACKET_INTERVAL_NS)),
    )
    (root / "lidar").mkdir(exist_ok=True)
    net = rng_for(seed, "network")
    total = tele15.n_packets(setup)
    counts = {"lidar_packets": 0, "imu_packets": 0, "lidar_returns": 0}
    # Every writer commits when the stream is complete; an exception aborts them all.
    with contextlib.ExitStack() as files:
        pcap: PcapWriter | None = None
        lvx: LvxWriter | None = None
        if "pcap" in formats:
            pcap = files.enter_context(PcapWriter(root / LAYOUT["lidar_pcap"]))
        if "lvx" in formats:
            device = LvxDevice(broadcast_code=BROADCAST_CODE, device_type=DEVICE_TYPE_TELE15)
            lvx = files.enter_context(LvxWriter(root / LAYOUT["lidar_lvx"], devices=[device]))
        done = 0
        for chunk in tele15.stream(setup, w.caster, w.scene, w.traj, rng):
            buf, offsets, lengths, capture_ns, ports = _interleave(chunk, net)
            if pcap is not None:
                pcap.write_datagrams(
                    buf, offsets, lengths, capture_ns, (LIDAR_IP, LIVOX_POINT_SOURCE_PORT),
                    (HOST_IP, LIVOX_DATA_PORT), src_ports=ports,
                )  # fmt: skip
            if lvx is not None:
                lvx.write_datagrams(buf, offsets, lengths, 0)
            done += len(chunk.point_rows)
            counts["lidar_packets"] += len(chunk.point_rows)
            counts["imu_packets"] += len(chunk.imu_rows)
            counts["lidar_returns"] += chunk.n_returns
            progress("lidar", done, total)
    counts["lidar_points"] = counts["lidar_packets"] * tele15.POINTS_PER_PACKET
    return counts


def _interleave(chunk: tele15.LidarChunk, rng: np.random.Generator):
    """Point and IMU datagrams of a chunk in arrival order at the host: a packet leaves after its
    last sample and crosses the network in 60-260 us (IMU packets leave at once)."""
    n_pt, n_imu = len(chunk.point_rows), len(chunk.imu_rows)
    arrive = np.concatenate(
        [
            chunk.point_times_ns + tele15.PACKET_INTERVAL_NS + rng.integers(60_000, 260_000, n_pt),
            chunk.imu_times_ns + rng.integers(60_000, 260_000, n_imu),
        ]
    )
    order = np.argsort(arrive, kind="stable")
    sizes = np.concatenate(
        [np.full(n_pt, chunk.point_rows.shape[1]), np.full(n_imu, chunk.imu_rows.shape[1])]
    ).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    buf = np.concatenate([chunk.point_rows.reshape(-1), chunk.imu_rows.reshape(-1)])
    ports = np.concatenate(
        [np.full(n_pt, LIVOX_POINT_SOURCE_PORT), np.full(n_imu, LIVOX_IMU_SOURCE_PORT)]
    )
    return buf, starts[order], sizes[order], arrive[order], ports[order]


@dataclass(frozen=True)
class _Station:
    name: str
    stop_start_ns: int
    stop_end_ns: int
    window_ns: tuple[int, int]
    T_world_vehicle: np.ndarray
    T_world_lidar: np.ndarray
    T_world_tls: np.ndarray


def _stations(w: World, seed: int) -> list[_Station]:
    rng = rng_for(seed, "tls")
    out = []
    for k, stop in enumerate(w.traj.stops):
        mid = (stop.start_ns + stop.end_ns) // 2
        T_wv = w.traj.T_world_vehicle(mid)
        T_wl = T_wv @ w.T_vehicle_lidar
        out.append(
            _Station(
                name=f"ScanPos{k + 1:03d}",
                stop_start_ns=stop.start_ns,
                stop_end_ns=stop.end_ns,
                window_ns=(stop.start_ns + WINDOW_MARGIN_NS, stop.end_ns - WINDOW_MARGIN_NS),
                T_world_vehicle=T_wv,
                T_world_lidar=T_wl,
                T_world_tls=vz2000.place_tripod(
                    rng, w.scene, w.caster, T_wv, T_wl, (stop.start_ns, stop.end_ns)
                ),
            )
        )
    return out


def _write_camera(root, w: World, p: Preset, seed, intr, stations, bayer, progress):
    """Render and write every frame; the station frames' true depth and moving masks go to
    truth/. Returns (camera stamps, exposure times, {stem: (station, time, movers seen)})."""
    rng = rng_for(seed, "camera")
    offset_ns = int(rng.choice([-1, 1]) * rng.integers(2_000_000, 8_000_000))
    times = frame_times(rng, w.traj.t0_ns, w.traj.end_ns)
    cam = simcam.CameraRig.make(intr)
    truth_dir = root / TRUTH_DIR
    (truth_dir / "depth").mkdir(parents=True, exist_ok=True)
    (truth_dir / "moving").mkdir(exist_ok=True)
    station_frames: dict[str, tuple[str, int, list[str]]] = {}

    def frames() -> Iterator[np.ndarray]:
        for i, t in enumerate(times):
            T_wc = w.traj.T_world_vehicle(int(t)) @ w.T_vehicle_cam
            r = simcam.render(
                cam,
                w.caster,
                w.scene,
                T_wc,
                int(t),
                rng_for(seed, "camera", i + 1),
            )
            stem = f"frame_{i:06d}"
            at = [s for s in stations if s.window_ns[0] <= t <= s.window_ns[1]]
            if at:
                with OutputFile(truth_dir / "depth" / f"{stem}.npy") as out:
                    np.save(out.file, r.depth)
                _, png = cv2.imencode(".png", (r.moving + 1).astype(np.uint8))
                with OutputFile(truth_dir / "moving" / f"{stem}.png") as out:
                    out.file.write(png.tobytes())
                seen = sorted({w.caster.movers[k].name for k in np.unique(r.moving) if k >= 0})
                station_frames[stem] = (at[0].name, int(t), seen)
            progress("camera", i + 1, len(times))
            yield r.image

    fmt = "png" if bayer is None else "bayer-png"
    write_frames(root / LAYOUT["camera"], frames(), times + offset_ns, fmt=fmt, bayer=bayer)
    return offset_ns, times, station_frames


def _write_tls(
    root, w: World, p: Preset, seed, stations: list[_Station], progress
) -> dict[str, int]:
    model = vz2000.VZ2000Model()
    az, _ = vz2000.scan_grid(p.tls_step_deg, model)
    total = len(az) * len(stations)
    (root / LAYOUT["tls"]).mkdir(exist_ok=True)
    counts: dict[str, int] = {}
    keep = len(w.caster.movers)
    for k, st in enumerate(stations):
        w.caster.add_mover(ego_mover(st.T_world_vehicle, st.stop_start_ns))
        try:
            parts = []
            for done, _, pts in vz2000.scan(
                model, w.caster, w.scene, st.T_world_tls, st.stop_start_ns, st.stop_end_ns,
                p.tls_step_deg, rng_for(seed, "tls", k + 1),
            ):  # fmt: skip
                parts.append(pts)
                progress("tls", k * len(az) + done, total)
        finally:
            w.caster.without_movers(keep)
        scan = vz2000.concat(parts)
        date = dt.datetime.fromtimestamp(st.stop_start_ns // 1_000_000_000, dt.UTC).date()
        vz2000.write_las(root / LAYOUT["tls"] / f"{st.name}.las", scan, date)
        vz2000.write_ply(root / LAYOUT["tls"] / f"{st.name}.ply", scan)
        counts[st.name] = len(scan)
    return counts


def _simulate_into(root: Path, p: Preset, seed: int, formats, bayer, time_sync, progress):
    stages: list[StageStats] = []
    counts: dict[str, int] = {}

    def timed(name: str, unit: str, fn):
        t0, cpu0 = time.perf_counter(), time.process_time()
        result, items = fn()
        wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
        stages.append(StageStats(name, wall, int(items), unit, cpu))
        return result

    def scene_stage():
        progress("scene", 0, 1)
        world = build_world(p, seed)
        progress("scene", 1, 1)
        return world, world.scene.n_triangles

    w = timed("scene", "triangles", scene_stage)
    stations = _stations(w, seed)

    def lidar_stage():
        c = _write_lidar(root, w, p, seed, formats, time_sync, progress)
        counts.update(c)
        return None, c["lidar_points"]

    timed("lidar", "points", lidar_stage)
    intr = camera_intrinsics(rng_for(seed, "rig", 1), p.image_scale)

    def camera_stage():
        res = _write_camera(root, w, p, seed, intr, stations, bayer, progress)
        return res, len(res[1])

    offset_ns, times, station_frames = timed("camera", "frames", camera_stage)
    counts["camera_frames"] = len(times)
    counts["station_frames"] = len(station_frames)

    def tls_stage():
        c = _write_tls(root, w, p, seed, stations, progress)
        return c, sum(c.values())

    tls_counts = timed("tls", "points", tls_stage)
    counts["tls_points"] = sum(tls_counts.values())
    az, el = vz2000.scan_grid(p.tls_step_deg)
    counts["tls_rays"] = len(az) * len(el) * len(stations)

    def gnss_stage():
        progress("gnss", 0, 1)
        text = rmc_log(w.traj, GeoOrigin.random(rng_for(seed, "gnss")), rng_for(seed, "gnss", 1))
        (root / "gnss").mkdir(exist_ok=True)
        with OutputFile(root / LAYOUT["gnss"]) as out:
            out.file.write(text.encode("ascii"))
        progress("gnss", 1, 1)
        return None, text.count("\n")

    timed("gnss", "fixes", gnss_stage)

    def truth_stage():
        progress("truth", 0, 1)
        _write_truth_and_rig(
            root,
            w,
            p,
            seed,
            formats,
            bayer,
            time_sync,
            intr,
            offset_ns,
            stations,
            station_frames,
            tls_counts,
        )
        progress("truth", 1, 1)
        return None, len(stations)

    timed("truth", "stations", truth_stage)
    return tuple(stages), counts


def _mat(T: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(T, np.float64)]


def _write_truth_and_rig(
    root, w: World, p: Preset, seed, formats, bayer, time_sync, intr, offset_ns, stations,
    station_frames, tls_counts,
) -> None:  # fmt: skip
    truth_dir = root / TRUTH_DIR
    t_grid = np.arange(w.traj.t0_ns, w.traj.end_ns + 1, 10_000_000, dtype=np.int64)
    R, t = tele15.lidar_poses(w.traj, w.T_vehicle_lidar, t_grid)
    write_trajectory(truth_dir / "trajectory.csv", t_grid, make_T(R, t))
    T_cl = invert(w.T_vehicle_cam) @ w.T_vehicle_lidar
    frames = [
        FrameTruth(
            stem=stem,
            station=st,
            timestamp_ns=int(t_exp + offset_ns),
            lidar_time_ns=int(t_exp),
            depth=f"depth/{stem}.npy",
            moving=f"moving/{stem}.png",
            moving_objects=seen,
        )
        for stem, (st, t_exp, seen) in sorted(station_frames.items())
    ]
    truth = Truth(
        preset=p.name,
        seed=seed,
        world="x along the street (drive direction), y left, z up; origin on the road centre line at the start",
        T_cam_lidar=_mat(T_cl),
        T_vehicle_lidar=_mat(w.T_vehicle_lidar),
        T_vehicle_cam=_mat(w.T_vehicle_cam),
        camera_time_offset_ns=int(offset_ns),
        time_sync=time_sync,
        trajectory="trajectory.csv",
        stations=[
            StationTruth(
                name=s.name,
                T_lidar_tls=_mat(invert(s.T_world_lidar) @ s.T_world_tls),
                T_world_tls=_mat(s.T_world_tls),
                T_world_lidar=_mat(s.T_world_lidar),
                static_window_ns=[s.stop_start_ns, s.stop_end_ns],
                scan_window_ns=[s.stop_start_ns, s.stop_end_ns],
                tls_points=int(tls_counts[s.name]),
                frames=[f.stem for f in frames if f.station == s.name],
            )
            for s in stations
        ],
        frames=frames,
        movers=[
            MoverTruth(
                name=m.name, origin=list(m.origin), yaw=m.yaw, speed_mps=m.speed_mps, t0_ns=m.t0_ns
            )
            for m in w.scene.movers
        ],
    )
    save_truth(truth, truth_dir)
    rng = rng_for(seed, "init")
    rig_stations = [
        StationSpec(
            name=s.name,
            scan=f"{LAYOUT['tls']}/{s.name}.las",
            window_ns=list(s.window_ns),
            T_lidar_tls_init=_mat(
                invert(s.T_world_lidar)
                @ s.T_world_tls
                @ random_perturbation(rng, p.init_error_m, p.init_error_deg)
            ),
        )
        for s in stations
    ]
    measured_T_cl = random_perturbation(rng, p.extrinsic_error_m, p.extrinsic_error_deg) @ T_cl
    paths = {"pcap": LAYOUT["lidar_pcap"], "lvx": LAYOUT["lidar_lvx"]}
    spec = RigSpec(
        version=1,
        name=f"simulated {p.name} capture, seed {seed}",
        lidar=LidarSpec(
            model="Livox Tele-15 (simulated)",
            recording=paths[formats[0]],
            alternates=[paths[f] for f in formats[1:]],
        ),
        camera=CameraSpec(
            model="FLIR 1536x1024, 12 mm (simulated)",
            frames=LAYOUT["camera"],
            intrinsics=IntrinsicsSpec.from_intrinsics(intr),
            time_offset_ns=int(offset_ns),
            bayer=bayer,
        ),
        T_cam_lidar=_mat(measured_T_cl),
        gnss=GnssSpec(nmea=LAYOUT["gnss"]),
        stations=rig_stations,
    )
    save_rig(spec, root)
