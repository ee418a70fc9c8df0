"""Evaluation: the paper's table on a dataset split, with the ablation rows, the baselines, the
uncertainty quality and figure panels.

Rows (`METHODS`, each with its scale correction "SC", stated in every table):
- "STN" (P): the teacher's depth propagated over the five stages by Eq. (1) alone, no generator
  (the paper's ablation: "STN is the normal propagation without distribution generation");
- "STN+PPG" (P): the generator's five dropout samples per stage, averaged ("adds the
  distribution generation");
- "STN+PPG+PDC" (P): the samples composed per pixel by Eq. (4): the full model;
- "IP-Basic" (none): IP-Basic + global nearest fill on the partial depth alone;
- "MonoDepth2-P" (P): the teacher's depth scaled by the partial depth (the paper's Tab. 1 row);
- "Teacher-M" (M) and "Teacher-F" (F): the teacher with ground-truth median scaling, the
  oracle rows of Tab. 1, for reference.
With several KITTI resampling modes in the split (the manifest's "resampling"), the full model is
also scored per mode, as "STN+PPG+PDC [mode]" (Tab. 4).
The three ablation rows are the paper's test-time compositions, Eq. (1)-(4) as printed. With the
config's `extensions.model.keep_measured` (not in the paper) two more rows, "STN+PPG+keep" and
"STN+PPG+PDC+keep", score what `model.inference.predict` returns for such a model: every stage
keeps the measured depth and the output keeps the LiDAR's returns at the ground truth's size
(`keep_returns`). Keeping the returns makes Eq. (4)'s pull towards the partial depth moot, the
very thing the paper adds PDC for ("the mean ... cannot take advantage of partial depth map"),
so the paper's ablation is scored on the paper's compositions and the kept rows beside it.
Every row is also scored by distance from the input footprint (`model.metrics.DISTANCE_BINS`).
Metrics and their protocol: `model.metrics`. Predictions are resized to the ground truth's size.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypedDict

import cv2
import numpy as np

from model import metrics as M
from model.baselines import ip_basic_extend
from model.config import EvalConfig
from model.data import SampleSource, resize_sparse_depth
from model.errors import ModelError
from rig.files import atomic_write

# name -> (prediction source, scale mode)
METHODS: dict[str, tuple[str, str]] = {
    "STN": ("stn", "P"),
    "STN+PPG": ("mean", "P"),
    "STN+PPG+PDC": ("pdc", "P"),
    "IP-Basic": ("ip_basic", "none"),
    "MonoDepth2-P": ("teacher", "P"),
    "Teacher-M": ("teacher", "M"),
    "Teacher-F": ("teacher", "F"),
}
# The rows of a model that keeps the measured depth (`extensions.model.keep_measured`): name ->
# (prediction source, scale mode); sources "mean_keep" and "pdc_keep" are the compositions with every stage
# keeping the returns and the output keeping them at the ground truth's size.
KEPT: dict[str, tuple[str, str]] = {
    "STN+PPG+keep": ("mean_keep", "P"),
    "STN+PPG+PDC+keep": ("pdc_keep", "P"),
}
UNCERTAIN = ("STN+PPG", "STN+PPG+PDC")  # rows with an uncertainty map (the samples' std)
COMPOSED = ("stn", "mean", "pdc")  # the propagated rows (`model.ppg.COMPOSITIONS`)
AUSE_METRICS = ("rmse", "abs_rel", "a1")
FULL = "STN+PPG+PDC"
FULL_KEPT = "STN+PPG+PDC+keep"  # what `predict` returns for a model with `keep_measured`
# (a, b) pairs scored image by image as b - a (`model.metrics.paired_difference`): each step of
# the ablation (Tab. 5) and the full model against each baseline. Differences of a few
# centimetres between rows are common on small test sets; the interval says whether the order
# would survive another draw of the test views.
COMPARISONS = (
    ("STN", "STN+PPG"),
    ("STN+PPG", "STN+PPG+PDC"),
    ("MonoDepth2-P", "STN+PPG+PDC"),
    ("IP-Basic", "STN+PPG+PDC"),
)
# With the kept rows: their own last ablation step, what keeping the returns changes, and the
# kept full model against each baseline.
KEPT_COMPARISONS = (
    ("STN+PPG+keep", "STN+PPG+PDC+keep"),
    ("STN+PPG+PDC", "STN+PPG+PDC+keep"),
    ("MonoDepth2-P", "STN+PPG+PDC+keep"),
    ("IP-Basic", "STN+PPG+PDC+keep"),
)
COMPARED_METRICS = ("rmse", "a1", "abs_rel")


@dataclass(frozen=True)
class EvalResult:
    """table: {method: {region: {range bin: {metric: value, "n_images": k}}}}, where bin "all" of
    the uncertain rows also holds "ause_<metric>"; scale_modes: {method: SC};
    sparsification: {method: {region: {metric: {"fractions", "curve", "oracle", "ause"}}}} (mean
    curves over images); panels: written PNG paths; comparisons: {"b vs a": {region: {metric:
    `paired_difference`}}} over range bin "all", for the pairs of `COMPARISONS`."""

    table: dict
    scale_modes: dict[str, str]
    sparsification: dict
    n_images: int
    resampling_modes: list[str]
    panels: list[Path]
    gt_range: tuple[float, float | None]  # metres, the scored ground truth (None: no cap)
    comparisons: dict = field(default_factory=dict)
    # {method: {distance bin: {metric: mean, "n_images": k}}}: every valid GT pixel by its
    # distance from the input footprint (`model.metrics.DISTANCE_BINS`), range bin "all".
    by_distance: dict = field(default_factory=dict)


def _resize_to(x: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    return (
        x if x.shape == size else cv2.resize(x, (size[1], size[0]), interpolation=cv2.INTER_LINEAR)
    )


def evaluate(
    model,
    source: SampleSource,
    cfg: EvalConfig,
    out_dir: Path | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> EvalResult:
    """Score `model` (a `model.inference.LoadedModel`) on every sample of `source` with ground
    truth. Writes panels for the first cfg.n_panels samples into out_dir/panels when out_dir."""
    import torch

    from model.inference import keep_returns, predict_network, to_network

    # The generator's dropout samples (STN+PPG, PDC, the uncertainty) are drawn from a stream
    # seeded per image, so a table is reproducible and does not depend on the images before it.
    # torch.manual_seed reseeds every CUDA device, so all of them are forked and restored.
    rng_devices = list(range(torch.cuda.device_count())) if torch.cuda.is_available() else []

    kept = model.config.extensions.model.keep_measured
    methods = {}  # the kept rows right after the full model's
    for name, row in METHODS.items():
        methods[name] = row
        if name == FULL and kept:
            methods.update(KEPT)
    uncertain = UNCERTAIN + (tuple(KEPT) if kept else ())
    shown = FULL_KEPT if kept else FULL  # the panels show what `predict` returns
    n = len(source) if cfg.max_samples is None else min(len(source), cfg.max_samples)
    scores: dict[str, list] = {k: [] for k in methods}
    far: dict[str, list] = {k: [] for k in methods}  # per image, `M.score_masks` by distance
    curves: dict[str, dict[str, dict[str, list]]] = {
        k: {r: {m: [] for m in AUSE_METRICS} for r in M.REGIONS} for k in uncertain
    }
    teacher_keep: list[tuple[int, np.ndarray]] = []  # network-size teacher depth, for mode F
    m_factors: list[float] = []
    by_mode: dict[str, list] = {}
    panels: list[Path] = []
    groups: list[str] = []  # per scored image: its run of near-duplicate frames
    scored = 0
    for i in range(n):
        s = source.sample(i)
        if s.gt is None:
            continue
        gt = np.nan_to_num(s.gt.astype(np.float32))
        size = gt.shape
        partial = s.partial_depth.astype(np.float32)
        if partial.shape != size:
            partial = resize_sparse_depth(partial, *size)
        rgb, part = to_network(model, s.image, s.partial_depth)
        with torch.random.fork_rng(devices=rng_devices):
            torch.manual_seed(cfg.seed * 1_000_003 + i)
            outs = predict_network(model, rgb, part, COMPOSED, keep=False)
            if kept:
                more = predict_network(model, rgb, part, ("mean", "pdc"), keep=True)
                outs.update({f"{k}_keep": more[k] for k in ("mean", "pdc")})
        up = {k: _resize_to(d[0, 0].float().cpu().numpy(), size) for k, (d, _) in outs.items()}
        unc = {
            k: _resize_to(u[0, 0].float().cpu().numpy(), size)
            for k, (_, u) in outs.items()
            if u is not None
        }
        for k in ("mean_keep", "pdc_keep") if kept else ():  # the returns at the GT's size
            up[k], kept_unc = keep_returns(up[k], unc[k], partial)
            unc[k] = unc[k] if kept_unc is None else kept_unc
        up["ip_basic"] = ip_basic_extend(partial)
        teacher_keep.append((i, outs["teacher"][0][0, 0].float().cpu().numpy()))
        m_factors.append(M.scale_factor("M", up["teacher"], gt, partial, **_gt_range(cfg)))
        scaled = {}
        dist = M.distance_masks(gt, partial, **_gt_range(cfg))
        for name, (src, mode) in methods.items():
            if mode == "F":
                continue
            pred = up[src] * M.scale_factor(mode, up[src], gt, partial, **_gt_range(cfg))
            scaled[name] = pred
            scores[name].append(_score(pred, gt, partial, cfg))
            far[name].append(M.score_masks(pred, gt, dist, cfg.min_depth, cfg.max_depth))
        mode_name = s.record.resampling or ""
        by_mode.setdefault(mode_name, []).append(scores[FULL][-1])
        for name in uncertain:
            _add_curves(
                curves[name],
                np.clip(scaled[name], cfg.min_depth, cfg.max_depth),
                gt,
                partial,
                unc[methods[name][0]],
                cfg,
                seed=i,
            )
        if out_dir is not None and len(panels) < cfg.n_panels:
            panels.append(
                write_panel(
                    Path(out_dir) / "panels" / f"sample_{i:05d}.png",
                    s.image,
                    partial,
                    scaled[shown],
                    gt,
                    unc[methods[shown][0]],
                    M.valid_gt(gt, **_gt_range(cfg)),
                )
            )
        origin = s.record.source
        groups.append(f"{origin.capture}/{origin.station or ''}")
        scored += 1
        if progress is not None:
            progress(i + 1, n)
    if scored == 0:
        raise ModelError("no sample of the evaluation split has ground truth")
    fixed = M.fixed_scale(m_factors)
    for i, t in teacher_keep:
        s = source.sample(i)
        gt = np.nan_to_num(np.asarray(s.gt, dtype=np.float32))  # scored above: not None
        partial = s.partial_depth.astype(np.float32)
        if partial.shape != gt.shape:
            partial = resize_sparse_depth(partial, *gt.shape)
        pred = _resize_to(t, gt.shape) * fixed
        scores["Teacher-F"].append(_score(pred, gt, partial, cfg))
        dist = M.distance_masks(gt, partial, **_gt_range(cfg))
        far["Teacher-F"].append(M.score_masks(pred, gt, dist, cfg.min_depth, cfg.max_depth))
    table = {name: M.aggregate(rows) for name, rows in scores.items()}
    by_distance = {name: M.aggregate_bins(rows, M.DISTANCE_BINS) for name, rows in far.items()}
    modes = sorted(k for k in by_mode if k)
    if len(modes) > 1:
        for k in modes:
            table[f"{FULL} [{k}]"] = M.aggregate(by_mode[k])
    spars: dict[str, dict[str, dict[str, Any]]] = {}
    for name in uncertain:
        spars[name] = {}
        for region in M.REGIONS:
            spars[name][region] = {}
            for metric in AUSE_METRICS:
                rows = curves[name][region][metric]
                if not rows:
                    continue
                spars[name][region][metric] = {
                    "fractions": rows[0]["fractions"].tolist(),
                    "curve": np.mean([r["curve"] for r in rows], axis=0).tolist(),
                    "oracle": np.mean([r["oracle"] for r in rows], axis=0).tolist(),
                    "ause": float(np.mean([r["ause"] for r in rows])),
                }
                table[name][region]["all"][f"ause_{metric}"] = spars[name][region][metric]["ause"]
    scale_modes = {name: mode for name, (_, mode) in methods.items()}
    scale_modes.update({k: METHODS[FULL][1] for k in table if k not in scale_modes})
    comparisons = {
        f"{b} vs {a}": {
            region: {
                metric: M.paired_difference(
                    scores[a], scores[b], groups, region, "all", metric, cfg.n_bootstrap, cfg.seed
                )
                for metric in COMPARED_METRICS
            }
            for region in M.REGIONS
        }
        for a, b in COMPARISONS + (KEPT_COMPARISONS if kept else ())
    }
    return EvalResult(
        table,
        scale_modes,
        spars,
        scored,
        modes,
        panels,
        (cfg.min_depth, cfg.max_gt_depth),
        comparisons,
        by_distance,
    )


class _GtRange(TypedDict):
    min_depth: float
    max_gt_depth: float | None


def _gt_range(cfg: EvalConfig) -> _GtRange:
    return {"min_depth": cfg.min_depth, "max_gt_depth": cfg.max_gt_depth}


def _score(pred, gt, partial, cfg: EvalConfig):
    return M.score_image(pred, gt, partial, cfg.min_depth, cfg.max_depth, cfg.max_gt_depth)


def _add_curves(store: dict, pred, gt, partial, unc, cfg: EvalConfig, seed: int) -> None:
    """AUSE of one image per region and metric; a region with more than cfg.ause_max_pixels
    pixels is scored on a fixed random subset of that many (seeded by the image index)."""
    rng = np.random.default_rng(seed)
    for region, mask in M.region_masks(gt, partial, **_gt_range(cfg)).items():
        idx = np.flatnonzero(mask)
        if idx.size < cfg.ause_steps:
            continue
        if idx.size > cfg.ause_max_pixels:
            idx = np.sort(rng.choice(idx, cfg.ause_max_pixels, replace=False))
        p, g, u = pred.ravel()[idx], gt.ravel()[idx], unc.ravel()[idx]
        for metric in AUSE_METRICS:
            store[region][metric].append(M.ause(p, g, u, metric, cfg.ause_steps))


def _colour(
    x: np.ndarray, lo: float, hi: float, cmap: int, valid: np.ndarray | None = None
) -> np.ndarray:
    """(H, W) values -> (H, W, 3) BGR uint8 through an OpenCV colour map; invalid pixels black."""
    t = np.clip((x - lo) / max(hi - lo, 1e-9), 0, 1)
    img = cv2.applyColorMap((t * 255).astype(np.uint8), cmap)
    if valid is not None:
        img[~valid] = 0
    return img


def panel_image(
    image: np.ndarray,
    partial: np.ndarray,
    pred: np.ndarray,
    gt: np.ndarray,
    unc: np.ndarray,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """The paper's figure layout in one row: image, partial depth, prediction, error map (AbsRel
    on the scored GT `valid`, default every valid GT pixel; 0 to 0.5), uncertainty. Depths
    share one inverse-depth colour scale."""
    size = gt.shape
    img = cv2.cvtColor(
        cv2.resize(image, (size[1], size[0])) if image.shape[:2] != size else image,
        cv2.COLOR_RGB2BGR,
    )
    valid = M.valid_gt(gt) if valid is None else valid
    hi_d = float(np.percentile(gt[valid], 95)) if valid.any() else float(pred.max())
    inv = lambda d: 1.0 / np.maximum(d, 1e-3)  # noqa: E731 - near = bright, as in the paper's figures
    lo_i, hi_i = 1.0 / max(hi_d, 1e-3), float(np.percentile(inv(pred), 99))
    tiles = [
        ("image", img),
        ("partial depth", _colour(inv(partial), lo_i, hi_i, cv2.COLORMAP_MAGMA, partial > 0)),
        ("prediction", _colour(inv(pred), lo_i, hi_i, cv2.COLORMAP_MAGMA)),
        (
            "error |d-d*|/d*",
            _colour(np.abs(pred - gt) / np.maximum(gt, 1e-3), 0.0, 0.5, cv2.COLORMAP_JET, valid),
        ),
        (
            "uncertainty",
            _colour(unc, 0.0, float(np.percentile(unc, 99)) + 1e-6, cv2.COLORMAP_VIRIDIS),
        ),
    ]
    out = []
    for label, tile in tiles:
        tile = tile.copy()
        cv2.putText(
            tile, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA
        )
        out.append(tile)
    return np.concatenate(out, axis=1)


def write_panel(path: Path, image, partial, pred, gt, unc, valid=None) -> Path:
    ok, buf = cv2.imencode(".png", panel_image(image, partial, pred, gt, unc, valid))
    if not ok:
        raise ModelError(f"could not encode the panel for {path}")
    atomic_write(path, buf.tobytes())
    return path


def _clean(x):
    """NaN -> None, recursively, so the JSON is standard."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def table_json(result: EvalResult) -> dict:
    """The table as `{method: {region: {range_bin: {metric: value}}}}`."""
    return _clean(result.table)


METRIC_HEADERS = {
    "abs_rel": "AbsRel",
    "sq_rel": "SqRel",
    "rmse": "RMSE",
    "rmse_log": "RMSE log",
    "a1": "δ<1.25",
    "a2": "δ<1.25²",
    "a3": "δ<1.25³",
}
REGION_TITLES = {
    "all": "all valid ground truth",
    "outside": "only pixels outside the partial-depth input",
}


def to_markdown(result: EvalResult, title: str = "LEAD evaluation") -> str:
    """One table per region (rows: method x range bin), then the uncertainty table."""
    lines = [
        f"# {title}",
        "",
        f"{result.n_images} images; metrics averaged per image; SC = scale correction (M: per-image GT median, F: fixed mean scale, P: from the partial depth, none).",
        "Ground truth scored: "
        + (
            f"{result.gt_range[0]:g} to {result.gt_range[1]:g} m."
            if result.gt_range[1] is not None
            else f"deeper than {result.gt_range[0]:g} m (no cap)."
        ),
    ]
    if result.resampling_modes:
        lines.append(f"Resampling modes: {', '.join(result.resampling_modes)}.")
    if FULL_KEPT in result.table:
        lines.append(
            "STN, STN+PPG and STN+PPG+PDC are the paper's compositions; the rows '+keep' keep "
            "the LiDAR's returns at every stage and in the output "
            "(`extensions.model.keep_measured`, not in the paper): what `predict` returns for "
            "this model."
        )
    for region in M.REGIONS:
        lines += ["", f"## Region: {REGION_TITLES[region]}", ""]
        lines.append(
            "| Method | SC | Range | Images | " + " | ".join(METRIC_HEADERS.values()) + " |"
        )
        lines.append("|---|---|---|---|" + "---|" * len(METRIC_HEADERS))
        for name, regions in result.table.items():
            for rng, vals in regions[region].items():
                cells = [_fmt(vals.get(k)) for k in METRIC_HEADERS]
                lines.append(
                    f"| {name} | {result.scale_modes.get(name, '')} | {rng} | {vals['n_images']} | "
                    + " | ".join(cells)
                    + " |"
                )
    if result.by_distance:
        lines += _distance_lines(result)
    lines += ["", "## Uncertainty (sparsification, AUSE; lower is better)", ""]
    lines.append(
        "| Method | Region | "
        + " | ".join(f"AUSE {METRIC_HEADERS[m]}" for m in AUSE_METRICS)
        + " |"
    )
    lines.append("|---|---|" + "---|" * len(AUSE_METRICS))
    for name, regions in result.sparsification.items():
        for region, per in regions.items():
            lines.append(
                f"| {name} | {region} | "
                + " | ".join(_fmt(per.get(m, {}).get("ause")) for m in AUSE_METRICS)
                + " |"
            )
    if result.comparisons:
        lines += [
            "",
            "## Paired differences (range all; 95 % interval of a bootstrap over stations/drives)",
            "",
            "Each cell is b - a averaged over the images both score, then the interval from "
            "resampling whole groups of near-duplicate frames (a TLS station, a KITTI drive); an "
            "interval that holds 0 means the order of the two rows is within what another draw "
            f"of test views could reverse. No interval with fewer than {M.MIN_GROUPS} groups. "
            "Negative is better for errors, positive for δ.",
            "",
            "| b vs a | Region | Images | Groups | "
            + " | ".join(f"Δ {METRIC_HEADERS[m]}" for m in COMPARED_METRICS)
            + " |",
            "|---|---|---|---|" + "---|" * len(COMPARED_METRICS),
        ]
        for pair, regions in result.comparisons.items():
            for region, per in regions.items():
                first = per[COMPARED_METRICS[0]]
                lines.append(
                    f"| {pair} | {region} | {first['n_images']} | {first['n_groups']} | "
                    + " | ".join(_fmt_diff(per[m]) for m in COMPARED_METRICS)
                    + " |"
                )
    return "\n".join(lines) + "\n"


def _distance_lines(result: EvalResult) -> list[str]:
    bins = list(M.DISTANCE_BINS)
    counts = next(iter(result.by_distance.values()))
    lines = [
        "",
        "## Error by distance from the input (all valid ground truth, range all)",
        "",
        "Each pixel by its distance from the partial depth's footprint, in fractions of the "
        "image width (inside: the footprint); each cell is RMSE (m) / δ<1.25, averaged over the "
        "images with pixels in the bin (images: "
        + ", ".join(f"{b} {counts[b]['n_images']}" for b in bins)
        + ").",
        "",
        "| Method | SC | " + " | ".join(bins) + " |",
        "|---|---|" + "---|" * len(bins),
    ]
    for name, per in result.by_distance.items():
        cells = [
            "-" if per[b]["n_images"] == 0 else f"{_fmt(per[b]['rmse'])} / {_fmt(per[b]['a1'])}"
            for b in bins
        ]
        lines.append(f"| {name} | {result.scale_modes.get(name, '')} | " + " | ".join(cells) + " |")
    return lines


def _fmt_diff(d: dict) -> str:
    """'+0.064 [+0.014, +0.116]'; the interval is left out where there is none (NaN)."""
    v, lo, hi = d["diff"], d["ci_low"], d["ci_high"]
    if not math.isfinite(v):
        return "-"
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return f"{v:+.3f}"
    return f"{v:+.3f} [{lo:+.3f}, {hi:+.3f}]"


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.3f}"


def write_outputs(result: EvalResult, out_dir: Path) -> list[Path]:
    """results.md, results.json (the table), sparsification.json, comparisons.json (the paired
    differences), by_distance.json (the errors by distance from the input) and scored.json (what
    was scored: images, ground-truth range, scale modes) into out_dir."""
    out_dir = Path(out_dir)
    paths = [
        out_dir / "results.md",
        out_dir / "results.json",
        out_dir / "sparsification.json",
        out_dir / "scored.json",
        out_dir / "comparisons.json",
        out_dir / "by_distance.json",
    ]
    scored = {
        "n_images": result.n_images,
        "gt_min_depth_m": result.gt_range[0],
        "gt_max_depth_m": result.gt_range[1],
        "scale_modes": result.scale_modes,
        "resampling_modes": result.resampling_modes,
    }
    atomic_write(paths[0], to_markdown(result).encode())
    atomic_write(paths[1], (json.dumps(table_json(result), indent=2) + "\n").encode())
    atomic_write(paths[2], (json.dumps(_clean(result.sparsification), indent=2) + "\n").encode())
    atomic_write(paths[3], (json.dumps(scored, indent=2) + "\n").encode())
    atomic_write(paths[4], (json.dumps(_clean(result.comparisons), indent=2) + "\n").encode())
    bins = {k: list(v) for k, v in M.DISTANCE_BINS.items()}  # inf -> null: no upper bound
    by_distance = {"bins": bins, "methods": result.by_distance}
    atomic_write(paths[5], (json.dumps(_clean(by_distance), indent=2) + "\n").encode())
    return paths
