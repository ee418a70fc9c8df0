"""`lead-calibrate`'s pipeline: per TLS station of a capture, the MEMS points of its window are
accumulated, registered to its scan, judged, and the result written to `CAPTURE/calibration.yaml`
with QA pictures in `CAPTURE/qa/`.

    run = calibrate("CAPTURE", CalibrateConfig())      # nothing written yet
    write_outputs(run, cfg)                             # calibration.yaml + qa/*.png, atomically

Steps per station: window (rig.yaml's, or the detected still interval) -> accumulate (static,
or deskewed with KISS-ICP odometry) -> read the scan -> align (initial guess, fallback to global
registration) -> quality -> verdict. Optionally `refine_extrinsic` refines `T_cam_lidar` from
the accepted stations' frames (`dataset.extrinsic`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from dataset import calibration_file as cf
from dataset.accumulate import (
    AccumulateConfig,
    Accumulated,
    accumulate,
    collect,
    detect_still_windows,
    pick_window,
)
from dataset.errors import CalibrationFileError, StationError
from dataset.extrinsic import RefineConfig, Refinement, prepare, refine
from dataset.qa import caption, overlay, residual_histogram, write_png
from dataset.registration import Alignment, RegistrationConfig, align
from dataset.tls import TlsScan, read_tls
from rig.camera import Intrinsics
from rig.capture import Capture, IntrinsicsSpec, open_capture
from rig.files import OutputFolder
from rig.frames import FrameFolder
from rig.geometry import transform_points
from rig.recording import open_recording
from rig.settings import validate

QA_DIR = "qa"
Progress = Callable[[str, str], None]  # (station, step)


class QaConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = True
    point_radius_px: int = Field(default=1, ge=0)
    histogram_range_m: float = Field(default=0.15, gt=0)


class CalibrateConfig(BaseModel):
    """lead-calibrate's whole configuration (YAML: the same keys; unknown keys are errors)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    accumulate: AccumulateConfig = Field(default_factory=AccumulateConfig)
    registration: RegistrationConfig = Field(default_factory=RegistrationConfig)
    qa: QaConfig = Field(default_factory=QaConfig)
    # Refine T_cam_lidar from the accepted stations' frames (`dataset.extrinsic`; applied only
    # when it raises the score enough). On by default: a factory extrinsic off by 0.1 degree of
    # pitch (~1 px) already puts the ground truth of the far ground 0.8 % off (issue 5's demo
    # streets), and the stations give what it needs for free.
    refine_extrinsic: bool = True
    refine: RefineConfig = Field(default_factory=RefineConfig)
    refine_frames_per_station: int = Field(default=4, ge=1)


def config_from_dict(data: dict | None, source: str = "config") -> CalibrateConfig:
    """A CalibrateConfig from parsed YAML (None: the defaults); CalibrationFileError naming
    each bad key otherwise."""
    if data is None:
        return CalibrateConfig()
    if not isinstance(data, dict):
        raise CalibrationFileError(f"{source}: expected a mapping, got {type(data).__name__}")
    return validate(CalibrateConfig, data, source, CalibrationFileError)


def config_dict(cfg: CalibrateConfig) -> dict:
    """The resolved config as plain data (YAML keys, e.g. `registration.global`)."""
    return cfg.model_dump(mode="json", by_alias=True)


# --- records --------------------------------------------------------------------------------


@dataclass(frozen=True)
class StationResult:
    """One station calibrated: where its scan came from, what was accumulated, the alignment."""

    name: str
    scan: TlsScan
    accumulated: Accumulated
    alignment: Alignment
    seconds: float

    @property
    def accepted(self) -> bool:
        return self.alignment.accepted


@dataclass(frozen=True)
class CalibrationRun:
    """A capture calibrated (in memory). T_cam_lidar: the extrinsic in use (refined or not)."""

    capture: Capture
    stations: tuple[StationResult, ...]
    intrinsics: Intrinsics
    T_cam_lidar: np.ndarray
    refinement: Refinement | None
    config: CalibrateConfig

    @property
    def all_accepted(self) -> bool:
        return all(s.accepted for s in self.stations)


# --- the pipeline ---------------------------------------------------------------------------


def calibrate(
    capture_dir,
    cfg: CalibrateConfig | None = None,
    *,
    stations: list[str] | None = None,
    refine_extrinsic: bool | None = None,
    progress: Progress | None = None,
) -> CalibrationRun:
    """Calibrate the stations of a capture (all, or `stations` by name). Writes nothing.
    refine_extrinsic: None takes `cfg.refine_extrinsic`; without an accepted station there is
    nothing to refine from and T_cam_lidar stays as given."""
    cfg = cfg or CalibrateConfig()
    if refine_extrinsic is None:
        refine_extrinsic = cfg.refine_extrinsic
    tell = progress or (lambda station, step: None)
    cap = open_capture(capture_dir)
    names = _station_names(cap, stations)
    windows = _windows(cap, names, cfg.accumulate, tell)
    tell("*", "reading the LiDAR recording")
    with open_recording(cap.lidar_recording) as rec:
        data = collect(rec, windows, cfg.accumulate)
    results = tuple(_station(cap, name, data[name], cfg, tell) for name in names)
    T_cam_lidar, refinement = cap.T_cam_lidar, None
    if refine_extrinsic and any(r.accepted for r in results):
        tell("*", "refining T_cam_lidar")
        refinement = refine_T_cam_lidar(cap, results, cfg)
        T_cam_lidar = refinement.T_cam_lidar
    return CalibrationRun(cap, results, cap.intrinsics, T_cam_lidar, refinement, cfg)


def _station_names(cap: Capture, wanted: list[str] | None) -> list[str]:
    if not cap.station_names:
        raise StationError(f"{cap.root}: rig.yaml lists no TLS station to calibrate")
    if not wanted:
        return cap.station_names
    unknown = [n for n in wanted if n not in cap.station_names]
    if unknown:
        raise StationError(f"{cap.root}: no station {unknown[0]!r}, have {cap.station_names}")
    return list(dict.fromkeys(wanted))


def _windows(cap: Capture, names, cfg: AccumulateConfig, tell: Progress) -> dict:
    windows = {n: tuple(cap.station(n).window_ns) for n in names}
    if cfg.window == "detect":
        tell("*", "detecting still windows")
        with open_recording(cap.lidar_recording) as rec:
            still = detect_still_windows(rec, cfg)
        windows = {n: pick_window(w, still, n) for n, w in windows.items()}
    return windows


def _station(cap: Capture, name: str, data, cfg: CalibrateConfig, tell: Progress) -> StationResult:
    start = time.perf_counter()
    tell(name, "accumulating")
    acc = accumulate(data, cfg.accumulate)
    tell(name, "reading the scan")
    scan = read_tls(cap.scan_path(name))
    tell(name, "registering")
    alignment = align(acc.points, scan.points, cap.T_lidar_tls_init(name), cfg.registration)
    return StationResult(name, scan, acc, alignment, time.perf_counter() - start)


# --- station frames -------------------------------------------------------------------------


def station_frames(cap: Capture, window_ns, limit: int | None = None) -> list[int]:
    """Indices of the camera frames inside a window (LiDAR clock), middle first; the frame
    nearest the window's middle when none falls inside."""
    frames = FrameFolder(cap.camera_frames, bayer=cap.rig.camera.bayer)
    t = np.asarray(frames.timestamps_ns, np.int64) - int(cap.rig.camera.time_offset_ns)
    mid = (window_ns[0] + window_ns[1]) // 2
    inside = np.flatnonzero((t >= window_ns[0]) & (t <= window_ns[1]))
    if len(inside) == 0:
        inside = np.array([int(np.argmin(np.abs(t - mid)))])
    order = inside[np.argsort(np.abs(t[inside] - mid), kind="stable")]
    return [int(i) for i in order[:limit]]


def refine_T_cam_lidar(cap: Capture, results, cfg: CalibrateConfig) -> Refinement:
    """Refine cap's T_cam_lidar from the accepted stations' frames (`dataset.extrinsic`)."""
    frames = FrameFolder(cap.camera_frames, bayer=cap.rig.camera.bayer)
    accepted = [s for s in results if s.accepted]
    refine_cfg = cfg.refine
    if refine_cfg.method == "mi" and any(st.scan.intensity is None for st in accepted):
        # a scan without reflectance (XYZ, some PLY/PCD files) has only its geometry to offer
        refine_cfg = refine_cfg.model_copy(update={"method": "edges"})
    prepared = []
    for st in accepted:
        pts = transform_points(st.alignment.T_lidar_tls, st.scan.points)
        images = [
            frames.load(i)
            for i in station_frames(cap, st.accumulated.window_ns, cfg.refine_frames_per_station)
        ]
        if refine_cfg.method == "mi":  # one still camera: its frames averaged into one
            images = [images]
        for image in images:
            prepared.append(
                prepare(image, pts, cap.intrinsics, cap.T_cam_lidar, refine_cfg, st.scan.intensity)
            )
    if not prepared:
        raise StationError("--refine-extrinsic needs at least one accepted station")
    return refine(prepared, cap.intrinsics, cap.T_cam_lidar, refine_cfg)


# --- outputs --------------------------------------------------------------------------------


def _matrix(T: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(T)]


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _vector(v: np.ndarray) -> list[float] | None:
    v = np.asarray(v, dtype=np.float64)
    return [float(x) for x in v] if np.all(np.isfinite(v)) else None


def station_entry(st: StationResult, root: Path) -> cf.StationEntry:
    a, q = st.alignment, st.alignment.quality
    c = q.conditioning
    acc = st.accumulated
    scan = st.scan.path
    return cf.StationEntry(
        verdict="accepted" if a.accepted else "rejected",
        reason=a.reason,
        T_lidar_tls=_matrix(a.T_lidar_tls) if a.accepted else None,
        method=a.method,
        scan=str(scan.relative_to(root)) if scan.is_relative_to(root) else str(scan),
        scan_points=len(st.scan),
        quality=cf.QualityEntry(
            fitness=float(q.fitness),
            inlier_rmse_m=_finite(q.inlier_rmse_m),
            overlap=float(q.overlap),
            condition=float(c.ratio),
            weak_direction=c.weak,
            std_translation_m=_vector(c.std_translation_m),
            std_rotation_deg=_vector(c.std_rotation_deg),
            settled_m=_finite(q.settled_m),
            settled_deg=_finite(q.settled_deg),
            correspondences=len(q.residuals_m),
        ),
        accumulation=cf.AccumulationEntry(
            method=acc.method,
            window_ns=[int(acc.window_ns[0]), int(acc.window_ns[1])],
            points=len(acc.points),
            sweeps=acc.n_sweeps,
            moved_m=float(acc.moved_m),
        ),
        seconds=round(st.seconds, 3),
    )


REFINEMENT_METHODS = {
    "mi": "mutual information (TLS reflectance vs image grey levels)",
    "edges": "edge alignment (TLS depth edges vs Canny image edges)",
}


def refinement_entry(r: Refinement) -> cf.RefinementEntry:
    return cf.RefinementEntry(
        method=REFINEMENT_METHODS[r.method],
        applied=r.applied,
        reason=r.reason,
        score_before=r.score_before,
        score_after=r.score_after,
        frames=r.frames,
        delta_rotation_deg=r.delta_rotation_deg,
        delta_translation_m=r.delta_translation_m,
        std_rotation_deg=[float(x) for x in r.std_rotation_deg],
        std_translation_m=[float(x) for x in r.std_translation_m],
        T_cam_lidar_before=_matrix(r.T_cam_lidar_before),
        T_cam_lidar_refined=_matrix(r.T_cam_lidar_refined),
    )


def calibration_document(
    run: CalibrationRun, created_by: str, keep: dict | None = None
) -> cf.CalibrationFile:
    """The calibration.yaml content; `keep`: entries of other stations to carry over."""
    stations = dict(keep or {})
    stations.update({st.name: station_entry(st, run.capture.root) for st in run.stations})
    order = [n for n in run.capture.station_names if n in stations]
    return cf.CalibrationFile(
        capture=run.capture.root.resolve().name,
        created_by=created_by,
        intrinsics=IntrinsicsSpec.from_intrinsics(run.intrinsics),
        T_cam_lidar=_matrix(run.T_cam_lidar),
        extrinsic_refinement=None if run.refinement is None else refinement_entry(run.refinement),
        stations={n: stations[n] for n in order},
        config=config_dict(run.config),
    )


def _kept_entries(run: CalibrationRun) -> dict:
    """The stations of an existing calibration.yaml that this run did not redo."""
    path = run.capture.root / cf.CALIBRATION_FILE
    done = {s.name for s in run.stations}
    if set(run.capture.station_names) <= done or not path.is_file():
        return {}
    try:
        old = cf.load(path)
    except CalibrationFileError as err:
        raise CalibrationFileError(
            f"{err}; calibrate every station (no --station) to replace it"
        ) from None
    return {
        n: e for n, e in old.stations.items() if n not in done and n in run.capture.station_names
    }


def qa_pictures(run: CalibrationRun) -> dict[str, np.ndarray]:
    """File name -> RGB image: per station the TLS over its middle camera frame, and the
    histogram of the MEMS-to-TLS residuals."""
    cap, cfg = run.capture, run.config.qa
    frames = FrameFolder(cap.camera_frames, bayer=cap.rig.camera.bayer)
    out = {}
    for st in run.stations:
        a = st.alignment
        index = station_frames(cap, st.accumulated.window_ns, 1)[0]
        T_cam_tls = run.T_cam_lidar @ a.T_lidar_tls
        img = overlay(frames.load(index), run.intrinsics, T_cam_tls, st.scan.points,
                      radius=cfg.point_radius_px)  # fmt: skip
        state = "accepted" if a.accepted else "REJECTED (drawn at the initial guess)"
        if not a.accepted and a.method != "none":
            state = "REJECTED (drawn at its rejected alignment)"
        lines = [
            f"{st.name}: {state}",
            f"frame {Path(frames.frame(index).path).name}; TLS by depth, white: its depth edges",
        ]
        out[f"{st.name}_overlay.png"] = caption(img, lines)
        out[f"{st.name}_residuals.png"] = residual_histogram(
            a.quality.residuals_m, title=f"{st.name}: MEMS-to-TLS residuals ({state})",
            range_m=cfg.histogram_range_m,
        )  # fmt: skip
    return out


def write_outputs(run: CalibrationRun, created_by: str = "lead-calibrate") -> list[Path]:
    """Write CAPTURE/qa/*.png and CAPTURE/calibration.yaml. The pictures go to a temporary
    folder first; calibration.yaml is written atomically last, then the folder replaces qa/:
    an error anywhere leaves the capture as it was."""
    root = run.capture.root
    doc = calibration_document(run, created_by, _kept_entries(run))
    if not run.config.qa.enabled:
        return [cf.save(doc, root)]
    written = []
    with OutputFolder(root / QA_DIR) as tmp:
        for name, image in qa_pictures(run).items():
            write_png(tmp / name, image)
            written.append(root / QA_DIR / name)
        path = cf.save(doc, root)
    return [path, *written]


def summary(run: CalibrationRun, truth=None) -> dict:
    """The --json summary: per station verdict, reason and figures; with `truth`
    (`rig.sim.Truth`), the errors against it too."""
    from rig.geometry import rotation_angle_deg, translation_error_m

    stations = []
    for st in run.stations:
        a, q = st.alignment, st.alignment.quality
        entry = {
            "name": st.name,
            "verdict": "accepted" if a.accepted else "rejected",
            "reason": a.reason,
            "method": a.method,
            "fitness": round(float(q.fitness), 4),
            "inlier_rmse_m": _finite(round(float(q.inlier_rmse_m), 5)),
            "overlap": round(float(q.overlap), 4),
            "condition": float(f"{q.conditioning.ratio:.3e}"),
            "weak_direction": q.conditioning.weak,
            "accumulation": st.accumulated.method,
            "points": len(st.accumulated.points),
            "scan_points": len(st.scan),
            "seconds": round(st.seconds, 2),
        }
        if a.accepted:
            entry["T_lidar_tls"] = _matrix(a.T_lidar_tls)
        if truth is not None:
            T_true = np.asarray(truth.station(st.name).T_lidar_tls)
            entry["error_deg"] = float(f"{rotation_angle_deg(a.T_lidar_tls, T_true):.6f}")
            entry["error_mm"] = float(f"{translation_error_m(a.T_lidar_tls, T_true) * 1000:.4f}")
        stations.append(entry)
    out = {
        "capture": str(run.capture.root),
        "accepted": sum(s.accepted for s in run.stations),
        "rejected": sum(not s.accepted for s in run.stations),
        "stations": stations,
    }
    if run.refinement is not None:
        r = run.refinement
        out["extrinsic_refinement"] = {
            "applied": r.applied,
            "reason": r.reason,
            "delta_rotation_deg": round(r.delta_rotation_deg, 5),
            "delta_translation_m": round(r.delta_translation_m, 5),
            "std_rotation_deg": [round(float(x), 5) for x in r.std_rotation_deg],
            "std_translation_m": [round(float(x), 5) for x in r.std_translation_m],
        }
    return out


def capture_calibration(path):
    """calibration.yaml (the file or its capture folder) as `dataset.build.CaptureCalibration`
    (accepted stations with their T_lidar_tls; rejected ones flagged, with identity)."""
    from dataset.build import CaptureCalibration, StationCalibration

    doc = cf.load(path)
    stations = {
        name: StationCalibration(
            name=name,
            T_lidar_tls=np.eye(4) if e.T_lidar_tls is None else np.array(e.T_lidar_tls, np.float64),
            accepted=e.verdict == "accepted",
            verdict=e.reason if e.verdict == "rejected" else "accepted",
        )
        for name, e in doc.stations.items()
    }
    return CaptureCalibration(
        intrinsics=doc.intrinsics.to_intrinsics(),
        T_cam_lidar=np.array(doc.T_cam_lidar, np.float64),
        stations=stations,
    )
