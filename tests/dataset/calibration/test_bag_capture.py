"""A capture whose Tele-15 stream, camera frames and NMEA log lie in one ROS 1 bag (written by
`lead-convert` from the simulated pcap + frames capture) calibrates to the same verdicts and
poses, and builds the same dataset, as the pcap + frames folder capture it came from."""

from __future__ import annotations

import filecmp
import shutil

import numpy as np
import pytest

import cli
from dataset.build import BuildConfig, build_dataset
from dataset.calibration.calibrate import calibrate
from dataset.calibration.config import CalibrateConfig
from dataset.calibration.outputs import calibration_document
from rig.capture import load_rig, open_capture, save_rig
from rig.geometry import rotation_angle_deg, translation_error_m
from tests.dataset.calibration.sim_fixture import fresh_copy


@pytest.fixture(scope="module")
def bag_capture(capture, tmp_path_factory):
    """The shared simulated capture with lidar/, camera/ and gnss/ replaced by drive.bag."""
    root = fresh_copy(capture, tmp_path_factory.mktemp("bag-capture") / capture.name)
    argv = [str(capture / "lidar/tele15.pcap"), str(root / "drive.bag"),
            "--frames", str(capture / "camera"), "--nmea", str(capture / "gnss/nmea.log")]  # fmt: skip
    assert cli.convert_main(argv) == 0
    rig = load_rig(root)
    lidar = rig.lidar.model_copy(update={"recording": "drive.bag", "alternates": []})
    camera = rig.camera.model_copy(update={"frames": "drive.bag", "topic": "/camera/image"})
    assert rig.gnss is not None
    gnss = rig.gnss.model_copy(update={"nmea": "drive.bag", "topic": "/nmea_sentence"})
    (root / "rig.yaml").unlink()  # a hard link to the original's: replace, never edit
    save_rig(rig.model_copy(update={"lidar": lidar, "camera": camera, "gnss": gnss}), root)
    for folder in ("lidar", "camera", "gnss"):
        shutil.rmtree(root / folder)
    return root


@pytest.fixture(scope="module")
def bag_run(bag_capture):
    return calibrate(bag_capture, CalibrateConfig())


def test_the_bag_capture_reads_its_sources_from_the_bag(bag_capture, capture):
    cap = open_capture(bag_capture)
    frames, original = cap.frames(), open_capture(capture).frames()
    assert np.array_equal(frames.timestamps_ns, original.timestamps_ns)
    assert np.array_equal(frames.load(3), original.load(3))
    assert frames.frame(3).stem == original.frame(3).stem
    track, want = cap.speed_track(), open_capture(capture).speed_track()
    assert np.array_equal(track.utc_ns, want.utc_ns) and np.array_equal(
        track.speed_mps, want.speed_mps
    )


def test_same_verdicts_and_poses(run, bag_run):
    assert [s.name for s in bag_run.stations] == [s.name for s in run.stations]
    for a, b in zip(run.stations, bag_run.stations, strict=True):
        assert (a.accepted, a.alignment.reasons) == (b.accepted, b.alignment.reasons)
        Ta, Tb = a.alignment.T_lidar_tls, b.alignment.T_lidar_tls
        assert rotation_angle_deg(Ta, Tb) < 0.002 and translation_error_m(Ta, Tb) < 0.5e-3
    assert rotation_angle_deg(run.T_cam_lidar, bag_run.T_cam_lidar) < 0.002
    assert translation_error_m(run.T_cam_lidar, bag_run.T_cam_lidar) < 0.5e-3


def test_same_dataset(run, bag_run, capture, bag_capture, tmp_path):
    cfg = BuildConfig()
    ds = {}
    for key, cap, r in (("pcap", capture, run), ("bag", bag_capture, bag_run)):
        ds[key] = tmp_path / key
        calib = calibration_document(r, "test")
        summary = build_dataset(ds[key], captures=[cap], cfg=cfg, calibrations={str(cap): calib})
        assert summary.failed == 0 and summary.built > 0
    files = sorted(p.relative_to(ds["pcap"]) for p in ds["pcap"].rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(ds["bag"]) for p in ds["bag"].rglob("*") if p.is_file())
    samples = [f for f in files if f.parts[0] in ("images", "partial", "gt")]
    assert any(f.parts[0] == "gt" for f in samples)  # station samples with ground truth
    same, differ, _ = filecmp.cmpfiles(
        ds["pcap"], ds["bag"], [str(f) for f in files], shallow=False
    )
    assert differ == [] and len(same) == len(files)
