"""THE one implementation of the depth metrics (numpy; train-time validation and lead-eval both
import this module).

Protocol (reference notes Part B §1.5, Monodepth2 `evaluate_depth.py`; LEAD paper §4):
- per image: AbsRel, SqRel, RMSE, RMSE log, delta < 1.25, 1.25^2, 1.25^3 over the image's scored
  pixels; the dataset figure is the mean over images that have scored pixels (per image, not per
  pixel, as Monodepth2 does);
- valid ground truth: finite, > `min_depth` and < `max_gt_depth` when one is given. Monodepth2
  scores KITTI to 80 m, where its LiDAR ground truth ends; LEAD's scanner sees to 2.5 km but the
  extender is built to reach the partial-depth sensor's range (the Tele-15's rated 500 m, the
  default of `EvalConfig.max_gt_depth`): beyond it no signal the rig records (LiDAR returns,
  parallax between frames) tells depth, and a handful of such pixels would make RMSE a measure
  of guessing (see `EvalConfig`);
- predictions are clamped to [min_depth, max_depth] after scaling (Monodepth2 clamps to 80 m);
- range bins on the ground-truth depth: "<80m", ">80m" (LEAD Tab. 2), "all";
- two regions, stated in every table: "all" (every valid GT pixel) and "outside" (only pixels
  outside the partial-depth input's footprint, `input_footprint`: the convex hull of its
  measured pixels). prdepth's depth-uncropping protocol scores `cropped_depth == 0`, which for
  its dense crops is exactly "outside the crop"; a MEMS scan is sparse inside its field of
  view, and scoring its gaps (a few pixels from a measurement, easy interpolation) as
  "outside" would mix interpolation into the extension figure;
- scale correction (LEAD Tab. 1 "SC"): "none"; "M" the per-image ratio median(GT)/median(pred)
  over the valid GT; "F" one fixed factor, the mean of the per-image M factors over the test
  set; "P" median(partial)/median(pred) over the measured partial-depth pixels.

Shapes: pred, gt, partial, uncertainty are (H, W) float arrays in metres on the same grid.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import cv2
import numpy as np

from model.errors import ModelError

METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
LOWER_IS_BETTER = {
    "abs_rel": True,
    "sq_rel": True,
    "rmse": True,
    "rmse_log": True,
    "a1": False,
    "a2": False,
    "a3": False,
}
# name -> [low, high) in metres of ground truth.
RANGE_BINS: dict[str, tuple[float, float]] = {
    "<80m": (0.0, 80.0),
    ">80m": (80.0, math.inf),
    "all": (0.0, math.inf),
}
REGIONS = ("all", "outside")
# Distance of a pixel from the input footprint (`footprint_distance`), in fractions of the image
# width: (low, high]. "inside" is the footprint itself. How far beyond the sensor's field of view
# the extension still holds is what a rig's user needs from an extender; a Tele-15 footprint in
# a 70-degree camera spans about a fifth of the width, so the sides lie up to ~0.4 away.
DISTANCE_BINS: dict[str, tuple[float, float]] = {
    "inside": (0.0, 0.0),
    "0-0.1": (0.0, 0.1),
    "0.1-0.2": (0.1, 0.2),
    "0.2-0.3": (0.2, 0.3),
    ">0.3": (0.3, math.inf),
}
# Fewer groups than this give no paired interval (`paired_difference`).
MIN_GROUPS = 5
SCALE_MODES = ("none", "M", "F", "P")


def depth_errors(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """The seven metrics over matching 1-D arrays of positive depths (metres)."""
    if pred.shape != gt.shape or pred.ndim != 1 or pred.size == 0:
        raise ModelError(
            f"depth_errors needs two equal non-empty 1-D arrays, got {pred.shape} and {gt.shape}"
        )
    pred, gt = pred.astype(np.float64), gt.astype(np.float64)
    thresh = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(diff**2 / gt)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25**2)),
        "a3": float(np.mean(thresh < 1.25**3)),
    }


def valid_gt(
    gt: np.ndarray, min_depth: float = 1e-3, max_gt_depth: float | None = None
) -> np.ndarray:
    """(H, W) bool: finite ground truth deeper than min_depth (and nearer than max_gt_depth)."""
    valid = np.isfinite(gt) & (gt > min_depth)
    return valid if max_gt_depth is None else valid & (gt < max_gt_depth)


def median_ratio(ref: np.ndarray, pred: np.ndarray, mask: np.ndarray) -> float:
    """median(ref[mask]) / median(pred[mask]); NaN when the mask is empty."""
    if not mask.any():
        return math.nan
    return float(np.median(ref[mask]) / np.median(pred[mask]))


def scale_factor(
    mode: str,
    pred: np.ndarray,
    gt: np.ndarray | None,
    partial: np.ndarray | None,
    fixed: float | None = None,
    min_depth: float = 1e-3,
    max_gt_depth: float | None = None,
) -> float:
    """The factor that `mode` multiplies the prediction by (see the module docstring).
    "M" needs gt, "P" needs partial, "F" needs `fixed` (see `fixed_scale`). An image with no
    pixel to take a P or M median over keeps factor 1."""
    if mode == "none":
        return 1.0
    if mode == "F":
        if fixed is None or not math.isfinite(fixed):
            raise ModelError("scale mode F needs the fixed mean scale of the test set")
        return float(fixed)
    if mode == "M":
        if gt is None:
            raise ModelError("scale mode M needs ground truth")
        r = median_ratio(gt, pred, valid_gt(gt, min_depth, max_gt_depth))
    elif mode == "P":
        if partial is None:
            raise ModelError("scale mode P needs the partial depth")
        r = median_ratio(partial, pred, partial > 0)
    else:
        raise ModelError(f"scale mode must be one of {SCALE_MODES}, got {mode!r}")
    return r if math.isfinite(r) else 1.0


def fixed_scale(m_factors: Iterable[float]) -> float:
    """Mode F: the mean of the per-image M factors (LEAD Tab. 1, "a fixed scale that is the mean
    scale")."""
    vals = np.array([f for f in m_factors if math.isfinite(f)], dtype=np.float64)
    if vals.size == 0:
        raise ModelError("no image had ground truth to take an M scale from")
    return float(vals.mean())


def input_footprint(partial: np.ndarray) -> np.ndarray:
    """(H, W) bool: the region the partial depth covers, the convex hull of its measured pixels
    (pixel centres, boundary included) together with the measured pixels themselves. All False
    when nothing is measured."""
    on = partial > 0
    if not on.any():
        return on
    ys, xs = np.nonzero(on)
    hull = cv2.convexHull(np.stack([xs, ys], axis=1).astype(np.int32))
    out = np.zeros(on.shape, np.uint8)
    cv2.fillConvexPoly(out, hull, 1)
    return out.astype(bool) | on


def footprint_distance(partial: np.ndarray) -> np.ndarray:
    """(H, W) float32: each pixel's Euclidean distance from the input footprint
    (`input_footprint`) in pixels, 0 on the footprint; inf everywhere when nothing is measured."""
    foot = input_footprint(partial)
    if not foot.any():
        return np.full(partial.shape, np.inf, np.float32)
    return cv2.distanceTransform((~foot).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def distance_masks(
    gt: np.ndarray, partial: np.ndarray, min_depth: float = 1e-3, max_gt_depth: float | None = None
) -> dict[str, np.ndarray]:
    """{distance bin: valid GT pixels in it} for `DISTANCE_BINS` (fractions of the width); all
    empty when nothing is measured (no footprint to be far from)."""
    frac = footprint_distance(partial) / gt.shape[1]
    valid = valid_gt(gt, min_depth, max_gt_depth) & np.isfinite(frac)
    out = {}
    for name, (lo, hi) in DISTANCE_BINS.items():
        out[name] = valid & (frac == 0) if hi == 0 else valid & (frac > lo) & (frac <= hi)
    return out


def score_masks(
    pred: np.ndarray,
    gt: np.ndarray,
    masks: dict[str, np.ndarray],
    min_depth: float = 1e-3,
    max_depth: float = 1000.0,
) -> dict[str, dict[str, float] | None]:
    """{name: metrics or None (no pixel)} of one already-scaled prediction over each of `masks`
    (e.g. `distance_masks`), clamped as `score_image`."""
    if pred.shape != gt.shape:
        raise ModelError(f"pred and gt must share a shape, got {pred.shape} and {gt.shape}")
    pred = np.clip(pred, min_depth, max_depth)
    return {name: depth_errors(pred[m], gt[m]) if m.any() else None for name, m in masks.items()}


def region_masks(
    gt: np.ndarray,
    partial: np.ndarray,
    min_depth: float = 1e-3,
    max_gt_depth: float | None = None,
) -> dict[str, np.ndarray]:
    """{"all": valid GT, "outside": valid GT outside the partial depth's footprint
    (`input_footprint`)}."""
    valid = valid_gt(gt, min_depth, max_gt_depth)
    return {"all": valid, "outside": valid & ~input_footprint(partial)}


def score_image(
    pred: np.ndarray,
    gt: np.ndarray,
    partial: np.ndarray,
    min_depth: float = 1e-3,
    max_depth: float = 1000.0,
    max_gt_depth: float | None = None,
) -> dict[str, dict[str, dict[str, float] | None]]:
    """{region: {range bin: metrics or None (no pixel)}} for one already-scaled prediction.
    The prediction is clamped to [min_depth, max_depth]; ground truth from max_gt_depth on is
    not scored."""
    if not (pred.shape == gt.shape == partial.shape):
        raise ModelError(
            f"pred, gt and partial must share a shape, got {pred.shape}, {gt.shape}, {partial.shape}"
        )
    return {
        region: score_masks(
            pred,
            gt,
            {name: mask & (gt >= lo) & (gt < hi) for name, (lo, hi) in RANGE_BINS.items()},
            min_depth,
            max_depth,
        )
        for region, mask in region_masks(gt, partial, min_depth, max_gt_depth).items()
    }


def aggregate(
    scores: list[dict[str, dict[str, dict[str, float] | None]]],
) -> dict[str, dict[str, dict[str, float]]]:
    """Mean over images of `score_image` results -> {region: {bin: {metric: mean, "n_images": k}}}.
    A bin no image has pixels in gets NaN metrics and n_images 0."""
    return {region: aggregate_bins([s[region] for s in scores], RANGE_BINS) for region in REGIONS}


def aggregate_bins(
    scores: list[dict[str, dict[str, float] | None]], bins: Iterable[str]
) -> dict[str, dict[str, float]]:
    """Mean over images of {bin: metrics or None} -> {bin: {metric: mean, "n_images": k}} (each
    bin over the images that have pixels in it; NaN and 0 where none has)."""
    out: dict[str, dict[str, float]] = {}
    for name in bins:
        rows = [r for s in scores if (r := s[name]) is not None]
        agg = {k: float(np.mean([r[k] for r in rows])) if rows else math.nan for k in METRICS}
        agg["n_images"] = len(rows)
        out[name] = agg
    return out


def _pixel_terms(pred: np.ndarray, gt: np.ndarray, metric: str) -> np.ndarray:
    """Per-pixel terms whose mean is the metric as an error (RMSE and RMSE log: before the
    square root; deltas: 1 where the ratio fails the threshold, so the mean is 1 - delta)."""
    p, g = pred.astype(np.float64), gt.astype(np.float64)
    if metric == "rmse":
        return (p - g) ** 2
    if metric == "abs_rel":
        return np.abs(p - g) / g
    if metric == "sq_rel":
        return (p - g) ** 2 / g
    if metric == "rmse_log":
        return (np.log(p) - np.log(g)) ** 2
    k = {"a1": 1, "a2": 2, "a3": 3}.get(metric)
    if k is None:
        raise ModelError(f"metric must be one of {METRICS}, got {metric!r}")
    return (np.maximum(p / g, g / p) >= 1.25**k).astype(np.float64)


def sparsification(
    pred: np.ndarray, gt: np.ndarray, order: np.ndarray, metric: str = "rmse", n_steps: int = 20
) -> np.ndarray:
    """Sparsification curve over 1-D arrays: the metric (as an error: deltas become 1 - delta)
    on the pixels left after removing the first round(f N) pixels of `order` (most uncertain
    first), for f = 0, 1/n_steps, ..., (n_steps - 1)/n_steps -> (n_steps,) array. Suffix sums of
    the per-pixel terms give every point in one pass."""
    n = pred.size
    terms = _pixel_terms(pred, gt, metric)[order]
    suffix = np.cumsum(terms[::-1])[::-1]  # suffix[k] = sum of terms[k:]
    starts = np.array([round(k / n_steps * n) for k in range(n_steps)])
    curve = suffix[starts] / (n - starts)
    return np.sqrt(curve) if metric in ("rmse", "rmse_log") else curve


def ause(
    pred: np.ndarray, gt: np.ndarray, unc: np.ndarray, metric: str = "rmse", n_steps: int = 20
) -> dict[str, object]:
    """Area under the sparsification error (Ilg et al. 2018; Poggi et al. 2020) for one image.

    pred, gt, unc: 1-D arrays over the scored pixels. The sparsification curve removes pixels by
    decreasing uncertainty, the oracle by decreasing true error (the metric's own per-pixel error:
    |d - d*| for RMSE, |d - d*|/d* for AbsRel and SqRel, the log error for RMSE log and the ratio
    for deltas); AUSE is the trapezoid area of their difference over the removed fraction
    [0, (n_steps - 1)/n_steps], in the metric's units (not normalised).
    """
    if not (pred.shape == gt.shape == unc.shape) or pred.ndim != 1 or pred.size < n_steps:
        raise ModelError(
            f"ause needs equal 1-D arrays of at least {n_steps} pixels, got {pred.shape}, {gt.shape}, {unc.shape}"
        )
    # The oracle's order: the metric's own per-pixel error (for deltas, the depth ratio).
    err = (
        _pixel_terms(pred, gt, metric)
        if metric in ("rmse", "abs_rel", "sq_rel", "rmse_log")
        else np.maximum(pred / gt, gt / pred)
    )
    # Stable sorts with a fixed tie order, so equal uncertainties give a reproducible curve.
    by_unc = np.argsort(-unc, kind="stable")
    by_err = np.argsort(-err, kind="stable")
    curve = sparsification(pred, gt, by_unc, metric, n_steps)
    oracle = sparsification(pred, gt, by_err, metric, n_steps)
    fractions = np.arange(n_steps) / n_steps
    return {
        "ause": float(np.trapezoid(curve - oracle, fractions)),
        "fractions": fractions,
        "curve": curve,
        "oracle": oracle,
    }


def paired_difference(
    a: list[dict[str, dict[str, dict[str, float] | None]]],
    b: list[dict[str, dict[str, dict[str, float] | None]]],
    groups: list[str],
    region: str,
    range_bin: str,
    metric: str,
    n_boot: int = 2000,
    seed: int = 0,
    level: float = 0.95,
    min_groups: int = MIN_GROUPS,
) -> dict[str, float]:
    """Method b minus method a on the same images, with a cluster-bootstrap interval.

    a, b: `score_image` results of two methods, one per image, in the same order; groups: one
    key per image naming the run of near-duplicate frames it belongs to (a TLS station, a KITTI
    drive). Returns {"diff", "ci_low", "ci_high", "n_images", "n_groups"}: diff is the mean over
    the images both score of b's metric minus a's (negative: b better for errors, worse for the
    deltas); the interval is the percentile bootstrap at `level` that resamples whole groups
    with replacement. A station's frames differ by a few centimetres of vehicle sway, so
    resampling single frames would count one view many times and give an interval far too
    narrow; the group is the unit that carries independent information. With few groups the
    percentile interval is itself too narrow (with two it is just the span of their means), so
    below `min_groups` groups the interval is NaN rather than a figure that looks like one.
    """
    if not (len(a) == len(b) == len(groups)):
        raise ModelError(
            f"a, b and groups must be as long, got {len(a)}, {len(b)}, {len(groups)} entries"
        )
    if metric not in METRICS:
        raise ModelError(f"metric must be one of {METRICS}, got {metric!r}")
    pairs = [(i, a[i][region][range_bin], b[i][region][range_bin]) for i in range(len(a))]
    scored = [(i, ai, bi) for i, ai, bi in pairs if ai is not None and bi is not None]
    keep = [i for i, _, _ in scored]
    no_interval = {"ci_low": math.nan, "ci_high": math.nan}
    if not keep:
        return {"diff": math.nan, **no_interval, "n_images": 0, "n_groups": 0}
    d = np.array([bi[metric] - ai[metric] for _, ai, bi in scored])
    _, g = np.unique([groups[i] for i in keep], return_inverse=True)
    sums, counts = np.bincount(g, weights=d), np.bincount(g).astype(np.float64)
    out = {"diff": float(d.mean()), "n_images": len(keep), "n_groups": int(sums.size)}
    if sums.size < max(2, min_groups):
        return {**out, **no_interval}
    pick = np.random.default_rng(seed).integers(0, sums.size, size=(n_boot, sums.size))
    boot = sums[pick].sum(axis=1) / counts[pick].sum(axis=1)
    lo, hi = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2])
    return {**out, "ci_low": float(lo), "ci_high": float(hi)}
