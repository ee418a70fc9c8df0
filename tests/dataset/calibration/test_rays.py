"""The scan's rays as the judge of an alignment, on synthetic streets: the step is measured
from the scan, the truth is explained at any density, and another street or a pose off by a
degree is contradicted."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dataset.calibration.rays import RayCheck, ScanRays, ray_check
from rig.geometry import invert, make_T, rotation_from_axis_angle, transform_points
from tests.dataset.calibration.synthetic_scene import street_station

TOLERANCE_M = 3 * math.hypot(0.02, 0.005)


@pytest.fixture(scope="module")
def coarse():
    # a 0.4 degree panorama: 35 cm between rays at 50 m
    return street_station(seed=0, n_mems=20_000, tls_step_deg=0.4)


def _check(station, T_lidar_tls, scan=None) -> RayCheck:
    scan = station.tls if scan is None else scan
    pts = transform_points(invert(T_lidar_tls), station.mems)
    return ray_check(pts, ScanRays.of(scan), TOLERANCE_M)


def test_angular_step_is_measured_from_the_scan(coarse):
    # a grid of azimuths and elevations: its rays are closer than the step at high elevations
    assert 0.35 < math.degrees(ScanRays.of(coarse.tls).step_rad) <= 0.4


def test_truth_is_explained_on_a_coarse_scan(coarse):
    c = _check(coarse, coarse.T_lidar_tls)
    assert c.consistency > 0.95 and c.explained_fraction > 0.8
    n = c.explained + c.contradicted + c.hidden + c.unseen
    assert n == len(coarse.mems)


# about the lidar's forward axis (x) points move least: two degrees there
@pytest.mark.parametrize(("axis", "deg"), [(0, 2.0), (1, 1.0), (2, 1.0)])
def test_a_degree_off_is_contradicted(coarse, axis, deg):
    turn = rotation_from_axis_angle(np.radians(deg) * np.eye(3)[axis])
    turned = coarse.T_lidar_tls @ make_T(turn)
    assert _check(coarse, turned).consistency < 0.85


def test_half_a_metre_off_is_hidden_or_contradicted(coarse):
    # moved towards the scanner's far side, the points fall behind the surfaces or before them
    moved = coarse.T_lidar_tls @ make_T(np.eye(3), [0.5, 0.5, 0.0])
    c, truth = _check(coarse, moved), _check(coarse, coarse.T_lidar_tls)
    assert c.explained_fraction < truth.explained_fraction - 0.1


def test_points_outside_the_scan_are_unseen_and_nothing_is_judged_without_a_step(coarse):
    pts = transform_points(invert(coarse.T_lidar_tls), coarse.mems)
    behind = -pts  # the scan covers azimuths -80..40 degrees only
    scan = ScanRays.of(coarse.tls)
    far = ray_check(behind, scan, TOLERANCE_M)
    assert far.unseen > 0.9 * len(pts) and far.explained_fraction < 0.1
    no_step = dataclasses.replace(scan, step_rad=0.0)
    assert ray_check(pts, no_step, TOLERANCE_M) == RayCheck(0, 0, 0, len(pts))
    assert (
        RayCheck(0, 0, 0, 0).consistency == 0.0 and RayCheck(0, 0, 0, 0).explained_fraction == 0.0
    )
