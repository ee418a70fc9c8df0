"""What lead-calibrate writes: calibration.yaml and qa/ read back, nothing at all when a write
fails, no transform for a rejected station, and a second run on one station that keeps the
others."""

from __future__ import annotations

import dataclasses
import errno
import shutil

import cv2
import numpy as np
import pytest

from dataset.calibration import calibration_file
from dataset.calibration.calibrate import calibrate
from dataset.calibration.config import config_from_dict
from dataset.calibration.outputs import write_outputs
from rig.capture import load_rig, save_rig
from rig.errors import CameraError
from rig.files import OutputError
from rig.geometry import make_T, rotation_angle_deg, rotation_from_axis_angle, translation_error_m
from rig.sim import load_truth
from tests.dataset.calibration.sim_fixture import fresh_copy

TOL_DEG = 0.01


def test_outputs_are_written_and_read_back(run, capture, tmp_path):
    copy = fresh_copy(capture, tmp_path / "cap")
    run = dataclasses.replace(run, capture=dataclasses.replace(run.capture, root=copy))
    paths = write_outputs(run)
    assert paths[0] == copy / "calibration.yaml"
    doc = calibration_file.load(copy)
    assert list(doc.stations) == ["ScanPos001", "ScanPos002"]
    truth = load_truth(copy)
    for name, entry in doc.stations.items():
        assert entry.verdict == "accepted"
        T = np.array(entry.T_lidar_tls)
        T_true = np.array(truth.station(name).T_lidar_tls)
        assert rotation_angle_deg(T, T_true) < TOL_DEG
        # the error bound is written, and holds
        q = entry.quality
        assert q.bound95_rotation_deg is not None and q.bound95_translation_m is not None
        assert rotation_angle_deg(T, T_true) <= q.bound95_rotation_deg
        assert translation_error_m(T, T_true) <= q.bound95_translation_m
        assert q.consistency > 0.9 and q.explained > q.contradicted
        # (this run read the original capture: its scan paths lie outside the copy)
        assert entry.scan.endswith(f"tls/{name}.las") and entry.accumulation.method == "static"
    assert doc.intrinsics.to_intrinsics() == run.intrinsics
    np.testing.assert_array_equal(np.array(doc.T_cam_lidar), run.T_cam_lidar)
    assert config_from_dict(doc.config) == run.config
    pictures = sorted(p.name for p in (copy / "qa").iterdir())
    assert pictures == [
        f"{n}_{k}.png" for n in ("ScanPos001", "ScanPos002") for k in ("overlay", "residuals")
    ]
    overlay = cv2.imread(str(copy / "qa" / "ScanPos001_overlay.png"))
    assert overlay.shape[1] == run.intrinsics.width and overlay.shape[0] > run.intrinsics.height
    assert not [p for p in copy.iterdir() if p.name.startswith(".qa-")]
    # what lead-build-dataset reads
    accepted = doc.accepted_stations()
    assert set(accepted) == {"ScanPos001", "ScanPos002"}
    np.testing.assert_array_equal(
        accepted["ScanPos001"], np.array(doc.stations["ScanPos001"].T_lidar_tls)
    )
    intrinsics, T_cam_lidar = doc.camera()
    assert intrinsics == run.intrinsics
    np.testing.assert_array_equal(T_cam_lidar, run.T_cam_lidar)


def test_a_failing_write_leaves_nothing(run, capture, tmp_path):
    copy = fresh_copy(capture, tmp_path / "cap")
    run = dataclasses.replace(run, capture=dataclasses.replace(run.capture, root=copy))
    for png in (copy / "camera").glob("*.png"):  # QA needs the station frames: they are gone
        png.unlink()
        png.write_bytes(b"not a png")
    with pytest.raises(CameraError):
        write_outputs(run)
    assert not (copy / "calibration.yaml").exists()
    assert not (copy / "qa").exists()
    assert not [p for p in copy.iterdir() if p.name.startswith(".")]


def test_a_full_disk_leaves_the_capture_as_it_was(run, capture, small_disk):
    """The capture's own files stay where they are; what calibration writes goes to a
    64 KiB disk, which the QA pictures fill."""
    root = small_disk.path / "cap"
    root.mkdir()
    shutil.copy(capture / "rig.yaml", root)
    for name in ("camera", "lidar", "tls"):
        (root / name).symlink_to(capture / name)
    run = dataclasses.replace(run, capture=dataclasses.replace(run.capture, root=root))
    with pytest.raises(OutputError, match="No space left on device") as err:
        write_outputs(run)
    assert err.value.errno == errno.ENOSPC  # the shell's exit 1: the run failed, not the input
    assert sorted(p.name for p in root.iterdir()) == ["camera", "lidar", "rig.yaml", "tls"]


def test_a_rejected_station_carries_no_transform(capture, tmp_path):
    copy = fresh_copy(capture, tmp_path / "cap")
    spec = load_rig(copy)
    # a guess 8 m / 25 degrees off, no fallback and no rotation grid: the ICP cannot get there
    bad = make_T(rotation_from_axis_angle(np.radians([0.0, 0.0, 25.0])), [8.0, 0.0, 0.0])
    stations = [s.model_copy(update={"T_lidar_tls_init": (bad @ np.array(s.T_lidar_tls_init)).tolist()})
                if s.name == "ScanPos002" else s for s in spec.stations]  # fmt: skip
    (copy / "rig.yaml").unlink()
    save_rig(spec.model_copy(update={"stations": stations}), copy)
    cfg = config_from_dict({"registration": {"fallback": "never", "rotation_grid": 1}})
    run = calibrate(copy, cfg, stations=["ScanPos002"])
    assert not run.all_accepted
    write_outputs(run)
    entry = calibration_file.load(copy).stations["ScanPos002"]
    assert entry.verdict == "rejected" and entry.T_lidar_tls is None and entry.reason
    # nor a bound: there is no pose to bound
    assert entry.quality.bound95_rotation_deg is None
    assert entry.quality.bound95_translation_m is None
    assert "ScanPos002" not in calibration_file.load(copy).accepted_stations()


def test_a_second_run_on_one_station_keeps_the_others(run, capture, tmp_path):
    copy = fresh_copy(capture, tmp_path / "cap")
    full = dataclasses.replace(run, capture=dataclasses.replace(run.capture, root=copy))
    write_outputs(full)
    before = calibration_file.load(copy)
    one = dataclasses.replace(full, stations=full.stations[1:])
    write_outputs(one)
    after = calibration_file.load(copy)
    assert after.stations["ScanPos001"] == before.stations["ScanPos001"]
    assert list(after.stations) == ["ScanPos001", "ScanPos002"]
