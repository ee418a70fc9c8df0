"""The dataset card: DS/card.md with counts per split, depth histograms, coverage, and pictures
of a few samples (image / partial depth / ground truth), as PNGs under DS/card/.

Depth pictures use a log scale from 1 m to 2,500 m (the colour bar is drawn under each panel
row); black is "no depth". Histograms count depth values on log-spaced bins, read from at most
`histogram_samples` depth maps per split (evenly spread over the split).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dataset import store
from rig.files import atomic_write

CARD_FILE = "card.md"
CARD_DIR = "card"
DEPTH_RANGE_M = (1.0, 2500.0)
HIST_EDGES = np.geomspace(0.5, 2500.0, 41)


def colorize(
    depth: np.ndarray, lo: float = DEPTH_RANGE_M[0], hi: float = DEPTH_RANGE_M[1]
) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 RGB on a log scale (turbo), black where depth is 0."""
    d = np.asarray(depth, dtype=np.float32)
    valid = d > 0
    t = np.zeros(d.shape, np.float32)
    t[valid] = (np.log(np.clip(d[valid], lo, hi)) - math.log(lo)) / (math.log(hi) - math.log(lo))
    bgr = cv2.applyColorMap((t * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    bgr[~valid] = 0
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _colour_bar(width: int) -> np.ndarray:
    ramp = np.geomspace(*DEPTH_RANGE_M, width, dtype=np.float32)
    bar = np.repeat(colorize(ramp[None, :]), 14, axis=0)
    strip = np.full((30, width, 3), 255, np.uint8)
    strip[:14] = bar
    for metres in (1, 10, 100, 1000):
        x = int((math.log(metres) - math.log(DEPTH_RANGE_M[0]))
                / (math.log(DEPTH_RANGE_M[1]) - math.log(DEPTH_RANGE_M[0])) * (width - 1))  # fmt: skip
        cv2.putText(strip, f"{metres} m", (min(x, width - 50), 27), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (0, 0, 0), 1, cv2.LINE_AA)  # fmt: skip
    return strip


def sample_picture(sample: store.Sample) -> np.ndarray:
    """(H', W', 3) uint8 RGB: image | partial depth | ground truth (when present), labelled."""
    panels = [
        _label(sample.image, sample.id),
        _label(colorize(sample.partial_depth), "partial depth"),
    ]
    if sample.gt is not None:
        panels.append(_label(colorize(sample.gt), "ground truth"))
    row = np.concatenate(panels, axis=1)
    return np.concatenate([row, _colour_bar(row.shape[1])], axis=0)


def histogram_picture(hists: dict[str, np.ndarray], edges: np.ndarray = HIST_EDGES) -> np.ndarray:
    """A bar chart (log depth on x, share of pixels on y) of named histograms, RGB uint8."""
    w, h, pad = 640, 260, 40
    img = np.full((h + 2 * pad, w + 2 * pad, 3), 255, np.uint8)
    colours = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14)]
    n_bins = len(edges) - 1
    peak = max(
        (float(v.max()) / max(float(v.sum()), 1.0) for v in hists.values() if v.sum()), default=1.0
    )
    for k, (name, counts) in enumerate(hists.items()):
        share = counts / max(float(counts.sum()), 1.0)
        colour = colours[k % len(colours)]
        pts = []
        for b in range(n_bins):
            x = pad + int((b + 0.5) / n_bins * w)
            y = pad + h - int(share[b] / peak * h)
            pts.append((x, y))
        cv2.polylines(img, [np.array(pts, np.int32)], False, colour, 2, cv2.LINE_AA)
        cv2.putText(img, name, (pad + 8, pad + 16 + 16 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1,
                    cv2.LINE_AA)  # fmt: skip
    cv2.rectangle(img, (pad, pad), (pad + w, pad + h), (0, 0, 0), 1)
    for metres in (1, 10, 100, 1000):
        x = pad + int(np.interp(math.log(metres), np.log(edges), np.linspace(0, w, len(edges))))
        cv2.line(img, (x, pad + h), (x, pad + h + 5), (0, 0, 0), 1)
        cv2.putText(img, f"{metres} m", (x - 14, pad + h + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 0), 1, cv2.LINE_AA)  # fmt: skip
    return img


def _write_png(path: Path, rgb: np.ndarray) -> None:
    atomic_write(path, store.encode_png(rgb))


def _spread(items: Sequence, n: int) -> list:
    if len(items) <= n:
        return list(items)
    return [items[int(i)] for i in np.linspace(0, len(items) - 1, n).round()]


@dataclass(frozen=True)
class DepthStats:
    """What the card shows of one depth map: its histogram on HIST_EDGES (40,) int64 and its
    coverage (share of pixels with a depth)."""

    hist: np.ndarray
    coverage: float

    @classmethod
    def of(cls, depth: np.ndarray) -> DepthStats:
        valid = depth > 0
        return cls(np.histogram(depth[valid], bins=HIST_EDGES)[0], float(valid.mean()))


def card_figures(
    ds: Path,
    records: Sequence[store.SampleRecord],
    histogram_samples: int,
    stats: Mapping[str, DepthStats] | None = None,
):
    """Per split: (histograms {partial, gt}, coverage lists {partial, gt}) from a spread of its
    samples. stats: {depth map path relative to DS: its DepthStats} of maps the build still
    had in memory (the same figures, without reading the files back)."""
    stats = stats or {}
    out = {}
    for split in store.SPLITS:
        recs = [r for r in records if r.split == split]
        hist = {"partial": np.zeros(len(HIST_EDGES) - 1), "gt": np.zeros(len(HIST_EDGES) - 1)}
        cover: dict[str, list[float]] = {"partial": [], "gt": []}
        for r in _spread(recs, histogram_samples):
            for kind, rel in (("partial", r.partial_depth), ("gt", r.gt)):
                if rel is None:
                    continue
                st = stats.get(rel) or DepthStats.of(store.read_depth(ds / rel))
                hist[kind] += st.hist
                cover[kind].append(st.coverage)
        out[split] = (hist, cover)
    return out


def write_card(
    ds: str | Path,
    records: Sequence[store.SampleRecord],
    *,
    pictures: int = 4,
    histogram_samples: int = 200,
    stats: Mapping[str, DepthStats] | None = None,
) -> Path:
    """Write DS/card.md and its pictures for `records` (the dataset's samples); `stats` as in
    `card_figures`."""
    ds = Path(ds)
    figs = card_figures(ds, records, histogram_samples, stats)
    lines = ["# Dataset card", "", f"{len(records)} samples.", ""]
    lines += [
        "| split | samples | with ground truth | sources | resampling |",
        "|---|---|---|---|---|",
    ]
    for split in store.SPLITS:
        recs = [r for r in records if r.split == split]
        sources = Counter(f"{r.source.kind}:{r.source.capture}" for r in recs)
        modes = Counter(r.resampling for r in recs if r.resampling)
        lines.append(
            f"| {split} | {len(recs)} | {sum(r.gt is not None for r in recs)} | "
            + (", ".join(f"{k} ({v})" for k, v in sorted(sources.items())) or "-")
            + " | "
            + (", ".join(f"{k} ({v})" for k, v in sorted(modes.items())) or "-")
            + " |"
        )
    lines += ["", "## Coverage (share of pixels with a depth)", ""]
    lines += ["| split | maps read | partial depth: mean / min / max | ground truth: mean / min / max |",
              "|---|---|---|---|"]  # fmt: skip
    for split, (_, cover) in figs.items():
        cells = []
        for kind in ("partial", "gt"):
            c = cover[kind]
            cells.append(f"{np.mean(c):.1%} / {np.min(c):.1%} / {np.max(c):.1%}" if c else "-")
        lines.append(f"| {split} | {len(cover['partial'])} | {cells[0]} | {cells[1]} |")
    lines += ["", "## Depth histograms (share of valid pixels per log-spaced bin)", ""]
    written: set[str] = set()  # the pictures of this card, relative to DS
    for split, (hist, _) in figs.items():
        named = {f"{split} {k}": v for k, v in hist.items() if v.sum()}
        if not named:
            continue
        rel = f"{CARD_DIR}/histogram_{split}.png"
        _write_png(ds / rel, histogram_picture(named))
        written.add(rel)
        lines += [f"![{split} depth histogram]({rel})", ""]
    shown = _spread([r for r in records if r.gt is not None] or list(records), pictures)
    if shown:
        lines += ["## Samples", ""]
        reader = store.DatasetReader(ds)
        for r in shown:
            rel = f"{CARD_DIR}/sample_{r.id}.png"
            try:
                picture = sample_picture(reader.sample(reader.index_of(r.id)))
            except store.StoreError as err:
                lines += [f"({r.id}: cannot be shown: {err})", ""]
                continue
            _write_png(ds / rel, picture)
            written.add(rel)
            lines += [f"![{r.id}]({rel})", ""]
    path = ds / CARD_FILE
    atomic_write(path, ("\n".join(lines) + "\n").encode("utf-8"))
    # The pictures of an earlier card (a build that failed some samples) go: a resumed build's
    # card is a clean build's.
    for old in (ds / CARD_DIR).glob("*.png"):
        if f"{CARD_DIR}/{old.name}" not in written:
            old.unlink(missing_ok=True)
    return path
