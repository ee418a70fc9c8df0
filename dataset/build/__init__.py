"""`lead-build-dataset`: a dataset folder (docs/dataset-format.md) built, or resumed, from rig
captures and KITTI raw drives.

Modules:
    config        BuildConfig and its parts (splits, KITTI resampling, the card)
    plan          the samples of the sources, as picklable tasks (captures, KITTI)
    station_view  a station's costly shared view, its cache, the gate that waits for it, and
                  the ground truth of a station frame
    tasks         one sample built (`run_task`): images, partial depth, ground truth, record
    executor      where tasks run: in-process, a process pool or Ray, through one loop
    builder       the build itself (`build_dataset`)
"""

from dataset.build.builder import BuildCallback, BuildSummary, build_dataset
from dataset.build.config import BuildConfig, CardConfig, KittiConfig, SplitConfig
from dataset.build.executor import EXECUTORS, Executor, LocalExecutor, RayExecutor
from dataset.build.plan import (
    FrameRef,
    KittiTask,
    LeadTask,
    Plan,
    StationRef,
    load_calibration,
    plan_capture,
    plan_kitti,
)
from dataset.build.station_view import (
    WAIT,
    StationGate,
    StationView,
    ground_truth_stages,
    station_view_of,
)
from dataset.build.tasks import TaskResult, run_batch, run_task
from dataset.errors import BuildError
from dataset.render import GroundTruthConfig, PartialDepthConfig

__all__ = [
    "EXECUTORS",
    "WAIT",
    "BuildCallback",
    "BuildConfig",
    "BuildError",
    "BuildSummary",
    "CardConfig",
    "Executor",
    "FrameRef",
    "GroundTruthConfig",
    "KittiConfig",
    "KittiTask",
    "LeadTask",
    "LocalExecutor",
    "PartialDepthConfig",
    "Plan",
    "RayExecutor",
    "SplitConfig",
    "StationGate",
    "StationRef",
    "StationView",
    "TaskResult",
    "build_dataset",
    "ground_truth_stages",
    "load_calibration",
    "plan_capture",
    "plan_kitti",
    "run_batch",
    "run_task",
    "station_view_of",
]
