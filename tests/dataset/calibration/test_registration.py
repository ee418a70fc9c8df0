"""MEMS-to-TLS registration on synthetic scenes ray-cast here
(tests/dataset/calibration/synthetic_scene.py): a known transform is recovered, from the guess
and by the global fallback; a flat wall is flagged, a scan elsewhere is rejected."""

from __future__ import annotations

import numpy as np
import pytest

from dataset.calibration.config import RegistrationConfig
from dataset.calibration.registration import align
from dataset.errors import AlignmentError
from rig.geometry import random_perturbation, rotation_angle_deg, translation_error_m
from tests.dataset.calibration.synthetic_scene import street_station, wall_station

TOL_DEG, TOL_M = 0.01, 0.005


@pytest.fixture(scope="module")
def street():
    return street_station(seed=0)


def _start(station, seed: int, trans_m: float, rot_deg: float) -> np.ndarray:
    return station.T_lidar_tls @ random_perturbation(np.random.default_rng(seed), trans_m, rot_deg)


def _errors(a, station) -> tuple[float, float]:
    return (
        rotation_angle_deg(a.T_lidar_tls, station.T_lidar_tls),
        translation_error_m(a.T_lidar_tls, station.T_lidar_tls),
    )


def test_recovers_a_known_transform_from_the_preset_error(street):
    a = align(street.mems, street.tls, _start(street, 1, 0.5, 2.0))
    rot, trans = _errors(a, street)
    assert a.accepted, a.reason
    assert a.method == "initial" and a.reasons == ()
    assert a.candidates == 1  # the guess alone was enough: no rotation grid
    assert rot < TOL_DEG and trans < TOL_M
    q = a.quality
    assert rot <= q.bound95_rotation_deg and trans <= q.bound95_translation_m
    assert q.fitness > 0.8 and q.overlap > 0.7
    assert q.rays.consistency > 0.99 and q.rays.explained_fraction > 0.9
    # the residual is the noise the scene was made with (2 cm MEMS, 5 mm TLS), not more
    assert 0.015 < q.inlier_rmse_m < 0.03
    assert q.settled_m < 1e-4
    assert np.all(q.conditioning.std_rotation_deg < TOL_DEG)


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_converges_from_2_m_and_10_degrees(street, seed):
    a = align(street.mems, street.tls, _start(street, seed, 2.0, 10.0))
    rot, trans = _errors(a, street)
    assert a.accepted, a.reason
    assert rot < TOL_DEG and trans < TOL_M


def test_global_fallback_from_10_m_and_30_degrees(street):
    a = align(street.mems, street.tls, _start(street, 21, 10.0, 30.0))
    rot, trans = _errors(a, street)
    assert a.accepted, a.reason
    assert a.method == "global" and a.candidates >= 2
    assert rot < TOL_DEG and trans < TOL_M


def test_global_registration_without_a_guess(street):
    a = align(street.mems, street.tls, None)
    rot, trans = _errors(a, street)
    assert a.accepted, a.reason
    assert a.method == "global"
    assert rot < TOL_DEG and trans < TOL_M


def test_fallback_never_reports_the_failed_guess(street):
    cfg = RegistrationConfig(fallback="never", rotation_grid=1, initial_error_deg=2.0)
    a = align(street.mems, street.tls, _start(street, 3, 6.0, 25.0), cfg)
    assert not a.accepted
    assert a.method == "initial" and a.candidates == 1
    assert a.reasons


def test_flat_wall_is_flagged_degenerate():
    wall = wall_station()
    a = align(wall.mems, wall.tls, wall.T_lidar_tls)
    assert not a.accepted
    assert "degenerate geometry" in a.reason
    c = a.quality.conditioning
    assert c.ratio < 1e-5
    # a wall facing the lidar leaves the rotation about the normal (lidar x) and the two
    # in-plane translations free: the weakest is one of them
    weak = c.weak_vector
    assert abs(weak[3]) > 0.9 or np.linalg.norm(weak[1:3]) > 0.9


def test_scan_that_does_not_overlap_is_rejected(street):
    elsewhere = street.tls + np.array([500.0, 0.0, 0.0])
    a = align(street.mems, elsewhere, _start(street, 1, 0.5, 2.0))
    assert not a.accepted
    assert a.reason.startswith("no overlap")
    assert a.method == "none"


def test_too_few_points_is_an_error(street):
    with pytest.raises(AlignmentError, match="MEMS source: 50 points, at least 200"):
        align(street.mems[:50], street.tls, np.eye(4))
    with pytest.raises(AlignmentError, match=r"TLS target: expected points \(N, 3\)"):
        align(street.mems, street.tls[:, :2], np.eye(4))
