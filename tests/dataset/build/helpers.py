"""Helpers of the build tests: a quiet build config, a dataset's file digests, a build killed
midway and the processes it leaves, and the simulator's exact poses as the calibration a build
takes."""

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


def _processes() -> list[tuple[int, str, int, int]]:
    """(pid, state, parent pid, process group) of every process. Linux /proc."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, IndexError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            out.append((int(stat.parent.name), fields[0], int(fields[1]), int(fields[2])))
    return out


def live_group_members(pgid: int) -> list[int]:
    """The processes of process group `pgid` that still run (zombies, which only wait for
    their parent to read their exit status, do not count)."""
    return [pid for pid, state, _, group in _processes() if state != "Z" and group == pgid]


def grandchildren(pid: int) -> list[int]:
    """The running children of the children of `pid` (a build's pool workers, which the fork
    server started)."""
    procs = _processes()
    kids = {p for p, state, parent, _ in procs if parent == pid and state != "Z"}
    return [p for p, state, parent, _ in procs if parent in kids and state != "Z"]


def wait_until_gone(pgid: int, timeout_s: float) -> list[int]:
    """Wait for every process of group `pgid` to end; returns the ones left at the timeout."""
    deadline = time.monotonic() + timeout_s
    while (left := live_group_members(pgid)) and time.monotonic() < deadline:
        time.sleep(0.05)
    return left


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
