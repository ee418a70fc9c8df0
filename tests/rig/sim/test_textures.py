"""Procedural textures: hashing, noise, patterns and their footprint fading."""

from __future__ import annotations

import numpy as np

from rig.sim import textures as tx


def test_hash_is_deterministic_uniform_and_seeded():
    i = np.arange(-5000, 5000)
    a = tx.hash_unit(i, i * 7, seed=3)
    assert np.array_equal(a, tx.hash_unit(i, i * 7, seed=3))
    assert a.min() >= 0.0 and a.max() < 1.0
    assert abs(a.mean() - 0.5) < 0.02
    assert np.mean(a != tx.hash_unit(i, i * 7, seed=4)) > 0.99
    # neighbouring lattice cells are uncorrelated
    assert abs(np.corrcoef(a[:-1], a[1:])[0, 1]) < 0.05


def test_value_noise_is_smooth_and_bounded():
    u = np.linspace(0, 50, 20001)
    n = tx.value_noise2(u, np.full_like(u, 0.3), seed=1)
    assert n.min() >= 0.0 and n.max() <= 1.0
    assert np.max(np.abs(np.diff(n))) < 0.01  # continuous at a step of 1/400 cell
    lattice = tx.value_noise2(np.arange(10.0), np.zeros(10), seed=1)
    assert np.allclose(lattice, tx.hash_unit(np.arange(10), np.zeros(10, int), seed=1))


def test_detail_fades_with_the_footprint():
    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 20, (2, 20000))
    sharp = tx.fbm2(u, v, np.full(u.shape, 0.001), scale=0.5, octaves=3)
    blurred = tx.fbm2(u, v, np.full(u.shape, 2.0), scale=0.5, octaves=3)
    assert sharp.std() > 0.1
    assert blurred.std() < 1e-6
    mortar_near, _ = tx.bricks(u, v, np.full(u.shape, 0.001))
    mortar_far, _ = tx.bricks(u, v, np.full(u.shape, 1.0))
    assert set(np.unique(mortar_near)) == {0.0, 1.0}
    assert 0.1 < mortar_near.mean() < 0.3  # joints are about a fifth of a wall
    assert np.allclose(mortar_far, 0.2)


def test_band_coverage_integrates_to_the_stripe_width():
    x = np.linspace(-1, 1, 200001)
    for fp in (0.001, 0.05, 0.5):
        cover = tx.band(x, 0.1, 0.12, np.full(x.shape, fp))
        assert abs(cover.sum() * (x[1] - x[0]) - 0.12) < 0.01
    assert tx.band(np.array([0.1]), 0.1, 0.12, np.array([0.001]))[0] == 1.0
    assert tx.band(np.array([0.5]), 0.1, 0.12, np.array([0.001]))[0] == 0.0


def test_planar_coords_follow_the_surface():
    p = np.array([[1.0, 2.0, 3.0]] * 3)
    n = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 1.0, 0]])
    u, v = tx.planar_coords(p, n)
    assert u.tolist() == [1.0, 2.0, 1.0] and v.tolist() == [2.0, 3.0, 3.0]
