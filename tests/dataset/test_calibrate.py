"""The per-station pipeline on a simulated capture, scored against truth/truth.yaml; the
calibration.yaml schema; atomic outputs; the T_cam_lidar refinement."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from dataset import calibration_file as cf
from dataset.calibrate import (
    CalibrateConfig,
    calibrate,
    calibration_document,
    capture_calibration,
    config_dict,
    config_from_dict,
    refine_T_cam_lidar,
    summary,
    write_outputs,
)
from dataset.errors import CalibrationFileError, StationError
from dataset.extrinsic import RefineConfig, mutual_information
from rig.capture import load_rig, save_rig
from rig.errors import CameraError
from rig.geometry import invert, log_se3, make_T, rotation_angle_deg, rotation_from_axis_angle
from rig.sim import load_truth
from tests.dataset.sim_fixture import calib_capture, fresh_copy

TOL_DEG, TOL_MM = 0.01, 5.0


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return calib_capture(tmp_path_factory)


@pytest.fixture(scope="module")
def run(capture):
    return calibrate(capture, CalibrateConfig())


def test_every_station_is_accepted_within_the_tolerance(run, capture):
    report = summary(run, load_truth(capture))
    assert report["accepted"] == 2 and report["rejected"] == 0
    for st in report["stations"]:
        assert st["verdict"] == "accepted", st["reason"]
        assert st["error_deg"] < TOL_DEG and st["error_mm"] < TOL_MM, st
        assert st["accumulation"] == "static"


def test_outputs_are_written_and_read_back(run, capture, tmp_path):
    copy = fresh_copy(capture, tmp_path / "cap")
    run = dataclasses.replace(run, capture=dataclasses.replace(run.capture, root=copy))
    paths = write_outputs(run)
    assert paths[0] == copy / "calibration.yaml"
    doc = cf.load(copy)
    assert list(doc.stations) == ["ScanPos001", "ScanPos002"]
    truth = load_truth(copy)
    for name, entry in doc.stations.items():
        assert entry.verdict == "accepted"
        T = np.array(entry.T_lidar_tls)
        assert rotation_angle_deg(T, np.array(truth.station(name).T_lidar_tls)) < TOL_DEG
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
    calib = capture_calibration(copy)
    assert set(calib.stations) == {"ScanPos001", "ScanPos002"}
    assert all(s.accepted for s in calib.stations.values())
    np.testing.assert_array_equal(
        calib.stations["ScanPos001"].T_lidar_tls, np.array(doc.stations["ScanPos001"].T_lidar_tls)
    )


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
    entry = cf.load(copy).stations["ScanPos002"]
    assert entry.verdict == "rejected" and entry.T_lidar_tls is None and entry.reason
    assert not capture_calibration(copy).stations["ScanPos002"].accepted


def test_a_second_run_on_one_station_keeps_the_others(run, capture, tmp_path):
    copy = fresh_copy(capture, tmp_path / "cap")
    full = dataclasses.replace(run, capture=dataclasses.replace(run.capture, root=copy))
    write_outputs(full)
    before = cf.load(copy)
    one = dataclasses.replace(full, stations=full.stations[1:])
    write_outputs(one)
    after = cf.load(copy)
    assert after.stations["ScanPos001"] == before.stations["ScanPos001"]
    assert list(after.stations) == ["ScanPos001", "ScanPos002"]


def test_unknown_station_and_empty_rig(capture, tmp_path):
    with pytest.raises(StationError, match="no station 'Nope'"):
        calibrate(capture, stations=["Nope"])
    copy = fresh_copy(capture, tmp_path / "cap")
    spec = load_rig(copy)
    (copy / "rig.yaml").unlink()
    save_rig(spec.model_copy(update={"stations": []}), copy)
    with pytest.raises(StationError, match="lists no TLS station"):
        calibrate(copy)


def test_calibration_file_schema(run):
    doc = calibration_document(run, "test")
    assert cf.parse(cf.dump(doc)) == doc
    data = doc.model_dump(mode="python")
    data["stations"]["ScanPos001"]["T_lidar_tls"] = None
    with pytest.raises(CalibrationFileError, match="T_lidar_tls must be given exactly when"):
        cf.parse(_yaml(data))
    data = doc.model_dump(mode="python")
    data["stations"]["ScanPos001"]["quality"]["fitnes"] = 1.0
    with pytest.raises(
        CalibrationFileError, match=r"stations\.ScanPos001\.quality\.fitnes: unknown key"
    ):
        cf.parse(_yaml(data))
    with pytest.raises(CalibrationFileError, match="not valid YAML"):
        cf.parse("stations: [")
    with pytest.raises(CalibrationFileError, match="no such file"):
        cf.load("/nonexistent/calibration.yaml")


def _yaml(data) -> str:
    import yaml

    return yaml.safe_dump(data)


def test_config_round_trip_and_strictness():
    cfg = CalibrateConfig()
    assert config_from_dict(config_dict(cfg)) == cfg
    with pytest.raises(
        CalibrationFileError, match=r"registration\.quality\.min_fitnes: unknown key"
    ):
        config_from_dict({"registration": {"quality": {"min_fitnes": 0.2}}})
    with pytest.raises(CalibrationFileError, match="expected a mapping"):
        config_from_dict([1, 2])


@pytest.mark.parametrize("method", ["mi", "edges"])
def test_refinement_fixes_a_rough_extrinsic(run, capture, method):
    truth = load_truth(capture)
    T_true = np.array(truth.T_cam_lidar)
    rough = make_T(rotation_from_axis_angle(np.radians([0.0, 1.5, 0.0]))) @ T_true
    cap = dataclasses.replace(
        run.capture, rig=run.capture.rig.model_copy(update={"T_cam_lidar": rough.tolist()})
    )
    cfg = run.config.model_copy(update={"refine": RefineConfig(method=method)})
    r = refine_T_cam_lidar(cap, run.stations, cfg)
    assert r.applied, r.reason
    assert r.method == method
    assert rotation_angle_deg(r.T_cam_lidar, T_true) < 0.5
    assert np.all(r.std_rotation_deg < 0.3)


def test_mutual_information_refines_a_fraction_of_a_degree(run, capture):
    """A fraction of a degree (0.1 degree is ~1 px on the demo camera) is what the ground truth
    of the far ground cannot stand: from 0.3 degree the MI brings pitch and yaw within 0.075
    degree (a third of a pixel of this 192 x 128 camera), and from the true extrinsic they stay
    within it. Roll moves pixels least (0.2 px at the image's border for 0.1 degree) and is
    left out. (The demo camera's figures are in bench/bench_build.py's output.)"""
    T_true = np.array(load_truth(capture).T_cam_lidar)
    for axis in ([0.3, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.0, 0.0]):
        start = make_T(rotation_from_axis_angle(np.radians(axis))) @ T_true
        cap = dataclasses.replace(
            run.capture, rig=run.capture.rig.model_copy(update={"T_cam_lidar": start.tolist()})
        )
        r = refine_T_cam_lidar(cap, run.stations, run.config)
        assert r.method == "mi" and r.applied, r.reason
        assert r.score_after > r.score_before
        pitch_yaw = np.degrees(log_se3(r.T_cam_lidar @ invert(T_true))[3:5])
        assert np.all(np.abs(pitch_yaw) < 0.075), (axis, pitch_yaw, r.reason)


def test_a_scan_without_reflectance_is_refined_by_its_edges(run, capture):
    T_true = np.array(load_truth(capture).T_cam_lidar)
    rough = make_T(rotation_from_axis_angle(np.radians([0.0, 1.5, 0.0]))) @ T_true
    cap = dataclasses.replace(
        run.capture, rig=run.capture.rig.model_copy(update={"T_cam_lidar": rough.tolist()})
    )
    stations = [
        dataclasses.replace(st, scan=dataclasses.replace(st.scan, intensity=None))
        for st in run.stations
    ]
    r = refine_T_cam_lidar(cap, stations, run.config)
    assert r.method == "edges" and r.applied, r.reason
    assert rotation_angle_deg(r.T_cam_lidar, T_true) < 0.5


def test_mutual_information_of_hand_made_bins():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 8, 100_000)
    assert mutual_information(a, a, 8) == pytest.approx(np.log(8), rel=1e-3)  # H(a), uniform
    assert mutual_information(a, (a + 3) % 8, 8) == pytest.approx(np.log(8), rel=1e-3)
    assert mutual_information(a, rng.integers(0, 8, 100_000), 8) < 1e-3  # independent
    assert mutual_information(a, np.zeros_like(a), 8) == pytest.approx(0.0, abs=1e-12)


def test_mi_config_is_checked():
    with pytest.raises(ValueError, match="mi_levels"):
        RefineConfig(mi_levels=((1.0, 0.0),))
    assert RefineConfig().gain_to_apply == 0.0
    assert RefineConfig(method="edges").gain_to_apply == 0.10
    assert RefineConfig(min_gain=0.2).gain_to_apply == 0.2
