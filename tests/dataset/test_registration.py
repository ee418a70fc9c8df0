"""MEMS-to-TLS registration on synthetic scenes ray-cast here (tests/dataset/synthetic_scene.py):
a known transform is recovered, a flat wall is flagged, a scan elsewhere is rejected."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from dataset.errors import AlignmentError
from dataset.registration import (
    IcpStage,
    Quality,
    QualityThresholds,
    RegistrationConfig,
    align,
    conditioning,
    near,
    verdict,
)
from rig.geometry import random_perturbation, rotation_angle_deg, translation_error_m
from tests.dataset.synthetic_scene import street_station, wall_station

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
    assert rot < TOL_DEG and trans < TOL_M
    q = a.quality
    assert q.fitness > 0.8 and q.overlap > 0.8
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


# --- the parts ------------------------------------------------------------------------------


def _plane(rng, normal, offset, n=3000):
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.cross(normal, [0.3, 0.5, 0.8])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    a, b = rng.uniform(-10, 10, (2, n))
    return offset * normal + a[:, None] * u + b[:, None] * v, np.tile(normal, (n, 1))


def _conditioning(planes):
    rng = np.random.default_rng(0)
    p, n = zip(*[_plane(rng, normal, 20.0) for normal in planes])
    p, n = np.vstack(p), np.vstack(n)
    return conditioning(p, n, np.zeros(len(p)), np.ones(len(p)), np.eye(3), 28.65)


def test_conditioning_separates_boxes_from_walls():
    box = _conditioning([(1, 0, 0), (0, 1, 0), (0, 0, 1)])
    wall = _conditioning([(1, 0, 0)])
    corner = _conditioning([(1, 0, 0), (0, 0, 1)])
    assert box.ratio > 1e-3
    assert wall.ratio < 1e-9 and corner.ratio < 1e-9
    # two planes leave the translation along their intersection line (y) free
    assert corner.weak.startswith("translation along") and abs(corner.weak_vector[1]) > 0.99


def test_near_keeps_every_target_point_within_the_radius():
    rng = np.random.default_rng(5)
    source = rng.uniform(-5, 5, (200, 3))
    target = rng.uniform(-8, 8, (20_000, 3))
    kept = near(target, source, 0.5)
    d = np.linalg.norm(target[:, None, :] - source[None, :, :], axis=2).min(axis=1)
    within = target[d <= 0.5]
    kept_set = {tuple(p) for p in kept.tolist()}
    assert all(tuple(p) in kept_set for p in within.tolist())
    assert d[np.isin(target, kept).all(axis=1)].max() <= 0.5 * 2 * np.sqrt(3) + 1e-9


def _quality(**changes) -> Quality:
    good = _conditioning([(1, 0, 0), (0, 1, 0), (0, 0, 1)])
    base = {"fitness": 0.9, "inlier_rmse_m": 0.02, "overlap": 0.8, "conditioning": good,
            "settled_m": 0.0, "settled_deg": 0.0, "n_source": 1000, "n_target": 1000,
            "residuals_m": np.zeros(10)}  # fmt: skip
    base.update(changes)
    return Quality(**base)


def test_verdict_names_every_failed_check():
    t = QualityThresholds()
    assert verdict(_quality(), t) == ()
    reasons = verdict(_quality(fitness=0.2, inlier_rmse_m=0.2, overlap=0.1, settled_m=0.01), t)
    assert [r.split(" ")[0] for r in reasons] == ["fitness", "inlier", "overlap", "not"]
    assert verdict(_quality(fitness=0.0), t) == (
        "no overlap: no MEMS point has a TLS point within 0.5 m",
    )


def test_config_is_strict():
    with pytest.raises(ValidationError, match="extra"):
        RegistrationConfig.model_validate({"stagez": []})
    with pytest.raises(ValidationError, match="extra"):
        RegistrationConfig.model_validate({"quality": {"min_fitnes": 0.1}})
    grow = [IcpStage(voxel_m=0.5, max_distance_m=1.0), IcpStage(voxel_m=0.2, max_distance_m=2.0)]
    with pytest.raises(ValidationError, match="must not grow"):
        RegistrationConfig(stages=tuple(grow))
    p2p = IcpStage(voxel_m=0.1, max_distance_m=0.3, method="point_to_point")
    with pytest.raises(ValidationError, match="last stage must be point_to_plane"):
        RegistrationConfig(stages=(p2p,))
    cfg = RegistrationConfig.model_validate({"global": {"seeds": [4]}})
    assert cfg.global_.seeds == (4,)
