"""The parts of the coarse-to-fine ICP that are plain array code: the tight crop near the
coarse-aligned source."""

from __future__ import annotations

import numpy as np

from dataset.calibration.icp import near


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
