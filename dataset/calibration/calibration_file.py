"""`CAPTURE/calibration.yaml`, the output of `lead-calibrate` and what `lead-build-dataset`
reads: its strict schema (`CalibrationFile`, whose `camera()` and `accepted_stations()` give
the builder its camera and station poses), its writer (atomic: a temporary file renamed at
the end) and its reader.

    version: 1
    capture: <folder name>
    created_by: lead-calibrate <version>
    intrinsics: {width, height, fx, fy, cx, cy, dist}      the camera it used
    T_cam_lidar: 4x4                                       the extrinsic it used (refined or not)
    extrinsic_refinement: null | {...}                     --refine-extrinsic's report
    stations:
      ScanPos001:                                          by the station's name in rig.yaml
        verdict: accepted | rejected
        reason: ...                                        why (the checks that failed)
        T_lidar_tls: 4x4 | null                            null unless accepted
        method: initial | global | none
        quality: {...}                                     fitness, RMSE, overlap, conditioning
        accumulation: {...}                                how the MEMS cloud was gathered
    config: {...}                                          the resolved lead-calibrate config

A rejected station never carries a transform: whoever reads the file cannot use it as if it
were good. Transforms follow `rig.geometry` (`T_lidar_tls` maps scan points into the LiDAR
frame at the station).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from dataset.calibration.config import AccumulationMethod, RegistrationMethod
from dataset.errors import CalibrationFileError
from rig.camera import Intrinsics
from rig.capture import IntrinsicsSpec, Matrix4, Name
from rig.files import OutputFile
from rig.settings import dump_yaml, parse_yaml, read_yaml, validate

CALIBRATION_FILE = "calibration.yaml"
SCHEMA_VERSION: Literal[1] = 1

Vector3 = list[float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class QualityEntry(_Strict):
    """The figures of `dataset.calibration.quality.Quality` (lengths in metres, angles in
    degrees)."""

    # of the MEMS points the scan's rays reach, the fraction lying where they stopped; the
    # counts of points explained, contradicted (the scanner saw through them) and hidden
    consistency: float
    explained: int
    contradicted: int
    hidden: int
    scan_step_deg: float  # the scan's angular step, measured from it
    fitness: float
    inlier_rmse_m: float | None  # None: no correspondence at all
    overlap: float
    condition: float  # smallest / largest eigenvalue of the point-to-plane system
    weak_direction: str
    std_translation_m: Vector3 | None = Field(default=None, min_length=3, max_length=3)
    std_rotation_deg: Vector3 | None = Field(default=None, min_length=3, max_length=3)
    settled_m: float | None
    settled_deg: float | None
    correspondences: int
    # 95 % bounds on the error of T_lidar_tls: the whole rotation, the translation's norm
    # (None: no bound, e.g. nothing aligned); see docs/results.md, "The error bound"
    bound95_rotation_deg: float | None = None
    bound95_translation_m: float | None = None


class AccumulationEntry(_Strict):
    method: AccumulationMethod
    window_ns: list[int] = Field(min_length=2, max_length=2)
    points: int
    sweeps: int
    moved_m: float


class StationEntry(_Strict):
    verdict: Literal["accepted", "rejected"]
    reason: str
    T_lidar_tls: Matrix4 | None = None
    method: RegistrationMethod
    scan: str
    scan_points: int
    quality: QualityEntry
    accumulation: AccumulationEntry
    seconds: float

    @model_validator(mode="after")
    def _transform_only_when_accepted(self) -> StationEntry:
        if (self.verdict == "accepted") != (self.T_lidar_tls is not None):
            raise ValueError("T_lidar_tls must be given exactly when the verdict is accepted")
        return self


class RefinementEntry(_Strict):
    """--refine-extrinsic: a targetless refinement of T_cam_lidar and whether it was applied."""

    method: str
    applied: bool
    reason: str
    score_before: float
    score_after: float
    frames: int
    delta_rotation_deg: float  # the refinement's rotation, angle
    delta_translation_m: float
    std_rotation_deg: Vector3 = Field(min_length=3, max_length=3)  # about the camera axes
    std_translation_m: Vector3 = Field(min_length=3, max_length=3)
    T_cam_lidar_before: Matrix4
    T_cam_lidar_refined: Matrix4


class CalibrationFile(_Strict):
    version: Literal[1] = SCHEMA_VERSION
    capture: str
    created_by: str
    intrinsics: IntrinsicsSpec
    T_cam_lidar: Matrix4
    extrinsic_refinement: RefinementEntry | None = None
    stations: dict[Name, StationEntry]
    config: dict[str, Any]

    def camera(self) -> tuple[Intrinsics, np.ndarray]:
        """The camera as calibrated: its intrinsics and `T_cam_lidar` (4, 4) float64."""
        return self.intrinsics.to_intrinsics(), np.array(self.T_cam_lidar, np.float64)

    def accepted_stations(self) -> dict[str, np.ndarray]:
        """`T_lidar_tls` (4, 4) float64 of each accepted station, by name (a rejected station
        has no transform)."""
        return {
            name: np.array(entry.T_lidar_tls, np.float64)
            for name, entry in self.stations.items()
            if entry.T_lidar_tls is not None
        }


_HEADER = (
    "# lead-calibrate output (schema version 1): see dataset/calibration/calibration_file.py\n"
)


def dump(calibration: CalibrationFile) -> str:
    """The YAML text of a calibration (a header comment, then its keys in schema order)."""
    return _HEADER + dump_yaml(calibration.model_dump(mode="python"))


def save(calibration: CalibrationFile, folder: str | os.PathLike) -> Path:
    """Write `folder/calibration.yaml` atomically; the text is validated before it is written."""
    path = Path(folder) / CALIBRATION_FILE
    text = dump(calibration)
    parse(text, str(path))
    with OutputFile(path) as out:
        out.file.write(text.encode("utf-8"))
    return path


def parse(text: str, source: str = CALIBRATION_FILE) -> CalibrationFile:
    """A calibration.yaml's text validated (`source` names it in errors)."""
    return _validated(parse_yaml(text, source, CalibrationFileError), source)


def load(path: str | os.PathLike) -> CalibrationFile:
    """Read a calibration.yaml (the file, or the capture folder holding it)."""
    p = Path(path)
    p = p / CALIBRATION_FILE if p.is_dir() else p
    return _validated(read_yaml(p, CalibrationFileError), str(p))


def _validated(data: Any, source: str) -> CalibrationFile:
    if not isinstance(data, dict):
        raise CalibrationFileError(f"{source}: expected a mapping, got {type(data).__name__}")
    return validate(CalibrationFile, data, source, CalibrationFileError)
