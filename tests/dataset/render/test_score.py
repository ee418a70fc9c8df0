"""The ground truth's score on hand-made maps."""

from __future__ import annotations

import numpy as np
import pytest

from dataset.errors import RenderError
from dataset.render.score import score_ground_truth


def test_score_ground_truth_figures():
    truth = np.zeros((10, 10), np.float32)
    truth[:, :8] = 100.0  # 80 pixels seen
    truth[:, 8] = 400.0  # 10 pixels beyond the coverage range
    gt = np.zeros_like(truth)
    gt[:5, :8] = 101.0  # 40 pixels, 1 % off
    gt[5, :4] = 120.0  # 4 leaks (20 % off)
    gt[0, 9] = 50.0  # depth where the truth has none: a leak
    s = score_ground_truth(gt, truth)
    assert s.n_valid == 45 and s.n_seen == 80
    assert s.coverage == pytest.approx(44 / 80)
    assert s.leak_fraction == pytest.approx(5 / 45)
    assert s.mean_rel_error == pytest.approx((40 * 0.01 + 4 * 0.2) / 44, rel=1e-5)
    assert not s.passes()
    with pytest.raises(RenderError, match="shapes differ"):
        score_ground_truth(gt, truth[:5])
