"""IP-Basic with the global fill, and P scaling."""

from __future__ import annotations

import numpy as np
import pytest

from model.baselines import global_fill, ip_basic, ip_basic_extend, p_scaled
from model.errors import ModelError


def _sparse_plane(seed: int = 0, density: float = 0.08) -> tuple[np.ndarray, np.ndarray]:
    """A slanted plane (depth 10 m at the top to 30 m at the bottom row) sampled sparsely."""
    rng = np.random.default_rng(seed)
    h, w = 60, 80
    dense = np.repeat(np.linspace(10, 30, h, dtype=np.float32)[:, None], w, axis=1)
    sparse = np.where(rng.random((h, w)) < density, dense, 0).astype(np.float32)
    return dense, sparse


def test_ip_basic_fills_a_sparse_plane():
    dense, sparse = _sparse_plane()
    out = ip_basic(sparse)
    filled = out > 0
    assert filled.mean() > 0.99
    rel = np.abs(out[filled] - dense[filled]) / dense[filled]
    assert np.median(rel) < 0.03 and rel.mean() < 0.06


def test_ip_basic_keeps_near_points_in_front():
    # A near object (5 m) over a far wall (50 m): dilation of inverted depth prefers the near one.
    d = np.zeros((40, 40), np.float32)
    d[::3, ::3] = 50.0
    d[18:22, 18:22] = 5.0
    out = ip_basic(d)
    assert out[20, 20] == pytest.approx(5.0, abs=0.5)
    assert out[2, 2] == pytest.approx(50.0, abs=1.0)


def test_ip_basic_handles_depths_beyond_100m():
    d = np.zeros((30, 30), np.float32)
    d[::2, ::2] = 180.0
    out = ip_basic(d)
    assert np.all(out[out > 0] == pytest.approx(180.0, rel=1e-3))


def test_global_fill_reaches_outside_a_centre_crop():
    dense, _ = _sparse_plane()
    crop = np.zeros_like(dense)
    crop[20:40, 30:50] = dense[20:40, 30:50]
    ip = ip_basic(crop)
    assert (ip == 0).mean() > 0.2  # IP-Basic alone leaves the sides empty
    full = ip_basic_extend(crop)
    assert (full > 0).all()
    # Outside the crop only copies of measured depths appear (nothing is invented).
    lo, hi = dense[20:40].min(), dense[20:40].max()
    assert lo - 0.5 <= full.min() and full.max() <= hi + 0.5
    assert np.array_equal(full[ip > 0], ip[ip > 0])  # the fill only touches empty pixels


def test_global_fill_copies_the_nearest_value():
    d = np.zeros((1, 7), np.float32)
    d[0, 1], d[0, 5] = 3.0, 9.0
    assert global_fill(d).tolist() == [[3, 3, 3, 3, 9, 9, 9]] or global_fill(d).tolist() == [
        [3, 3, 3, 9, 9, 9, 9]
    ]
    assert global_fill(np.zeros((3, 3), np.float32)).max() == 0


def test_ip_basic_rejects_bad_shape():
    with pytest.raises(ModelError, match=r"\(H, W\)"):
        ip_basic(np.zeros((4, 4, 3), np.float32))


def test_p_scaled_matches_the_partial_median():
    depth = np.array([[1.0, 2.0, 3.0]], np.float32)
    partial = np.array([[0.0, 8.0, 0.0]], np.float32)
    assert p_scaled(depth, partial).tolist() == [[4.0, 8.0, 12.0]]
