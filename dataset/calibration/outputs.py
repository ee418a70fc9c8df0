"""What `lead-calibrate` writes and reports: CAPTURE/calibration.yaml
(`dataset.calibration.calibration_file`), the QA pictures in CAPTURE/qa/ (per station the TLS
over its middle camera frame and the histogram of the MEMS-to-TLS residuals), and the --json
summary.

An error anywhere leaves the capture as it was: the pictures go to a temporary folder that
replaces qa/ only after calibration.yaml has been written (atomically).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dataset.calibration.calibrate import CalibrationRun, StationResult, station_frames
from dataset.calibration.calibration_file import (
    CALIBRATION_FILE,
    AccumulationEntry,
    CalibrationFile,
    QualityEntry,
    RefinementEntry,
    StationEntry,
    load,
    save,
)
from dataset.calibration.config import config_dict
from dataset.calibration.extrinsic import Refinement
from dataset.calibration.qa import caption, overlay, residual_histogram, write_png
from dataset.errors import CalibrationFileError
from rig.capture import IntrinsicsSpec
from rig.files import OutputFolder

if TYPE_CHECKING:  # the simulator is a test and benchmark input, not a dependency
    from rig.sim.truth import Truth

QA_DIR = "qa"


def _matrix(T: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(T)]


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _vector(v: np.ndarray) -> list[float] | None:
    v = np.asarray(v, dtype=np.float64)
    return [float(x) for x in v] if np.all(np.isfinite(v)) else None


def station_entry(st: StationResult, root: Path) -> StationEntry:
    """A station's calibration.yaml entry (its scan path relative to the capture `root`)."""
    a, q = st.alignment, st.alignment.quality
    c = q.conditioning
    acc = st.accumulated
    scan = st.scan.path
    return StationEntry(
        verdict="accepted" if a.accepted else "rejected",
        reason=a.reason,
        T_lidar_tls=_matrix(a.T_lidar_tls) if a.accepted else None,
        method=a.method,
        scan=str(scan.relative_to(root)) if scan.is_relative_to(root) else str(scan),
        scan_points=len(st.scan),
        quality=QualityEntry(
            consistency=float(q.rays.consistency),
            explained=q.rays.explained,
            contradicted=q.rays.contradicted,
            hidden=q.rays.hidden,
            scan_step_deg=float(q.scan_step_deg),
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
            bound95_rotation_deg=_finite(q.bound95_rotation_deg),
            bound95_translation_m=_finite(q.bound95_translation_m),
        ),
        accumulation=AccumulationEntry(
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


def refinement_entry(r: Refinement) -> RefinementEntry:
    """The calibration.yaml entry of the T_cam_lidar refinement."""
    return RefinementEntry(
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
    run: CalibrationRun, created_by: str, keep: dict[str, StationEntry] | None = None
) -> CalibrationFile:
    """The calibration.yaml content; `keep`: entries of other stations to carry over."""
    stations = dict(keep or {})
    stations.update({st.name: station_entry(st, run.capture.root) for st in run.stations})
    order = [n for n in run.capture.station_names if n in stations]
    return CalibrationFile(
        capture=run.capture.root.resolve().name,
        created_by=created_by,
        intrinsics=IntrinsicsSpec.from_intrinsics(run.intrinsics),
        T_cam_lidar=_matrix(run.T_cam_lidar),
        extrinsic_refinement=None if run.refinement is None else refinement_entry(run.refinement),
        stations={n: stations[n] for n in order},
        config=config_dict(run.config),
    )


def _kept_entries(run: CalibrationRun) -> dict[str, StationEntry]:
    """The stations of an existing calibration.yaml that this run did not redo."""
    path = run.capture.root / CALIBRATION_FILE
    done = {s.name for s in run.stations}
    if set(run.capture.station_names) <= done or not path.is_file():
        return {}
    try:
        old = load(path)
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
    frames = cap.frames()
    out: dict[str, np.ndarray] = {}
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
            f"95 % error bound {_bound_text(a.quality)}",
            f"frame {frames.frame(index).name}; TLS by depth, white: its depth edges",
        ]
        out[f"{st.name}_overlay.png"] = caption(img, lines)
        histogram = residual_histogram(
            a.quality.residuals_m, title=f"{st.name}: MEMS-to-TLS residuals ({state})",
            range_m=cfg.histogram_range_m,
        )  # fmt: skip
        bound = f"95 % error bound of T_lidar_tls: {_bound_text(a.quality)}"
        out[f"{st.name}_residuals.png"] = caption(histogram, [bound])
    return out


def _bound_text(q) -> str:
    if not (np.isfinite(q.bound95_rotation_deg) and np.isfinite(q.bound95_translation_m)):
        return "-"
    return f"{q.bound95_rotation_deg:.4f} deg / {q.bound95_translation_m * 1000:.1f} mm"


def write_outputs(run: CalibrationRun, created_by: str = "lead-calibrate") -> list[Path]:
    """Write CAPTURE/qa/*.png and CAPTURE/calibration.yaml. The pictures go to a temporary
    folder first; calibration.yaml is written atomically last, then the folder replaces qa/:
    an error anywhere leaves the capture as it was."""
    root = run.capture.root
    doc = calibration_document(run, created_by, _kept_entries(run))
    if not run.config.qa.enabled:
        return [save(doc, root)]
    written = []
    with OutputFolder(root / QA_DIR) as tmp:
        for name, image in qa_pictures(run).items():
            write_png(tmp / name, image)
            written.append(root / QA_DIR / name)
        path = save(doc, root)
    return [path, *written]


def summary(run: CalibrationRun, truth: Truth | None = None) -> dict[str, Any]:
    """The --json summary: per station verdict, reason and figures; with `truth`
    (`rig.sim.Truth`), the errors against it too."""
    from rig.geometry import rotation_angle_deg, translation_error_m

    stations = []
    for st in run.stations:
        a, q = st.alignment, st.alignment.quality
        entry: dict[str, Any] = {
            "name": st.name,
            "verdict": "accepted" if a.accepted else "rejected",
            "reason": a.reason,
            "method": a.method,
            "consistency": round(float(q.rays.consistency), 4),
            "explained": round(float(q.rays.explained_fraction), 4),
            "fitness": round(float(q.fitness), 4),
            "inlier_rmse_m": _finite(round(float(q.inlier_rmse_m), 5)),
            "overlap": round(float(q.overlap), 4),
            "condition": float(f"{q.conditioning.ratio:.3e}"),
            "bound95_deg": _finite(round(float(q.bound95_rotation_deg), 5)),
            "bound95_mm": _finite(round(float(q.bound95_translation_m) * 1000, 2)),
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
    out: dict[str, Any] = {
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
