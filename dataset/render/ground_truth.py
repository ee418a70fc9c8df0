"""The ground truth of a station frame from a dense static scan (the aligned TLS), in four steps:
1. splats: every point covers a square of half-width ~ f * s / z pixels (s its spacing on the
   surface, metres), z-tested, which closes the gaps between foreground points;
2. visibility: a point is kept only if it is not behind the nearest splat covering its pixel by
   more than `occlusion_threshold` (relative; oblique surfaces get an allowance);
3. a local fit: inverse depth is affine in the pinhole image of a plane, so each pixel's depth
   is a least-squares affine fit of 1/z over the visible points in a small window (in
   undistorted pixel coordinates), evaluated at the pixel centre: sub-pixel exact on slanted
   ground, and it fills the holes between points;
4. checks: a fit is kept only with enough well-spread points around the pixel (no
   extrapolation), a small residual and a plausible slope (windows straddling a depth edge are
   dropped), and agreement with the splat depth of its pixel.
`GroundTruthConfig` holds these steps' settings and those of the masks applied after them
(`dataset.render.masks`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage

from dataset.errors import RenderError
from dataset.render.zbuffer import (
    MAX_RANGE_M,
    PixelPoints,
    as_points,
    check_range,
    min_image,
    project_to_pixels,
)
from rig.camera import Intrinsics, unproject_pixels


class GroundTruthConfig(BaseModel):
    """Ground truth at the stations: the render (`render_ground_truth`; the scan's angular step
    sizes its splats) and the masks after it (`dataset.render.masks`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    tls_angular_step_deg: float | None = Field(default=None, gt=0)  # None: estimated from the scan
    splat_scale: float = Field(default=1.0, gt=0)
    max_splat_px: int = Field(default=8, ge=0)
    occlusion_threshold: float = Field(default=0.05, ge=0)
    oblique_plane_m: float = Field(default=1.0, gt=0)
    fit_windows: tuple[int, ...] = (1, 2, 3, 4, 5, 6)
    fit_min_points: int = Field(default=5, ge=3)
    fit_max_residual: float = Field(default=0.003, gt=0)
    fit_noise_m: float = Field(default=0.01, ge=0)
    fit_min_spread_px: float = Field(default=0.25, ge=0)
    fit_max_offset: float = Field(default=1.0, gt=0)
    fit_min_fill: float = Field(default=0.0, ge=0)  # 0.6 trades coverage for fewer gap leaks
    z_min_m: float = Field(default=0.5, gt=0)
    z_max_m: float = Field(default=MAX_RANGE_M, gt=0)
    seen_through: bool = True  # drop depths the scanner cannot vouch for (its shadows)
    seen_through_step: float = Field(default=1.1, gt=1)
    dynamic_rel_tolerance: float = Field(default=0.05, ge=0)  # MEMS vs TLS disagreement
    dynamic_abs_tolerance_m: float = Field(default=0.3, ge=0)
    dynamic_dilate_px: int = Field(default=6, ge=0)
    # Drop what the station's still camera saw move: in the frame itself, and the scan points
    # taken (LAS gps_time) while their pixel saw motion; without point times, any pixel
    # where something moved during the station's frames (see `dataset.render.masks`).
    motion_mask: bool = True
    motion_abs_threshold: float = Field(default=12.0, ge=0)  # 8-bit levels
    motion_rel_threshold: float = Field(default=0.08, ge=0)
    motion_dilate_px: int = Field(default=4, ge=0)


@dataclass(frozen=True)
class GroundTruthRender:
    """A rendered ground truth.

    depth: (H, W) float32 metres, 0 = invalid. splat: (H, W) float32 depth of the nearest splat
    covering each pixel, 0 where none (what occludes what). n_points: points inside the image;
    n_visible: those that passed the visibility test.
    """

    depth: np.ndarray
    splat: np.ndarray
    n_points: int
    n_visible: int


def _splat_depth(pp: PixelPoints, radius: np.ndarray, shape, max_radius: int):
    """Nearest depth (H, W) float32 of the square splats (half-width `radius` px) covering each
    pixel (inf where none), and the half-width (H, W) uint8 of that nearest splat."""
    order = np.argsort(radius.astype(np.uint8), kind="stable")  # a radix sort on small ints
    bounds = np.searchsorted(radius[order], np.arange(max_radius + 2))
    splat = np.full(shape, np.inf, dtype=np.float32)
    splat_radius = np.zeros(shape, dtype=np.uint8)
    for r in range(max_radius + 1):
        sel = order[bounds[r] : bounds[r + 1]]
        if sel.size == 0:
            continue
        img = min_image(pp.pixel[sel], pp.z[sel], shape)
        if r > 0:
            img = ndimage.minimum_filter(img, size=2 * r + 1, mode="constant", cval=np.inf)
        nearer = img < splat
        splat[nearer] = img[nearer]
        splat_radius[nearer] = r
    return splat, splat_radius


def _behind(z, splat, splat_radius, tau: float, slope: float) -> np.ndarray:
    """Whether depths z lie behind the splat depth of their pixel by more than both the
    relative tolerance `tau` and what a surface can recede over the splat's reach: an inverse
    depth slope of `slope` (1/m per pixel) times (half-width + 1) pixels. The second term keeps
    oblique surfaces (the ground towards the horizon recedes by more than `tau` per pixel)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        allowance = np.float32(slope) * (splat_radius.astype(np.float32) + np.float32(1.0))
        return (z > splat * np.float32(1.0 + tau)) & (1.0 / splat - 1.0 / z > allowance)


def _moments(pix, u, v, z, density, shape) -> np.ndarray:
    """Per-pixel sums (pixel index `pix`) of 1, u, v, uu, uv, vv, q, qu, qv, qq (q = 1/z) and of
    `density` (the points expected per pixel around each point), with u, v the points' pinhole
    (undistorted) pixel coordinates relative to the image centre (for conditioning):
    (11, H, W) float64."""
    u = u.astype(np.float64) - shape[1] / 2
    v = v.astype(np.float64) - shape[0] / 2
    q = 1.0 / z.astype(np.float64)
    n = shape[0] * shape[1]
    weights = (None, u, v, u * u, u * v, v * v, q, q * u, q * v, q * q, density)
    out = np.empty((len(weights), *shape), dtype=np.float64)
    for k, w in enumerate(weights):
        out[k] = np.bincount(pix, weights=w, minlength=n).reshape(shape)
    return out


def _integral(moments: np.ndarray, pad: int) -> np.ndarray:
    """Summed-area tables (K, H + 2 pad + 1, W + 2 pad + 1) of (K, H, W) images zero-padded by
    `pad` on every side, with a leading zero row and column."""
    k, h, w = moments.shape
    table = np.zeros((k, h + 2 * pad + 1, w + 2 * pad + 1), dtype=np.float64)
    inner = table[:, pad + 1 : pad + 1 + h, pad + 1 : pad + 1 + w]
    inner[...] = moments
    np.cumsum(table, axis=1, out=table)
    np.cumsum(table, axis=2, out=table)
    return table


def _window_sums(table: np.ndarray, pad: int, pixels: np.ndarray, width: int, half: int):
    """(K, M) sums over the (2 half + 1)^2 windows centred on the flat pixel indices (M,), from
    `_integral(..., pad)` tables (half <= pad; the zero padding clips windows at the border)."""
    rows, cols = np.divmod(pixels, width)
    w2 = table.shape[2]
    flat = table.reshape(table.shape[0], -1)
    lo_r, hi_r = (rows + pad - half) * w2, (rows + pad + half + 1) * w2
    lo_c, hi_c = cols + pad - half, cols + pad + half + 1
    take = lambda idx: np.take(flat, idx, axis=1)  # noqa: E731
    return take(hi_r + hi_c) - take(lo_r + hi_c) - take(hi_r + lo_c) + take(lo_r + lo_c)


@dataclass(frozen=True)
class _Fit:
    """Affine fits of q = 1/z at pixels: q at the pixel centre, its gradient's magnitude
    (1/m per pixel), relative rms residual, point count, smallest spread (px^2) and squared
    Mahalanobis offset of the centre (see `_affine_fit`)."""

    q: np.ndarray
    grad: np.ndarray
    rel_rms: np.ndarray
    n: np.ndarray
    min_var: np.ndarray
    offset2: np.ndarray


def _affine_fit(sums: np.ndarray, x: np.ndarray, y: np.ndarray, shape) -> _Fit:
    """Least-squares fit q = c0 + c1 du + c2 dv over each window (du, dv relative to the pixel
    centre) from its (10, M) moment sums, evaluated at the centre (c0).

    min_var is the smallest eigenvalue of the points' (du, dv) covariance: small when the points
    do not determine the slope (a single row). offset2 is the squared Mahalanobis distance of the
    pixel centre from the points' mean: large when the fit would extrapolate (every point on one
    side, e.g. a foreground edge whose splats overgrew the background by a pixel)."""
    n, su, sv, suu, suv, svv, sq, squ, sqv, sqq = sums[:10]
    x0 = x.astype(np.float64) - shape[1] / 2
    y0 = y.astype(np.float64) - shape[0] / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_n = 1.0 / n
        mu_abs, mv_abs, mq = su * inv_n, sv * inv_n, sq * inv_n
        mu, mv = mu_abs - x0, mv_abs - y0  # the points' mean relative to the pixel centre
        cuu = suu * inv_n - mu_abs * mu_abs
        cvv = svv * inv_n - mv_abs * mv_abs
        cuv = suv * inv_n - mu_abs * mv_abs
        cqu = squ * inv_n - mq * mu_abs
        cqv = sqv * inv_n - mq * mv_abs
        cqq = sqq * inv_n - mq * mq
        det = cuu * cvv - cuv * cuv
        c1 = (cqu * cvv - cqv * cuv) / det
        c2 = (cuu * cqv - cuv * cqu) / det
        c0 = mq - c1 * mu - c2 * mv
        resid = np.maximum(cqq - c1 * cqu - c2 * cqv, 0.0)
        rel_rms = np.sqrt(resid) / c0
        min_var = 0.5 * (cuu + cvv) - np.sqrt(0.25 * (cuu - cvv) ** 2 + cuv * cuv)
        offset2 = (mu * mu * cvv - 2.0 * mu * mv * cuv + mv * mv * cuu) / det
    return _Fit(c0, np.hypot(c1, c2), rel_rms, n, min_var, offset2)


@functools.lru_cache(maxsize=4)
def _pinhole_centres(intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted pixel coordinates (H * W,) of every pixel centre (read-only, cached)."""
    if not intrinsics.dist:
        rows, cols = np.divmod(np.arange(intrinsics.width * intrinsics.height), intrinsics.width)
        u, v = cols.astype(np.float64), rows.astype(np.float64)
    else:
        xy = _unproject_grid(intrinsics)
        u = xy[:, 0] * intrinsics.fx + intrinsics.cx
        v = xy[:, 1] * intrinsics.fy + intrinsics.cy
    u.setflags(write=False)
    v.setflags(write=False)
    return u, v


def _unproject_grid(intrinsics: Intrinsics) -> np.ndarray:
    rows, cols = np.divmod(np.arange(intrinsics.width * intrinsics.height), intrinsics.width)
    return unproject_pixels(intrinsics, np.column_stack([cols, rows]).astype(np.float64))


def render_ground_truth(
    intrinsics: Intrinsics,
    points_cam: np.ndarray,
    spacing_m: np.ndarray | float,
    cfg: GroundTruthConfig | None = None,
) -> GroundTruthRender:
    """Dense ground-truth depth of a camera frame from a dense static scan (see the module text).

    points_cam: (N, 3) metres, camera frame (`T_cam_lidar @ T_lidar_tls @ p_tls`), rendered in
        float32.
    spacing_m: the points' spacing on their surface, metres: a scalar or (N,) (see
        `dataset.render.scan.tls_point_spacing`). Splats have half-width
        round(splat_scale * f * s / z - 0.5) pixels, at most `max_splat_px`.
    cfg (`GroundTruthConfig`), the settings used here:
    occlusion_threshold / oblique_plane_m: a point behind the nearest splat of its pixel by
        more than this (relative) is hidden from the camera, unless the difference in inverse
        depth is within what a plane `oblique_plane_m` from the camera changes over the splat's
        reach (1 / (f * oblique_plane_m) per pixel): the ground seen towards the horizon.
    fit_windows: half-sizes of the fitting windows, tried in order for pixels not yet filled.
    fit_min_points / fit_max_residual / fit_noise_m: a fit needs that many points and a
        relative rms residual of 1/z at most `fit_max_residual` (or a depth rms at most
        `fit_noise_m`, the scanner's noise, which dominates at short range).
    fit_min_spread_px: the points must spread by this much (standard deviation, pixels) along
        every image direction for the slope to be determined.
    fit_max_offset: the pixel centre may lie at most this many standard deviations (Mahalanobis)
        from the points' mean: fits never extrapolate past a depth edge.
    fit_min_fill: a window must hold at least this share of the points its points' spacing
        promises (count >= fill * area / spacing^2): a window spanning a gap in the scan
        (two lines of points across a depth step fit a plane exactly) is refused.
    z_min_m / z_max_m: the depth range rendered.
    A fit is also refused when its inverse-depth gradient is steeper than any plane at
    `oblique_plane_m` or more from the camera can produce (1 / (f * d) per pixel for a plane at
    distance d): a window across a depth edge with points on two lines fits a steep ramp.
    Returns a GroundTruthRender; depth is (H, W) float32 metres with 0 = invalid.
    """
    cfg = cfg or GroundTruthConfig()
    z_min, z_max = cfg.z_min_m, cfg.z_max_m
    check_range(z_min, z_max)
    pts = as_points(points_cam, "render_ground_truth").astype(np.float32, copy=False)
    spacing = np.asarray(spacing_m, dtype=np.float32)
    if spacing.ndim not in (0, 1) or (spacing.ndim == 1 and spacing.shape[0] != pts.shape[0]):
        raise RenderError(
            f"render_ground_truth: spacing_m must be a scalar or ({pts.shape[0]},), "
            f"got shape {spacing.shape}"
        )
    shape = (intrinsics.height, intrinsics.width)
    pp = project_to_pixels(intrinsics, pts, z_min=z_min, z_max=z_max)
    if pp.z.size == 0:
        empty = np.zeros(shape, np.float32)
        return GroundTruthRender(empty, empty.copy(), 0, 0)
    s = spacing if spacing.ndim == 0 else spacing[pp.source]
    focal = np.float32(0.5 * (intrinsics.fx + intrinsics.fy) * cfg.splat_scale)
    radius_px = focal * s / pp.z
    radius = np.clip(np.ceil(radius_px - np.float32(0.5)), 0, cfg.max_splat_px).astype(np.int32)

    splat, splat_radius = _splat_depth(pp, radius, shape, int(cfg.max_splat_px))
    # The steepest inverse-depth slope of a plane at `cfg.oblique_plane_m` from the camera.
    slope = 1.0 / (0.5 * (intrinsics.fx + intrinsics.fy) * cfg.oblique_plane_m)
    splat_flat, radius_flat = splat.reshape(-1), splat_radius.reshape(-1)
    hidden = _behind(
        pp.z, splat_flat[pp.pixel], radius_flat[pp.pixel], cfg.occlusion_threshold, slope
    )
    visible = ~hidden
    # Inverse depth is affine in the *pinhole* image of a plane: fit in undistorted pixel
    # coordinates (u' = fx X/Z + cx), of the points and of the pixel centres.
    keep = np.flatnonzero(visible)
    src = pts[pp.source[keep]].astype(np.float64)
    pin_u = intrinsics.fx * src[:, 0] / src[:, 2] + intrinsics.cx
    pin_v = intrinsics.fy * src[:, 1] / src[:, 2] + intrinsics.cy
    centre_u, centre_v = _pinhole_centres(intrinsics)
    pad = max((int(h) for h in cfg.fit_windows), default=0)
    # Points expected per pixel around each point (1 / its spacing in the image, squared).
    spacing_px = radius_px[keep].astype(np.float64) / cfg.splat_scale
    density = 1.0 / np.maximum(spacing_px, 0.1) ** 2
    moments = _moments(pp.pixel[keep], pin_u, pin_v, pp.z[keep], density, shape)
    table = _integral(moments, pad)
    depth = np.zeros(shape[0] * shape[1], dtype=np.float32)
    todo = np.flatnonzero(np.isfinite(splat_flat))  # only pixels a splat covers get a depth

    def accept(sums: np.ndarray, todo: np.ndarray, half: int) -> np.ndarray:
        fit = _affine_fit(sums, centre_u[todo], centre_v[todo], shape)
        # A window as densely sampled as its points' spacing promises: a gap (two lines of
        # points across a depth step fit a plane exactly) leaves it short of points.
        rows, cols = np.divmod(todo, shape[1])
        area = (np.minimum(rows + half, shape[0] - 1) - np.maximum(rows - half, 0) + 1) * (
            np.minimum(cols + half, shape[1] - 1) - np.maximum(cols - half, 0) + 1
        )
        with np.errstate(divide="ignore", invalid="ignore"):
            filled = fit.n * fit.n >= cfg.fit_min_fill * area * sums[10]
        with np.errstate(divide="ignore", invalid="ignore"):
            z_fit = 1.0 / fit.q
        s_px = splat_flat[todo]
        behind = _behind(z_fit, s_px, radius_flat[todo], cfg.occlusion_threshold, slope)
        # Nothing nearer than the nearest splat can be seen there: no allowance in front.
        before = z_fit < s_px * (1.0 - cfg.occlusion_threshold)
        with np.errstate(invalid="ignore"):
            ok = (
                (fit.n >= cfg.fit_min_points)
                & filled
                & (fit.q > 0)
                & (fit.min_var >= cfg.fit_min_spread_px * cfg.fit_min_spread_px)
                & (fit.offset2 <= cfg.fit_max_offset * cfg.fit_max_offset)
                & (fit.grad <= slope)
                & ((fit.rel_rms <= cfg.fit_max_residual) | (fit.rel_rms * z_fit <= cfg.fit_noise_m))
                & (z_fit >= z_min)
                & (z_fit <= z_max)
                & ~behind
                & ~before
            )
        depth[todo[ok]] = z_fit[ok]
        return todo[~ok]

    for half in cfg.fit_windows:
        if todo.size == 0:
            break
        todo = accept(_window_sums(table, pad, todo, shape[1], int(half)), todo, int(half))
    covered = np.isfinite(splat)
    splat_out = np.where(covered, splat, np.float32(0.0)).astype(np.float32)
    return GroundTruthRender(depth.reshape(shape), splat_out, int(pp.z.size), int(visible.sum()))
