"""The T_cam_lidar refinement on the simulated capture's stations: a rough extrinsic fixed by
the mutual information and by the edges, a fraction of a degree refined, a scan without
reflectance falling back to its edges; the mutual information of hand-made bins."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dataset.calibration.calibrate import refine_T_cam_lidar
from dataset.calibration.config import RefineConfig
from dataset.calibration.extrinsic import mutual_information
from rig.geometry import invert, log_se3, make_T, rotation_angle_deg, rotation_from_axis_angle
from rig.sim import load_truth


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
