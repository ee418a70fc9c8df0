"""The Tele-15 model: scan pattern, field of view, coverage, range limits and noise."""

from __future__ import annotations

import numpy as np
import pytest

from rig.sim.meshes import PartBuilder
from rig.sim.raycast import Caster
from rig.sim.scene import build_street
from rig.sim.tele15 import PACKET_INTERVAL_NS, POINT_INTERVAL_NS, Tele15Model, measure

M = Tele15Model()


def _pattern(seconds: float, t0: float = 123.4):
    n = round(seconds * 1e9 / POINT_INTERVAL_NS) // 6 * 6
    t = t0 + np.arange(n) * POINT_INTERVAL_NS * 1e-9
    return M.pattern_deg(t, np.arange(n) % 6)


def test_timing_matches_the_real_sensor():
    assert POINT_INTERVAL_NS == 4160 and PACKET_INTERVAL_NS == 399_360
    assert pytest.approx(240_000, rel=0.002) == 1e9 / POINT_INTERVAL_NS


def test_field_of_view_is_14_5_by_16_2_degrees():
    az, el = _pattern(0.5)
    assert np.ptp(az) == pytest.approx(14.5, abs=0.1)
    assert np.ptp(el) == pytest.approx(16.2, abs=0.1)


def test_six_lasers_step_down_in_elevation():
    _, el = _pattern(0.0096)  # 2304 points: 384 runs of six
    step = np.diff(el.reshape(-1, 6), axis=1)
    assert np.median(step) == pytest.approx(-0.33, abs=0.03)


def test_rosette_covers_the_field_of_view_in_a_tenth_of_a_second():
    az, el = _pattern(0.1)
    cell = 0.3
    inside = lambda a, e: (np.abs(a / 7.25) ** 3 + np.abs(e / 8.1) ** 3) <= 1  # noqa: E731
    ca = np.arange(-7.25 + cell / 2, 7.25, cell)
    ce = np.arange(-8.1 + cell / 2, 8.1, cell)
    A, E = np.meshgrid(ca, ce, indexing="ij")
    cells = inside(A, E)
    hit = np.zeros(A.shape, bool)
    hit[
        ((az + 7.25) // cell).astype(int).clip(0, len(ca) - 1),
        ((el + 8.1) // cell).astype(int).clip(0, len(ce) - 1),
    ] = True
    assert (hit & cells).sum() / cells.sum() > 0.99


def test_pattern_never_repeats():
    a1, e1 = _pattern(0.1, t0=0.0)
    a2, e2 = _pattern(0.1, t0=0.1)
    assert np.median(np.hypot(a1 - a2, e1 - e2)) > 0.5


def test_detection_range_follows_the_specification():
    p = M.detection_probability
    assert p(np.array([500.0]), np.array([0.8]))[0] == pytest.approx(0.5, abs=0.02)
    assert p(np.array([320.0]), np.array([0.1]))[0] == pytest.approx(0.5, abs=0.02)
    assert p(np.array([100.0]), np.array([0.1]))[0] > 0.999
    assert p(np.array([700.0]), np.array([0.8]))[0] < 0.05
    sigma = M.range_sigma(np.array([30.0, 70.0, 120.0]), np.array([0.1, 0.1, 0.1]))
    assert sigma[0] == pytest.approx(0.02) and sigma[1] == pytest.approx(0.02, rel=0.01)
    assert sigma[2] == pytest.approx(0.04, rel=0.05)


def _wall(distance: float, nir_tint: float = 1.0) -> Caster:
    b = PartBuilder("facade", "concrete")
    obj = b.new_object((nir_tint,) * 3)
    b.add_quads([[distance, -50.0, -50.0]], [[0, 100.0, 0]], [[0, 0, 100.0]], obj)
    return Caster((b.build(),))


def _shoot(caster, n, seed=0):
    scene = build_street(np.random.default_rng(0), 10.0)
    d = M.directions(100.0 + np.arange(n) * 4.16e-6, np.arange(n) % 6)
    R = np.broadcast_to(np.eye(3), (n, 3, 3))
    p = np.zeros((n, 3))
    return measure(M, caster, scene, R, p, d, np.zeros(n, np.int64), np.random.default_rng(seed)), d


def test_range_noise_is_two_centimetres_on_a_wall():
    (xyz, refl, tag), _ = _shoot(_wall(20.0), 20000)
    ok = np.any(xyz != 0, axis=1) & (tag == 0x10)
    assert ok.mean() > 0.99
    err = xyz[ok, 0] - 20.0  # the wall is the plane x = 20
    assert np.std(err) == pytest.approx(0.02, rel=0.1)
    assert abs(np.mean(err)) < 0.002
    assert 0 < np.median(refl[ok]) <= 150
    assert set(np.unique(tag)) <= {0x10, 0x18}


def test_nothing_closer_than_three_metres():
    (xyz, refl, tag), _ = _shoot(_wall(2.5), 5000)
    returned = np.any(xyz != 0, axis=1)
    assert returned.mean() < 0.01  # only the rare false alarms (tagged as noise)
    assert np.all(tag[returned] == 0x18) and np.all(refl[~returned] == 0)
    assert np.all(np.linalg.norm(xyz[returned], axis=1) >= 3.0)
