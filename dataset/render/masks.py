"""Masks that drop ground-truth depths the scan cannot vouch for:
- `seen_through`: depths whose camera ray crosses space the scanner never saw (an unscanned
  surface, e.g. a car's flank facing only the camera, can hide what the scanner saw behind it);
- `dynamic_mask`: pixels where the live MEMS depth disagrees with the scan (objects that moved
  between the scan and the drive);
- `motion_masks` / `scanned_movers`: over the whole image (the Tele-15 covers only its centre),
  what the station's still camera saw move: what moves in the frame itself, and the scan points
  taken while something moved at their pixel (the scan holds that object wherever its columns
  caught it).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from dataset.errors import RenderError
from dataset.render.scan import ScanView
from rig.camera import Intrinsics, unproject_pixels
from rig.geometry import as_transform


def seen_through(
    intrinsics: Intrinsics,
    depth: np.ndarray,
    view: ScanView,
    T_tls_cam: np.ndarray,
    *,
    near_m: float = 1.0,
    step_factor: float = 1.1,
    end_margin: float = 0.05,
    margin_rel: float = 0.02,
    margin_m: float = 0.1,
    min_unseen_samples: int = 2,
    chunk: int = 1 << 16,
) -> np.ndarray:
    """Which depths (H, W) the scanner vouches for: the camera ray of the pixel, from `near_m`
    to (1 - end_margin) of its depth, runs through space the scanner saw empty.

    A surface the camera sees but the scanner never sampled (a parked car's flank facing the
    camera, the scanner standing behind it) leaves no point to occlude what the scanner saw
    behind it; its volume, though, lies in the scanner's shadow, so camera rays crossing it fail
    here. Samples along each ray are spaced by `step_factor` (geometric). T_tls_cam: (4, 4).
    Returns (H, W) bool, True where the depth is > 0 and every sample is seen empty.
    """
    if not step_factor > 1.0:
        raise RenderError(f"seen_through: step_factor must be > 1, got {step_factor}")
    d = np.asarray(depth, dtype=np.float32)
    T = as_transform(T_tls_cam, "T_tls_cam")
    ok = np.zeros(d.shape, dtype=bool)
    pix = np.flatnonzero(d.reshape(-1) > 0)
    if pix.size == 0:
        return ok
    ends = d.reshape(-1)[pix] * np.float32(1.0 - end_margin)
    order = np.argsort(ends, kind="stable")  # chunks of similar depth need similar sample counts
    pix, ends = pix[order], ends[order]
    rows, cols = np.divmod(pix, d.shape[1])
    xy = unproject_pixels(intrinsics, np.column_stack([cols, rows]).astype(np.float64))
    xy = xy.astype(np.float32)
    R, t0 = T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32)
    log_step = math.log(step_factor)
    unseen = np.zeros(pix.size, dtype=np.int32)
    for s in range(0, pix.size, chunk):
        e = ends[s : s + chunk]
        n_steps = math.ceil(math.log(max(float(e[-1]), near_m) / near_m) / log_step) + 1
        ts = (near_m * step_factor ** np.arange(n_steps)).astype(np.float32)
        which, k = np.nonzero(ts[None, :] < e[:, None])  # only the samples before each end
        if which.size == 0:
            continue
        tk = ts[k]
        cam = np.empty((which.size, 3), dtype=np.float32)
        cam[:, 0] = xy[s + which, 0] * tk
        cam[:, 1] = xy[s + which, 1] * tk
        cam[:, 2] = tk
        free = view.seen_empty(cam @ R.T + t0, margin_rel=margin_rel, margin_m=margin_m)
        unseen[s : s + chunk] = np.bincount(which[~free], minlength=e.size)
    ok.reshape(-1)[pix] = unseen < min_unseen_samples
    return ok


def disk(radius: int) -> np.ndarray:
    """(2 radius + 1, 2 radius + 1) bool: a disc, the structuring element of the dilations."""
    yy, xx = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    return xx * xx + yy * yy <= radius * radius


def dynamic_mask(
    live_depth: np.ndarray,
    gt_depth: np.ndarray,
    *,
    rel_tolerance: float = 0.05,
    abs_tolerance_m: float = 0.3,
    neighbourhood: int = 1,
    dilate_px: int = 6,
) -> np.ndarray:
    """Pixels where the live (MEMS) depth disagrees with the static ground truth, dilated.

    live_depth, gt_depth: (H, W) float32 metres, 0 = none. A live point conflicts when it is
    nearer than the nearest or farther than the farthest ground-truth depth within its
    (2 neighbourhood + 1)^2 window by more than max(abs_tolerance_m, rel_tolerance * depth): an
    object present in only one of the two (it moved between the scan and the drive). Pixels with
    no ground truth nearby cannot be judged and do not conflict. Returns (H, W) bool: the
    conflicts grown by a disc of `dilate_px` pixels (the MEMS points are sparse; the object
    covers the gaps between them).
    """
    live = np.asarray(live_depth, dtype=np.float32)
    gt = np.asarray(gt_depth, dtype=np.float32)
    if live.shape != gt.shape or live.ndim != 2:
        raise RenderError(
            f"dynamic_mask: expected two (H, W) maps of one size, got {live.shape} and {gt.shape}"
        )
    size = 2 * neighbourhood + 1
    g_min = ndimage.minimum_filter(np.where(gt > 0, gt, np.inf), size=size, mode="nearest")
    g_max = ndimage.maximum_filter(np.where(gt > 0, gt, -np.inf), size=size, mode="nearest")
    judged = (live > 0) & np.isfinite(g_min)
    with np.errstate(invalid="ignore"):
        tol_lo = np.maximum(abs_tolerance_m, rel_tolerance * g_min)
        tol_hi = np.maximum(abs_tolerance_m, rel_tolerance * g_max)
        conflict = judged & ((live < g_min - tol_lo) | (live > g_max + tol_hi))
    if dilate_px > 0 and conflict.any():
        conflict = ndimage.binary_dilation(conflict, structure=disk(int(dilate_px)))
    return conflict


def motion_masks(
    frames: np.ndarray,
    *,
    abs_threshold: float = 12.0,
    rel_threshold: float = 0.08,
    blur_px: int = 3,
) -> np.ndarray:
    """Where something moves in each of the camera frames of a station (the camera stood
    still): the pixels where a frame departs from the frames' per-pixel median.

    frames: (K, H, W) or (K, H, W, C) images of one station, 8-bit levels (uint16 is scaled
    down). Each frame is scaled to the median by its own gain (exposure jitter) and box-blurred
    over `blur_px` pixels (sensor noise); a pixel moves in a frame when it departs from the
    median by more than max(abs_threshold, rel_threshold * median) in a channel. Returns
    (K, H, W) bool; all False with fewer than three frames (no median to judge by).
    """
    f = np.asarray(frames)
    if f.ndim not in (3, 4):
        raise RenderError(f"motion_masks: expected frames (K, H, W[, C]), got shape {f.shape}")
    scale = 255.0 / 65535.0 if f.dtype == np.uint16 else 1.0
    f = f.astype(np.float32) * np.float32(scale)
    if f.ndim == 3:
        f = f[..., None]
    moved = np.zeros(f.shape[:3], dtype=bool)
    if f.shape[0] < 3:
        return moved
    if blur_px > 1:
        f = ndimage.uniform_filter(f, size=(1, blur_px, blur_px, 1), mode="nearest")
    med = np.median(f, axis=0)
    lit = med > 20.0
    limit = np.maximum(np.float32(abs_threshold), np.float32(rel_threshold) * med)
    for k in range(f.shape[0]):
        ratio = f[k][lit] / med[lit]
        gain = np.float32(np.median(ratio)) if ratio.size else np.float32(1.0)
        moved[k] = np.any(np.abs(f[k] / gain - med) > limit, axis=-1)
    return moved


def scanned_movers(
    pixel: np.ndarray,
    time_ns: np.ndarray,
    frame_times_ns: np.ndarray,
    moved: np.ndarray,
    *,
    slack_ns: int | None = None,
) -> np.ndarray:
    """Pixels whose scan points may lie on a moving object: the camera saw motion at the
    point's pixel in a frame next to the instant the scanner took the point.

    pixel: (M,) flat pixel index of the scan points that make the ground truth; time_ns: (M,)
    their capture times on the camera frames' clock; frame_times_ns: (K,) increasing;
    moved: (K, H, W) bool from `motion_masks`. A point counts against the two frames around
    its time; a point taken more than `slack_ns` (default: the median frame interval) before
    the first or after the last frame counts against all of them (nothing tells what was
    there). Returns (H, W) bool.
    """
    k_frames, h, w = moved.shape
    t = np.asarray(frame_times_ns, dtype=np.int64)
    if t.shape != (k_frames,) or (k_frames > 1 and np.any(np.diff(t) <= 0)):
        raise RenderError(
            f"scanned_movers: expected {k_frames} increasing frame times, got shape {t.shape}"
        )
    out = np.zeros(h * w, dtype=bool)
    if k_frames == 0 or pixel.size == 0:
        return out.reshape(h, w)
    flat = moved.reshape(k_frames, -1)
    slack = int(np.median(np.diff(t))) if slack_ns is None and k_frames > 1 else int(slack_ns or 0)
    tp = np.asarray(time_ns, dtype=np.int64)
    pixel = np.asarray(pixel, dtype=np.int64)
    inside = (tp >= t[0] - slack) & (tp <= t[-1] + slack)
    idx = np.searchsorted(t, tp[inside])
    after = np.minimum(idx, k_frames - 1)
    before = np.clip(idx - 1, 0, k_frames - 1)
    p_in = pixel[inside]
    hit = flat[before, p_in] | flat[after, p_in]
    out[p_in[hit]] = True
    p_out = pixel[~inside]
    ever = np.logical_or.reduce(flat, axis=0)  # (H * W,) moved in some frame
    out[p_out[ever[p_out]]] = True
    return out.reshape(h, w)


def invalidate(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """A copy of `depth` (H, W) with the pixels of `mask` set to 0 (invalid)."""
    out = np.array(depth, dtype=np.float32, copy=True)
    out[np.asarray(mask, dtype=bool)] = 0.0
    return out
