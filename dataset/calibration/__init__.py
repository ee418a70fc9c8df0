"""`lead-calibrate`: a capture's TLS stations registered to its Tele-15 points, T_cam_lidar
refined from their frames, and the result written to CAPTURE/calibration.yaml.

Modules:
    config            CalibrateConfig and its parts (accumulation, registration, refinement, QA)
    accumulate        a station window's MEMS points gathered (static, or deskewed by odometry)
    icp               coarse-to-fine point-to-plane ICP, point clouds, cropping
    quality           fitness, RMSE, overlap, conditioning, settling, and the verdict
    global_search     the global fallback: FPFH + RANSAC and the wide grid around the guess
    registration      `align`: the whole MEMS-to-TLS registration of one station
    extrinsic         targetless refinement of T_cam_lidar (mutual information, edges)
    qa                the QA pictures (the scan over a frame, the residual histogram)
    calibration_file  calibration.yaml: its schema, reader and writer (what the builder reads)
    calibrate         the pipeline over a capture's stations (`calibrate`)
    outputs           calibration.yaml, qa/*.png and the --json summary of a run
"""

from dataset.calibration.accumulate import Accumulated, accumulate, collect, detect_still_windows
from dataset.calibration.calibrate import (
    CalibrationCallback,
    CalibrationRun,
    StationResult,
    calibrate,
    refine_T_cam_lidar,
    station_frames,
)
from dataset.calibration.calibration_file import (
    CALIBRATION_FILE,
    CalibrationFile,
    StationEntry,
)
from dataset.calibration.config import (
    AccumulateConfig,
    CalibrateConfig,
    GlobalConfig,
    IcpStage,
    QaConfig,
    QualityThresholds,
    RefineConfig,
    RegistrationConfig,
    config_dict,
    config_from_dict,
)
from dataset.calibration.extrinsic import Refinement, refine
from dataset.calibration.outputs import calibration_document, qa_pictures, summary, write_outputs
from dataset.calibration.quality import Conditioning, Quality, verdict
from dataset.calibration.registration import Alignment, align

__all__ = [
    "CALIBRATION_FILE",
    "AccumulateConfig",
    "Accumulated",
    "Alignment",
    "CalibrateConfig",
    "CalibrationCallback",
    "CalibrationFile",
    "CalibrationRun",
    "Conditioning",
    "GlobalConfig",
    "IcpStage",
    "QaConfig",
    "Quality",
    "QualityThresholds",
    "RefineConfig",
    "Refinement",
    "RegistrationConfig",
    "StationEntry",
    "StationResult",
    "accumulate",
    "align",
    "calibrate",
    "calibration_document",
    "collect",
    "config_dict",
    "config_from_dict",
    "detect_still_windows",
    "qa_pictures",
    "refine",
    "refine_T_cam_lidar",
    "station_frames",
    "summary",
    "verdict",
    "write_outputs",
]
