"""QA pictures of a calibration, drawn with OpenCV: the TLS scan projected over a camera image
(colour by depth) and the histogram of the MEMS-to-TLS residuals. Images are (H, W, 3) uint8
RGB; `write_png` writes atomically."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from dataset.render.zbuffer import zbuffer
from rig.camera import Intrinsics
from rig.files import OutputFile
from rig.geometry import transform_points


def _turbo() -> np.ndarray:
    """(256, 3) uint8 RGB: OpenCV's turbo colour map."""
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)
    return lut[:, 0, ::-1]


NEAR_M = 0.1  # nearer points are not drawn (nor used to judge what the camera sees)


def inverse_depth_image(
    intrinsics: Intrinsics, points_cam: np.ndarray, radius: int = 1
) -> np.ndarray:
    """(H, W) float32 inverse depth (1/m, 0 = nothing) of points (camera frame, metres, at
    least `NEAR_M` away): the nearest point per pixel (the z-buffer, in float64), each point
    grown to a (2 radius + 1) square by a grey dilation (which keeps the nearest, i.e. the
    largest inverse depth)."""
    depth = zbuffer(intrinsics, np.asarray(points_cam, np.float64), z_min=NEAR_M, z_max=np.inf)
    inv = np.divide(1.0, depth, out=np.zeros_like(depth), where=depth > 0).astype(np.float32)
    if radius > 0:
        inv = cv2.dilate(inv, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8))
    return inv


def overlay(image: np.ndarray, intrinsics: Intrinsics, T_cam_tls: np.ndarray, tls_points: np.ndarray,
            *, radius: int = 1, alpha: float = 0.45, edge_step: float = 0.08) -> np.ndarray:  # fmt: skip
    """The TLS points (tls frame, metres) projected into `image` with `T_cam_tls` (4, 4),
    coloured by inverse depth (near red, far blue; blended with weight `alpha` so the image
    shows through), the nearest point winning each pixel, and the scan's depth edges (a jump
    of more than `edge_step` in relative inverse depth to a neighbour) drawn in white: on a
    good calibration they lie on the image's object outlines. `image` is (H, W, 3) RGB or
    (H, W) grey, uint8 or uint16."""
    base = _rgb8(image)
    inv = inverse_depth_image(intrinsics, transform_points(T_cam_tls, tls_points), radius)
    hit = inv > 0
    out = base.copy()
    if hit.any():
        lo, hi = np.percentile(inv[hit], [1, 99])
        level = np.clip((inv[hit] - lo) / max(hi - lo, 1e-9), 0, 1)
        colours = _turbo()[np.round(level * 255).astype(np.uint8)]
        out[hit] = np.round(alpha * colours + (1 - alpha) * base[hit]).astype(np.uint8)
        out[depth_edges(inv, edge_step)] = 255
    return out


def depth_edges(inv: np.ndarray, step: float) -> np.ndarray:
    """(H, W) bool: pixels of `inv` (inverse depth, 0 = nothing) whose right or lower
    neighbour, both valid, differs by more than `step` relative to the larger of the two:
    the near side of each depth discontinuity (a scale-free test, so far facades and near
    cars are judged alike)."""
    edges = np.zeros(inv.shape, bool)
    for a, b, ea, eb in (
        (inv[:, :-1], inv[:, 1:], edges[:, :-1], edges[:, 1:]),
        (inv[:-1], inv[1:], edges[:-1], edges[1:]),
    ):
        both = (a > 0) & (b > 0)
        jump = both & (np.abs(a - b) > step * np.maximum(a, b))
        ea |= jump & (a > b)  # mark the nearer pixel (larger inverse depth)
        eb |= jump & (b >= a)
    return edges


def _rgb8(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    return np.ascontiguousarray(img.astype(np.uint8))


def caption(image: np.ndarray, lines: list[str]) -> np.ndarray:
    """A dark band with text lines above the image (so small images stay readable)."""
    w = image.shape[1]
    scale = max(0.35, min(1.0, w / 900))
    line_h = int(22 * scale) + 4
    band = np.full((line_h * len(lines) + 6, w, 3), 24, np.uint8)
    for i, text in enumerate(lines):
        cv2.putText(band, text, (4, line_h * (i + 1)), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    (235, 235, 235), 1, cv2.LINE_AA)  # fmt: skip
    return np.vstack([band, image])


def residual_histogram(residuals_m: np.ndarray, *, title: str, range_m: float = 0.15,
                       bins: int = 60, size: tuple[int, int] = (640, 400)) -> np.ndarray:  # fmt: skip
    """Histogram of signed point-to-plane residuals (metres) as an RGB image, with mean, std and
    the fraction outside +-range_m written on it."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 60, 20, 50, 50
    r = np.asarray(residuals_m, dtype=np.float64)
    counts, _ = np.histogram(np.clip(r, -range_m, range_m), bins=bins, range=(-range_m, range_m))
    peak = max(int(counts.max()), 1) if len(counts) else 1
    pw, ph = w - left - right, h - top - bottom
    for i, c in enumerate(counts.tolist()):
        x0 = left + int(i * pw / bins)
        x1 = left + int((i + 1) * pw / bins) - 1
        y0 = top + ph - int(c / peak * ph)
        cv2.rectangle(img, (x0, y0), (x1, top + ph), (70, 110, 200), -1)
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)
    for tick in np.linspace(-range_m, range_m, 7):
        x = left + int((tick + range_m) / (2 * range_m) * pw)
        cv2.line(img, (x, top + ph), (x, top + ph + 5), (0, 0, 0), 1)
        cv2.putText(img, f"{tick * 100:+.0f}", (x - 14, top + ph + 20), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (0, 0, 0), 1, cv2.LINE_AA)  # fmt: skip
    cv2.putText(img, "point-to-plane residual (cm)", (left + pw // 2 - 110, h - 8),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)  # fmt: skip
    stats = "no residuals"
    if len(r):
        outside = float(np.mean(np.abs(r) > range_m))
        stats = (f"n={len(r)}  mean={r.mean() * 1000:+.1f} mm  std={r.std() * 1000:.1f} mm  "
                 f"outside +-{range_m * 100:.0f} cm: {outside:.1%}")  # fmt: skip
    cv2.putText(img, title, (left, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(
        img, stats, (left, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (40, 40, 40), 1, cv2.LINE_AA
    )
    return img


def encode_png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]))  # RGB -> BGR
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise ValueError("PNG encoding failed")
    return data.tobytes()


def write_png(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write an RGB uint8 image as PNG atomically (temporary name, then rename)."""
    path = Path(path)
    with OutputFile(path) as out:
        out.file.write(encode_png(image))
    return path
