"""Helpers of the build tests: a quiet build config, a dataset's file digests, a build killed
midway, and the simulator's exact poses as the calibration a build takes."""

from __future__ import annotations

import contextlib
import hashlib
import os
import signal
import time
from pathlib import Path

from dataset.build import BuildConfig, KittiConfig
from dataset.calibration import CalibrationFile, StationEntry
from dataset.kitti import MODES
from rig.capture import IntrinsicsSpec, open_capture
from rig.sim.truth import Truth, load_truth

ALL_MODES = KittiConfig(modes=MODES)


def build_cfg(**kw) -> BuildConfig:
    """A build of every KITTI mode without fsync (unless told otherwise)."""
    kw.setdefault("kitti", ALL_MODES)
    kw.setdefault("fsync", False)
    return BuildConfig(**kw)


def tree_hashes(ds: Path) -> dict[str, str]:
    return {
        str(p.relative_to(ds)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(ds.rglob("*"))
        if p.is_file()
    }


def kill_when_manifest_has(proc, manifest: Path, lines: int, timeout_s: float,
                           group: bool = False) -> None:  # fmt: skip
    """SIGKILL the build `proc` (its process group with `group`) once its manifest holds
    `lines` lines, or when it ends or `timeout_s` passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if manifest.is_file() and manifest.read_bytes().count(b"\n") >= lines:
            break
        time.sleep(0.002)
    with contextlib.suppress(ProcessLookupError):
        if group:
            os.killpg(proc.pid, signal.SIGKILL)
        else:
            os.kill(proc.pid, signal.SIGKILL)
    proc.wait()


def truth_calibration(capture: Path) -> tuple[CalibrationFile, Truth]:
    """The simulator's exact poses as a calibration: only what the builder reads (the camera,
    the stations' verdicts and transforms), as a calibration kept elsewhere would give it."""
    truth = load_truth(capture)
    stations = {
        s.name: StationEntry.model_construct(
            verdict="accepted", reason="exact", T_lidar_tls=s.T_lidar_tls
        )
        for s in truth.stations
    }
    intrinsics = IntrinsicsSpec.from_intrinsics(open_capture(capture).intrinsics)
    calib = CalibrationFile.model_construct(
        intrinsics=intrinsics, T_cam_lidar=truth.T_cam_lidar, stations=stations
    )
    return calib, truth
