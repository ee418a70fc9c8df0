"""The inference API: the LiDAR's returns kept at the output's resolution."""

from __future__ import annotations

import numpy as np
import torch

from model.inference import keep_returns, predict
from tests.model.helpers import micro_model


def test_keep_returns_by_hand():
    depth = np.full((2, 3), 7.0, np.float32)
    unc = np.full((2, 3), 0.5, np.float32)
    partial = np.array([[0.0, 12.5, np.nan], [3.0, 0.0, 0.0]], np.float32)
    d, u = keep_returns(depth, unc, partial)
    assert d.tolist() == [[7, 12.5, 7], [3, 7, 7]]
    assert u.tolist() == [[0.5, 0, 0.5], [0, 0.5, 0.5]]
    assert d.dtype == u.dtype == np.float32
    assert keep_returns(depth, None, partial)[1] is None


def test_predict_keeps_the_returns_at_the_image_size():
    # An image three times the network's 64x96, with a sparse scan the resize would blur.
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (192, 288, 3), dtype=np.uint8)
    partial = np.zeros((192, 288), np.float32)
    partial[60:130:2, 100:190:3] = rng.uniform(20, 80, (35, 30))
    K = np.array([[200.0, 0, 144], [0, 200.0, 96], [0, 0, 1]])
    on = partial > 0
    kept = predict(micro_model(True), image, partial, K)
    assert np.array_equal(kept.depth[on], partial[on])
    assert (kept.uncertainty[on] == 0).all() and (kept.uncertainty[~on] > 0).any()
    free = predict(micro_model(False), image, partial, K)
    assert not np.allclose(free.depth[on], partial[on], rtol=1e-3)


def test_predict_network_keeps_only_when_asked():
    # keep=None follows the config; keep=False is the paper's propagation on the same model.
    from model.inference import predict_network

    model = micro_model(True)
    g = torch.Generator().manual_seed(1)
    rgb = torch.rand(1, 3, 64, 96, generator=g)
    part = torch.zeros(1, 1, 64, 96)
    part[:, :, 20:44:2, 30:66:3] = 20 + 60 * torch.rand(1, 1, 12, 12, generator=g)
    on = part > 0
    kept = predict_network(model, rgb, part, ("pdc",))["pdc"][0]
    paper = predict_network(model, rgb, part, ("pdc",), keep=False)["pdc"][0]
    assert torch.equal(kept[on], part[on])
    assert not torch.allclose(paper[on], part[on], rtol=1e-3)
