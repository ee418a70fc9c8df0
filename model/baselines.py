"""Baselines that need no training (numpy / OpenCV): IP-Basic with a global fill, and the
P scaling that turns any depth (the teacher's: the paper's MonoDepth2-P row) metric.

IP-Basic (Ku et al. 2018, `fill_in_fast`, reference notes Part B §3.1), paper variant: fast +
extrapolate + Gaussian blur. IP-Basic only extrapolates upwards and its largest dilation reaches
~15 px, so for a centre or bottom crop the sides stay empty; `global_fill` then copies the
nearest filled value into every remaining hole (the notes' suggested extension baseline).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from model.errors import ModelError
from model.metrics import scale_factor

FULL_KERNEL_5 = np.ones((5, 5), np.uint8)
FULL_KERNEL_7 = np.ones((7, 7), np.uint8)
FULL_KERNEL_31 = np.ones((31, 31), np.uint8)
DIAMOND_KERNEL_5 = np.array(
    [[0, 0, 1, 0, 0], [0, 1, 1, 1, 0], [1, 1, 1, 1, 1], [0, 1, 1, 1, 0], [0, 0, 1, 0, 0]],
    dtype=np.uint8,
)
EMPTY = 0.1  # IP-Basic's "no depth" threshold, metres


def ip_basic(
    depth: np.ndarray,
    max_depth: float | None = None,
    extrapolate: bool = True,
    blur: str = "gaussian",
) -> np.ndarray:
    """IP-Basic `fill_in_fast`. depth: (H, W) metres, 0 = none -> (H, W) float32 metres, 0 where
    nothing reached.

    max_depth is the inversion constant (IP-Basic uses 100 m, so near points win dilations);
    None takes max(100, 1.01 x the deepest input) so LEAD's 200 m returns stay positive.
    """
    if depth.ndim != 2:
        raise ModelError(f"ip_basic expects an (H, W) depth map, got shape {depth.shape}")
    # The OpenCV stubs type their results loosely (any numeric dtype).
    d: np.ndarray = np.asarray(depth, dtype=np.float32).copy()
    d[~np.isfinite(d)] = 0
    if max_depth is None:
        max_depth = max(100.0, 1.01 * float(d.max(initial=0.0)))
    valid = d > EMPTY
    d[valid] = max_depth - d[valid]  # 1. invert: near = large
    d = cv2.dilate(d, DIAMOND_KERNEL_5)  # 2. dilate
    d = cv2.morphologyEx(d, cv2.MORPH_CLOSE, FULL_KERNEL_5)  # 3. close small holes
    empty = d < EMPTY  # 4. fill empties with a 7x7 dilation
    d[empty] = cv2.dilate(d, FULL_KERNEL_7)[empty]
    if extrapolate:  # 5. copy each column's top-most value up, then a 31x31 fill
        has = d > EMPTY
        top = has.argmax(axis=0)  # first filled row of each column
        top_val = d[top, np.arange(d.shape[1])]
        filled = np.asarray(has.any(axis=0))  # columns with any value
        fill = (np.arange(d.shape[0])[:, None] < top[None, :]) & filled[None, :]
        d = np.where(fill, top_val[None, :], d).astype(np.float32)
        empty = d < EMPTY
        d[empty] = cv2.dilate(d, FULL_KERNEL_31)[empty]
    d = cv2.medianBlur(d, 5)  # 6. median
    valid = d > EMPTY
    if blur == "bilateral":  # 7. blur
        d = cv2.bilateralFilter(d, 5, 1.5, 2.0)
    elif blur == "gaussian":
        # Normalised by the blurred validity: IP-Basic blurs the raw map, which mixes the
        # empty pixels' zeros into the border of the filled region (a rim of wrong depths that
        # the global fill would then copy across the whole image). Inside the filled region
        # the two are identical.
        blurred = cv2.GaussianBlur(d, (5, 5), 0)
        weight = cv2.GaussianBlur(valid.astype(np.float32), (5, 5), 0)
        d[valid] = blurred[valid] / weight[valid]
    else:
        raise ModelError(f"blur must be 'gaussian' or 'bilateral', got {blur!r}")
    valid = d > EMPTY
    d[valid] = max_depth - d[valid]  # 8. invert back
    d[~valid] = 0
    return d


def global_fill(depth: np.ndarray) -> np.ndarray:
    """Every pixel <= 0.1 m takes the value of the nearest pixel > 0.1 m (Euclidean, via the
    distance transform's nearest-feature indices). An all-empty map stays all zero."""
    d = np.asarray(depth, dtype=np.float32)
    empty = ~(d > EMPTY)
    if empty.all() or not empty.any():
        return d.copy()
    _, (iy, ix) = ndimage.distance_transform_edt(empty, return_indices=True)
    return d[iy, ix]


def ip_basic_extend(partial: np.ndarray) -> np.ndarray:
    """The extension baseline of the evaluation table: IP-Basic (paper variant) + global fill.
    partial: (H, W) metres, 0 = none -> dense (H, W) float32 metres."""
    return global_fill(ip_basic(partial))


def p_scaled(depth: np.ndarray, partial: np.ndarray) -> np.ndarray:
    """A depth map rescaled by median(partial)/median(depth) over the measured pixels (scale mode
    P). With the teacher's depth this is the paper's MonoDepth2-P row."""
    return (depth * scale_factor("P", depth, None, partial)).astype(np.float32)
