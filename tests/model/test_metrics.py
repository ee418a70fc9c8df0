"""The depth metrics against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model.errors import ModelError
from model.metrics import (
    DISTANCE_BINS,
    aggregate,
    aggregate_bins,
    ause,
    depth_errors,
    distance_masks,
    fixed_scale,
    footprint_distance,
    input_footprint,
    paired_difference,
    region_masks,
    scale_factor,
    score_image,
    score_masks,
)


def test_depth_errors_by_hand():
    gt = np.array([10.0, 20.0, 40.0])
    pred = np.array([12.0, 20.0, 20.0])
    e = depth_errors(pred, gt)
    assert e["abs_rel"] == pytest.approx((0.2 + 0 + 0.5) / 3)
    assert e["sq_rel"] == pytest.approx((4 / 10 + 0 + 400 / 40) / 3)
    assert e["rmse"] == pytest.approx(math.sqrt((4 + 0 + 400) / 3))
    assert e["rmse_log"] == pytest.approx(
        math.sqrt((math.log(10 / 12) ** 2 + 0 + math.log(2) ** 2) / 3)
    )
    # max ratios: 1.2, 1, 2 -> < 1.25: 2 of 3; < 1.5625: 2 of 3; < 1.953: 2 of 3.
    assert (e["a1"], e["a2"], e["a3"]) == pytest.approx((2 / 3, 2 / 3, 2 / 3))


def test_depth_errors_rejects_empty():
    with pytest.raises(ModelError, match="non-empty"):
        depth_errors(np.array([]), np.array([]))


def test_scale_modes():
    gt = np.array([[10.0, 20.0, 30.0, 0.0]])
    pred = np.array([[5.0, 10.0, 15.0, 99.0]])
    partial = np.array([[0.0, 40.0, 0.0, 0.0]])
    assert scale_factor("none", pred, gt, partial) == 1.0
    assert scale_factor("M", pred, gt, partial) == pytest.approx(2.0)  # 20 / 10 over valid GT
    assert scale_factor("P", pred, gt, partial) == pytest.approx(4.0)  # 40 / 10 on the input pixel
    assert scale_factor("F", pred, gt, partial, fixed=1.5) == 1.5
    assert fixed_scale([2.0, 4.0, math.nan]) == pytest.approx(3.0)
    with pytest.raises(ModelError, match="fixed mean scale"):
        scale_factor("F", pred, gt, partial)
    with pytest.raises(ModelError, match="scale mode must be"):
        scale_factor("Q", pred, gt, partial)
    assert scale_factor("P", pred, gt, np.zeros_like(partial)) == 1.0  # nothing to scale from


def test_outside_region_excludes_the_gaps_inside_a_sparse_scan():
    gt = np.full((7, 9), 20.0)
    partial = np.zeros((7, 9))
    partial[1, 2] = partial[1, 5] = partial[4, 2] = partial[4, 5] = 10.0  # a sparse 4x4 "scan"
    inside = np.zeros((7, 9), bool)
    inside[1:5, 2:6] = True  # its footprint, gaps included
    assert (input_footprint(partial) == inside).all()
    assert (region_masks(gt, partial)["outside"] == ~inside).all()
    assert not input_footprint(np.zeros((3, 3))).any()
    assert region_masks(gt, np.zeros((7, 9)))["outside"].all()


def test_regions_and_range_bins():
    gt = np.array([[10.0, 50.0, 100.0, 200.0, 0.0, np.nan]])
    partial = np.array([[0.0, 0.0, 0.0, 200.0, 0.0, 0.0]])
    masks = region_masks(gt, partial)
    assert masks["all"].tolist() == [[True, True, True, True, False, False]]
    assert masks["outside"].tolist() == [[True, True, True, False, False, False]]
    pred = gt.copy()
    pred[0, 1] = 100.0  # the one wrong pixel: 50 m predicted as 100 m
    pred = np.nan_to_num(pred)
    s = score_image(pred, np.nan_to_num(gt), partial)
    assert s["all"]["<80m"]["abs_rel"] == pytest.approx(0.5)  # pixels 10 m and 50 m
    assert s["all"][">80m"]["abs_rel"] == 0.0  # 100 m, 200 m
    assert s["all"]["all"]["abs_rel"] == pytest.approx(0.25)
    assert s["outside"]["<80m"]["abs_rel"] == pytest.approx(0.5)  # the 10 m and 50 m pixels
    assert s["outside"][">80m"]["rmse"] == 0.0  # only the 100 m pixel
    assert s["outside"]["all"]["a1"] == pytest.approx(2 / 3)


def test_footprint_distance_by_hand():
    partial = np.zeros((5, 20))
    partial[1:4, 2:5] = 10.0  # a dense 3x3 footprint in columns 2-4
    d = footprint_distance(partial)
    assert d.dtype == np.float32 and d.shape == (5, 20)
    assert (d[1:4, 2:5] == 0).all()
    assert d[2, 9] == pytest.approx(5.0, abs=1e-3)  # 5 px right of column 4
    assert d[2, 0] == pytest.approx(2.0, abs=1e-3)
    assert d[0, 9] == pytest.approx(math.hypot(5, 1), abs=1e-2)  # off the corner (1, 4)
    assert np.isinf(footprint_distance(np.zeros((3, 3)))).all()


def test_distance_bins_split_the_valid_ground_truth_by_width_fraction():
    # Width 100: one footprint column at x = 0; x is then the distance in pixels.
    gt = np.full((2, 100), 30.0)
    gt[1, 50] = np.nan  # not valid: in no bin
    partial = np.zeros((2, 100))
    partial[:, 0] = 30.0
    masks = distance_masks(np.nan_to_num(gt), partial)
    assert list(masks) == list(DISTANCE_BINS)
    cols = {k: sorted(set(np.nonzero(m)[1].tolist())) for k, m in masks.items()}
    assert cols["inside"] == [0]
    assert cols["0-0.1"] == list(range(1, 11))  # (0, 0.1 W]
    assert cols["0.1-0.2"] == list(range(11, 21))
    assert cols["0.2-0.3"] == list(range(21, 31))
    assert cols[">0.3"] == list(range(31, 100))
    total = sum(m.astype(int) for m in masks.values())
    assert (total == np.isfinite(gt)).all()  # a partition of the valid pixels
    assert not any(m.any() for m in distance_masks(gt, np.zeros((2, 100))).values())


def test_errors_by_distance_grow_where_the_prediction_drifts():
    # Exact on the footprint, 10 % too far 1-10 px away, 50 % too far beyond 30 px.
    gt = np.full((1, 100), 20.0)
    partial = np.zeros((1, 100))
    partial[0, 0] = 20.0
    pred = gt.copy()
    pred[0, 1:11] = 22.0
    pred[0, 31:] = 30.0
    s = score_masks(pred, gt, distance_masks(gt, partial))
    assert s["inside"]["rmse"] == 0.0 and s["0.1-0.2"]["abs_rel"] == 0.0
    assert s["0-0.1"]["abs_rel"] == pytest.approx(0.1) and s["0-0.1"]["a1"] == 1.0
    assert s[">0.3"]["rmse"] == pytest.approx(10.0) and s[">0.3"]["a1"] == 0.0
    empty = score_masks(pred, gt, {"none": np.zeros((1, 100), bool)})
    assert empty == {"none": None}
    agg = aggregate_bins([s, {**s, ">0.3": None}], DISTANCE_BINS)
    assert agg[">0.3"]["n_images"] == 1 and agg[">0.3"]["rmse"] == pytest.approx(10.0)
    assert agg["inside"]["n_images"] == 2
    with pytest.raises(ModelError, match="share a shape"):
        score_masks(pred[:, :50], gt, {})


def test_aggregate_averages_per_image_not_per_pixel():
    big = score_image(np.full((1, 4), 10.0), np.full((1, 4), 10.0), np.zeros((1, 4)))  # 4 px, exact
    small = score_image(np.array([[20.0]]), np.array([[10.0]]), np.zeros((1, 1)))  # 1 px, AbsRel 1
    agg = aggregate([big, small])
    assert agg["all"]["all"]["abs_rel"] == pytest.approx(0.5)  # per pixel it would be 0.2
    assert agg["all"]["all"]["n_images"] == 2
    assert agg["all"][">80m"]["n_images"] == 0 and math.isnan(agg["all"][">80m"]["rmse"])


def test_prediction_is_clamped():
    s = score_image(np.array([[5000.0]]), np.array([[100.0]]), np.zeros((1, 1)), max_depth=200.0)
    assert s["all"]["all"]["abs_rel"] == pytest.approx(1.0)


def test_ground_truth_beyond_the_cap_is_not_scored():
    gt = np.array([[10.0, 100.0, 900.0]])
    pred = np.array([[10.0, 120.0, 300.0]])
    capped = score_image(pred, gt, np.zeros_like(gt), max_gt_depth=500.0)
    assert capped["all"]["all"]["rmse"] == pytest.approx(math.sqrt(400 / 2))  # 900 m not scored
    assert capped["all"][">80m"]["abs_rel"] == pytest.approx(0.2)
    uncapped = score_image(pred, gt, np.zeros_like(gt))
    assert uncapped["all"]["all"]["rmse"] == pytest.approx(math.sqrt((400 + 600**2) / 3))
    # the cap is exclusive and applies to M's median too: median(10, 100) / median(10, 120)
    assert region_masks(gt, np.zeros_like(gt), max_gt_depth=100.0)["all"].tolist() == [
        [True, False, False]
    ]
    assert scale_factor("M", pred, gt, None, max_gt_depth=500.0) == pytest.approx(55 / 65)


def test_ause_zero_when_uncertainty_orders_like_the_error():
    rng = np.random.default_rng(0)
    gt = rng.uniform(5, 50, 200)
    pred = gt + rng.normal(0, 2, 200)
    err = np.abs(pred - gt)
    assert ause(pred, gt, err, "rmse")["ause"] == pytest.approx(0.0, abs=1e-12)
    assert ause(pred, gt, err / gt, "abs_rel")["ause"] == pytest.approx(0.0, abs=1e-12)
    assert (
        ause(pred, gt, -err, "rmse")["ause"] > ause(pred, gt, rng.random(200), "rmse")["ause"] > 0
    )


def test_ause_known_case():
    # Four pixels with errors 4, 3, 2, 1 (gt 10); n_steps 4 removes 0, 1, 2, 3 pixels.
    gt = np.full(4, 10.0)
    pred = gt + np.array([4.0, 3.0, 2.0, 1.0])
    out = ause(pred, gt, np.array([1.0, 2.0, 3.0, 4.0]), "rmse", n_steps=4)  # worst order
    rmse = lambda e: math.sqrt(np.mean(np.square(e)))  # noqa: E731
    oracle = [rmse([4, 3, 2, 1]), rmse([3, 2, 1]), rmse([2, 1]), rmse([1])]
    curve = [rmse([4, 3, 2, 1]), rmse([4, 3, 2]), rmse([4, 3]), rmse([4])]
    assert out["oracle"].tolist() == pytest.approx(oracle)
    assert out["curve"].tolist() == pytest.approx(curve)
    diff = np.array(curve) - np.array(oracle)
    expected = sum((diff[k] + diff[k + 1]) / 2 * 0.25 for k in range(3))
    assert out["ause"] == pytest.approx(expected)


@pytest.mark.parametrize("metric", ["rmse", "abs_rel", "sq_rel", "rmse_log", "a1", "a3"])
def test_sparsification_matches_the_metric_on_the_kept_pixels(metric):
    from model.metrics import sparsification

    rng = np.random.default_rng(1)
    gt = rng.uniform(5, 80, 97)
    pred = gt * rng.uniform(0.6, 1.6, 97)
    order = rng.permutation(97)
    curve = sparsification(pred, gt, order, metric, n_steps=10)
    for k in range(10):
        keep = order[round(k / 10 * 97) :]
        v = depth_errors(pred[keep], gt[keep])[metric]
        assert curve[k] == pytest.approx(1 - v if metric in ("a1", "a2", "a3") else v)


def _abs_rel_image(rel: float) -> dict:
    """One scored image whose AbsRel is `rel` (gt 10 m, prediction 10 (1 + rel) m)."""
    return score_image(np.array([[10.0 * (1 + rel)]]), np.array([[10.0]]), np.zeros((1, 1)))


def test_paired_difference_resamples_whole_groups():
    # Station "x": b is 0.1 worse than a on all ten frames; station "y": 0.1 better on all ten.
    a = [_abs_rel_image(0.2)] * 20
    b = [_abs_rel_image(0.3)] * 10 + [_abs_rel_image(0.1)] * 10
    groups = ["x"] * 10 + ["y"] * 10
    d = paired_difference(a, b, groups, "all", "all", "abs_rel", n_boot=4000, seed=1, min_groups=2)
    assert d["diff"] == pytest.approx(0.0, abs=1e-12)
    assert (d["n_images"], d["n_groups"]) == (20, 2)
    # Two groups resampled: means -0.1 (y twice, p = 1/4), 0 or +0.1; the 95 % interval spans
    # both, where resampling the twenty frames one by one would give about +-0.045.
    assert d["ci_low"] == pytest.approx(-0.1) and d["ci_high"] == pytest.approx(0.1)
    # By default two stations are too few for an interval: the mean alone.
    d = paired_difference(a, b, groups, "all", "all", "abs_rel")
    assert d["diff"] == pytest.approx(0.0, abs=1e-12) and math.isnan(d["ci_low"])


def test_paired_difference_consistent_groups_and_degenerate_cases():
    a = [_abs_rel_image(0.2)] * 6
    b = [_abs_rel_image(0.1)] * 6
    d = paired_difference(a, b, list("xxyyzz"), "all", "all", "abs_rel", min_groups=3)
    assert d["diff"] == pytest.approx(-0.1)
    assert d["ci_low"] == pytest.approx(-0.1) and d["ci_high"] == pytest.approx(-0.1)
    # One group: nothing to resample, so no interval (not a zero-width one).
    one = paired_difference(a, b, ["x"] * 6, "all", "all", "abs_rel")
    assert one["diff"] == pytest.approx(-0.1) and math.isnan(one["ci_low"])
    # Images a bin has no pixel in are left out of the pairing.
    none = paired_difference(a, b, list("xxyyzz"), "all", ">80m", "abs_rel")
    assert none["n_images"] == 0 and math.isnan(none["diff"])
    with pytest.raises(ModelError, match="as long"):
        paired_difference(a, b[:5], list("xxyyzz"), "all", "all", "abs_rel")
    with pytest.raises(ModelError, match="metric must be one of"):
        paired_difference(a, b, list("xxyyzz"), "all", "all", "mae")
