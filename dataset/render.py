"""Depth rendering: a fast z-buffer, occlusion removal, the partial depth of a camera frame
(MEMS points) and the ground truth of a station frame (the aligned TLS scan).

Every depth map here is (H, W) float32 z-depth in metres along the camera's optical axis, with
0 = no depth. Points are in the camera frame of `rig.geometry` (x right, y down, z forward);
pixels follow `rig.camera` (OpenCV: pixel centres at integer coordinates, so a point lands in the
pixel `floor(u + 0.5), floor(v + 0.5)`), and distortion is applied exactly as `rig.camera.project`
does (the same coefficients, evaluated here in float32 chunks because TLS scans hold tens of
millions of points).

Ground truth (`render_ground_truth`) is built in four steps:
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
Then `seen_through` drops depths whose camera ray crosses space the scanner never saw (an
unscanned surface, e.g. a car's flank facing only the camera, can hide what the scanner saw
behind it), `dynamic_mask` drops pixels where the live MEMS depth disagrees with the scan
(objects that moved), and, over the whole image (the Tele-15 covers only its centre),
`motion_masks` / `scanned_movers` drop what the station's still camera saw move: what moves
in the frame itself, and the scan points taken while something moved at their pixel (the scan
holds that object wherever its columns caught it). `score_ground_truth` gives the three
figures against a known truth.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from dataset.errors import DatasetError
from rig.camera import Intrinsics
from rig.geometry import as_transform, transform_points

MAX_RANGE_M = 2500.0  # the Riegl VZ-2000's reach: no KITTI-style 80 m clipping anywhere
DEFAULT_CHUNK = 1 << 18  # points per chunk: keeps the temporaries in cache (measured fastest)


class RenderError(DatasetError):
    """Inputs that cannot be rendered (bad shapes, non-finite parameters)."""


# --- projection and the z-buffer --------------------------------------------------------------


def _as_points(points: np.ndarray, what: str) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise RenderError(f"{what}: expected points (N, 3), got shape {points.shape}")
    return points.astype(np.float32, copy=False)


def _check_range(z_min: float, z_max: float) -> None:
    if not (math.isfinite(z_min) and math.isfinite(z_max) and 0.0 < z_min < z_max):
        raise RenderError(f"depth range must satisfy 0 < z_min < z_max, got [{z_min}, {z_max}]")


@dataclass(frozen=True)
class _Camera32:
    """The intrinsics as float32 scalars for the chunked projection."""

    width: int
    height: int
    fx: np.float32
    fy: np.float32
    cx: np.float32
    cy: np.float32
    dist: tuple[np.float32, ...]  # 8 coefficients (k1, k2, p1, p2, k3, k4, k5, k6), or ()
    r2_max: np.float32

    @classmethod
    def of(cls, intr: Intrinsics) -> _Camera32:
        f = np.float32
        dist = (
            tuple(f(d) for d in (*intr.dist, *(0.0,) * (8 - len(intr.dist))))
            if any(intr.dist)
            else ()
        )
        r_max = intr.max_normalized_radius
        r2_max = f(np.finfo(np.float32).max) if math.isinf(r_max) else f(r_max * r_max)
        return cls(intr.width, intr.height, f(intr.fx), f(intr.fy), f(intr.cx), f(intr.cy),
                   dist, r2_max)  # fmt: skip


def _series(r2: np.ndarray, coeffs) -> np.ndarray | np.float32:
    """1 + r2 (c0 + r2 (c1 + r2 (...))) in float32, evaluated as written (Horner) but with the
    products by zero left out: for finite r2 they add exactly 0, so the result is the same
    bit for bit (the common 5-coefficient model has no rational part, and often no k3)."""
    acc = coeffs[-1]
    for c in (*coeffs[-2::-1], np.float32(1.0)):
        acc = c + r2 * acc if isinstance(acc, np.ndarray) or acc != 0 else c
    return acc


def _distort(cam: _Camera32, xn: np.ndarray, yn: np.ndarray):
    """OpenCV's distortion of normalised coordinates (n,) float32 (as `rig.camera.project`),
    and whether each lies within the model's valid radius."""
    k1, k2, p1, p2, k3, k4, k5, k6 = cam.dist
    r2 = xn * xn + yn * yn
    inside = r2 <= cam.r2_max
    radial = _series(r2, (k1, k2, k3))
    den = _series(r2, (k4, k5, k6))
    if isinstance(den, np.ndarray):
        radial = radial / den
    xd = xn * radial if isinstance(radial, np.ndarray) else xn.copy()
    yd = yn * radial if isinstance(radial, np.ndarray) else yn.copy()
    # Terms with a zero coefficient add (signed) zeros only: left out, same pixels.
    two_xy = np.float32(2.0) * xn * yn if p1 or p2 else None
    if p1:
        xd += p1 * two_xy
        yd += p1 * (r2 + np.float32(2.0) * yn * yn)
    if p2:
        xd += p2 * (r2 + np.float32(2.0) * xn * xn)
        yd += p2 * two_xy
    return xd, yd, inside


def _shifted_uv(cam: _Camera32, p: np.ndarray, z_min: float, z_max: float):
    """Project a chunk (n, 3) float32: (u + 1.5, v + 1.5, z), float32 pixel coordinates
    shifted by 1.5 and the depths (contiguous). A point outside [z_min, z_max] or outside the
    distortion model's valid radius gets a non-finite u (its pixel comes out invalid).

    Operations and their order are those of `rig.camera.project` in float32; z is copied out
    once (comparisons on strided columns are many times slower than on contiguous ones)."""
    z = np.ascontiguousarray(p[:, 2])
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = np.float32(1.0) / z
        ok = z >= np.float32(z_min)
        ok &= z <= np.float32(z_max)
        inv /= ok  # x / 1 = x exactly; 1 / 0 = inf (or NaN) marks the point invalid
        xn = p[:, 0] * inv
        yn = p[:, 1] * inv
        if cam.dist:
            xn, yn, inside = _distort(cam, xn, yn)
            xn /= inside
        xn *= cam.fx
        xn += cam.cx + np.float32(1.5)
        yn *= cam.fy
        yn += cam.cy + np.float32(1.5)
    return xn, yn, z


def _columns_rows(cam: _Camera32, u1: np.ndarray, v1: np.ndarray):
    """Pixel column and row (n,) int32 `floor(u + 0.5)`, `floor(v + 0.5)` of shifted
    coordinates, with `width` (column) or `height` (row) for points outside the image.

    floor(u + 0.5) is the truncation of u + 1.5 minus 1 wherever u + 1.5 >= 0; below that (and
    for NaN, inf and values past int32, which the cast turns into INT_MIN, or INT_MAX on some
    CPUs) the result is negative or huge, i.e. out of range as an unsigned number, and the
    unsigned minimum folds every out-of-range value onto the spare index. No branches."""
    with np.errstate(invalid="ignore"):
        ui = u1.astype(np.int32)
        vi = v1.astype(np.int32)
    ui -= 1
    vi -= 1
    uu, vv = ui.view(np.uint32), vi.view(np.uint32)
    np.minimum(uu, cam.width, out=uu)
    np.minimum(vv, cam.height, out=vv)
    return ui, vi


def zbuffer(
    intrinsics: Intrinsics,
    points_cam: np.ndarray,
    *,
    z_min: float = 0.1,
    z_max: float = MAX_RANGE_M,
    chunk: int = DEFAULT_CHUNK,
) -> np.ndarray:
    """Nearest-wins depth image of points.

    points_cam: (N, 3) metres, camera frame (float32 is used as is; other dtypes are converted).
    Returns (H, W) float32 z-depth, metres, 0 where no point lands. Points outside
    [z_min, z_max] or outside the image are ignored. Vectorised: per chunk one projection and one
    `np.minimum.at` into a flat buffer with a spare row and column, where the points outside go
    (no compaction or select pass, which costs more than the scatter on random masks).
    """
    _check_range(z_min, z_max)
    pts = _as_points(points_cam, "zbuffer")
    cam = _Camera32.of(intrinsics)
    # One spare column and one spare row take the points outside the image: no select.
    w1, h1 = cam.width + 1, cam.height + 1
    buf = np.full(w1 * h1, np.inf, dtype=np.float32)
    step = max(int(chunk), 1)
    for s in range(0, pts.shape[0], step):
        u1, v1, z = _shifted_uv(cam, pts[s : s + step], z_min, z_max)
        col, row = _columns_rows(cam, u1, v1)
        row *= w1
        row += col
        np.minimum.at(buf, row, z)
    depth = np.ascontiguousarray(buf.reshape(h1, w1)[: cam.height, : cam.width])
    depth[depth == np.inf] = 0.0
    return depth


@dataclass(frozen=True)
class PixelPoints:
    """The points of a cloud that land in the image.

    u, v: (M,) float32 pixel coordinates; z: (M,) float32 metres; pixel: (M,) int32 flat index
    (row * width + column); source: (M,) int64 index of each point in the input cloud.
    """

    u: np.ndarray
    v: np.ndarray
    z: np.ndarray
    pixel: np.ndarray
    source: np.ndarray


def project_to_pixels(
    intrinsics: Intrinsics,
    points_cam: np.ndarray,
    *,
    z_min: float = 0.1,
    z_max: float = MAX_RANGE_M,
    chunk: int = DEFAULT_CHUNK,
) -> PixelPoints:
    """Project points (N, 3) (metres, camera frame) and keep those inside the image and the
    depth range, with their pixel coordinates and flat pixel index."""
    _check_range(z_min, z_max)
    pts = _as_points(points_cam, "project_to_pixels")
    cam = _Camera32.of(intrinsics)
    parts = []
    step = max(int(chunk), 1)
    for s in range(0, pts.shape[0], step):
        u, v, z = _shifted_uv(cam, pts[s : s + step], z_min, z_max)
        col, row = _columns_rows(cam, u, v)
        inside = col != cam.width
        inside &= row != cam.height
        keep = np.flatnonzero(inside)
        shift = np.float32(1.5)
        row, col = row[keep], col[keep]
        row *= cam.width
        row += col
        parts.append((u[keep] - shift, v[keep] - shift, z[keep], row, keep + s))
    if not parts:
        e32, e64 = np.zeros(0, np.float32), np.zeros(0, np.int64)
        return PixelPoints(e32, e32, e32, np.zeros(0, np.int32), e64)
    u, v, z, pixel, source = (np.concatenate(c) for c in zip(*parts))
    return PixelPoints(u, v, z, pixel, source.astype(np.int64))


def _min_image(pixel: np.ndarray, z: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Per-pixel minimum of z (inf where no point), (H, W) float32."""
    buf = np.full(shape[0] * shape[1], np.inf, dtype=np.float32)
    np.minimum.at(buf, pixel, z)
    return buf.reshape(shape)


# --- occlusion removal and partial depth ------------------------------------------------------


def remove_occluded(
    depth: np.ndarray, *, kernel: int = 5, rel_threshold: float = 0.1
) -> np.ndarray:
    """Drop depths that lie behind a nearer depth in their k x k neighbourhood.

    depth: (H, W) float32 metres, 0 = empty. A pixel is kept when its depth is at most
    (1 + rel_threshold) times the smallest depth within the kernel x kernel window around it:
    far points that leak between near ones (parallax between the LiDAR and the camera) fail the
    test. Returns a new (H, W) float32 map.
    """
    if kernel < 1 or kernel % 2 == 0:
        raise RenderError(f"remove_occluded: kernel must be a positive odd size, got {kernel}")
    if not rel_threshold >= 0:
        raise RenderError(f"remove_occluded: rel_threshold must be >= 0, got {rel_threshold}")
    d = np.asarray(depth, dtype=np.float32)
    filled = np.where(d > 0, d, np.inf).astype(np.float32)
    local_min = ndimage.minimum_filter(filled, size=kernel, mode="constant", cval=np.inf)
    keep = (d > 0) & (d <= local_min * np.float32(1.0 + rel_threshold))
    return np.where(keep, d, np.float32(0.0)).astype(np.float32)


def render_partial_depth(
    intrinsics: Intrinsics,
    points_lidar: np.ndarray,
    T_cam_lidar: np.ndarray,
    *,
    z_min: float = 0.5,
    z_max: float = MAX_RANGE_M,
    visibility_kernel: int = 5,
    visibility_threshold: float = 0.1,
) -> np.ndarray:
    """The model's input depth: LiDAR points projected into the camera, z-buffered, with the
    points the camera cannot see removed (`remove_occluded`).

    points_lidar: (N, 3) metres, LiDAR frame (the MEMS points of the window associated with the
    frame). T_cam_lidar: (4, 4). Returns (H, W) float32 metres, 0 = no point.
    """
    T = as_transform(T_cam_lidar, "T_cam_lidar")
    pts = transform_points(T, _as_points(points_lidar, "render_partial_depth"))
    depth = zbuffer(intrinsics, pts, z_min=z_min, z_max=z_max)
    if visibility_kernel <= 1:
        return depth
    return remove_occluded(depth, kernel=visibility_kernel, rel_threshold=visibility_threshold)


# --- ground truth from the TLS -----------------------------------------------------------------


def estimate_angular_step(points_tls: np.ndarray, *, cell_deg: float = 0.5) -> float:
    """Mean angular spacing (radians) between the points of a scan, seen from its origin.

    points_tls: (N, 3) metres in the scanner frame (origin = the scanner). The occupied solid
    angle is measured on an azimuth x elevation grid of `cell_deg` cells; the spacing is
    sqrt(solid angle / N) (exact for a uniform grid of directions).
    """
    p = np.asarray(points_tls, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2:
        raise RenderError(f"estimate_angular_step: expected >= 2 points (N, 3), got {p.shape}")
    rng = np.linalg.norm(p, axis=1)
    p = p[rng > 0]
    az = np.arctan2(p[:, 1], p[:, 0])
    el = np.arcsin(np.clip(p[:, 2] / np.linalg.norm(p, axis=1), -1.0, 1.0))
    cell = math.radians(cell_deg)
    n_az, n_el = math.ceil(2 * math.pi / cell), math.ceil(math.pi / cell)
    ia = np.minimum(((az + math.pi) / cell).astype(np.int64), n_az - 1)
    ie = np.minimum(((el + math.pi / 2) / cell).astype(np.int64), n_el - 1)
    occupied = np.unique(ie * n_az + ia)
    lo = occupied // n_az * cell - math.pi / 2
    solid = cell * (np.sin(np.minimum(lo + cell, math.pi / 2)) - np.sin(lo))
    return float(math.sqrt(solid.sum() / p.shape[0]))


def tls_point_spacing(points_tls: np.ndarray, angular_step_rad: float) -> np.ndarray:
    """Spacing (N,) float32, metres, of each TLS point: its range times the angular step."""
    if not (math.isfinite(angular_step_rad) and angular_step_rad > 0):
        raise RenderError(f"angular step must be positive, got {angular_step_rad}")
    p = np.asarray(points_tls)
    return (np.linalg.norm(p, axis=1) * angular_step_rad).astype(np.float32)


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
        img = _min_image(pp.pixel[sel], pp.z[sel], shape)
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
    return _unproject(intrinsics, np.column_stack([cols, rows]).astype(np.float64))


def render_ground_truth(
    intrinsics: Intrinsics,
    points_cam: np.ndarray,
    spacing_m: np.ndarray | float,
    *,
    splat_scale: float = 1.0,
    max_splat_px: int = 8,
    occlusion_threshold: float = 0.05,
    oblique_plane_m: float = 1.0,
    fit_windows: tuple[int, ...] = (1, 2, 3, 4, 5, 6),
    fit_min_points: int = 5,
    fit_max_residual: float = 0.003,
    fit_noise_m: float = 0.01,
    fit_min_spread_px: float = 0.25,
    fit_max_offset: float = 1.0,
    fit_min_fill: float = 0.0,
    z_min: float = 0.5,
    z_max: float = MAX_RANGE_M,
) -> GroundTruthRender:
    """Dense ground-truth depth of a camera frame from a dense static scan (see the module text).

    points_cam: (N, 3) metres, camera frame (`T_cam_lidar @ T_lidar_tls @ p_tls`).
    spacing_m: the points' spacing on their surface, metres: a scalar or (N,) (see
        `tls_point_spacing`). Splats have half-width round(splat_scale * f * s / z - 0.5) pixels,
        at most `max_splat_px`.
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
    A fit is also refused when its inverse-depth gradient is steeper than any plane at
    `oblique_plane_m` or more from the camera can produce (1 / (f * d) per pixel for a plane at
    distance d): a window across a depth edge with points on two lines fits a steep ramp.
    Returns a GroundTruthRender; depth is (H, W) float32 metres with 0 = invalid.
    """
    _check_range(z_min, z_max)
    if not (splat_scale > 0 and occlusion_threshold >= 0 and max_splat_px >= 0):
        raise RenderError(
            "render_ground_truth: splat_scale must be > 0, occlusion_threshold >= 0 and "
            f"max_splat_px >= 0, got {splat_scale}, {occlusion_threshold}, {max_splat_px}"
        )
    pts = _as_points(points_cam, "render_ground_truth")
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
    focal = np.float32(0.5 * (intrinsics.fx + intrinsics.fy) * splat_scale)
    radius_px = focal * s / pp.z
    radius = np.clip(np.ceil(radius_px - np.float32(0.5)), 0, max_splat_px).astype(np.int32)

    splat, splat_radius = _splat_depth(pp, radius, shape, int(max_splat_px))
    # The steepest inverse-depth slope of a plane at `oblique_plane_m` from the camera.
    slope = 1.0 / (0.5 * (intrinsics.fx + intrinsics.fy) * oblique_plane_m)
    splat_flat, radius_flat = splat.reshape(-1), splat_radius.reshape(-1)
    hidden = _behind(pp.z, splat_flat[pp.pixel], radius_flat[pp.pixel], occlusion_threshold, slope)
    visible = ~hidden
    # Inverse depth is affine in the *pinhole* image of a plane: fit in undistorted pixel
    # coordinates (u' = fx X/Z + cx), of the points and of the pixel centres.
    keep = np.flatnonzero(visible)
    src = pts[pp.source[keep]].astype(np.float64)
    pin_u = intrinsics.fx * src[:, 0] / src[:, 2] + intrinsics.cx
    pin_v = intrinsics.fy * src[:, 1] / src[:, 2] + intrinsics.cy
    centre_u, centre_v = _pinhole_centres(intrinsics)
    pad = max((int(h) for h in fit_windows), default=0)
    # Points expected per pixel around each point (1 / its spacing in the image, squared).
    spacing_px = radius_px[keep].astype(np.float64) / splat_scale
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
            filled = fit.n * fit.n >= fit_min_fill * area * sums[10]
        with np.errstate(divide="ignore", invalid="ignore"):
            z_fit = 1.0 / fit.q
        s_px = splat_flat[todo]
        behind = _behind(z_fit, s_px, radius_flat[todo], occlusion_threshold, slope)
        # Nothing nearer than the nearest splat can be seen there: no allowance in front.
        before = z_fit < s_px * (1.0 - occlusion_threshold)
        with np.errstate(invalid="ignore"):
            ok = (
                (fit.n >= fit_min_points)
                & filled
                & (fit.q > 0)
                & (fit.min_var >= fit_min_spread_px * fit_min_spread_px)
                & (fit.offset2 <= fit_max_offset * fit_max_offset)
                & (fit.grad <= slope)
                & ((fit.rel_rms <= fit_max_residual) | (fit.rel_rms * z_fit <= fit_noise_m))
                & (z_fit >= z_min)
                & (z_fit <= z_max)
                & ~behind
                & ~before
            )
        depth[todo[ok]] = z_fit[ok]
        return todo[~ok]

    for half in fit_windows:
        if todo.size == 0:
            break
        todo = accept(_window_sums(table, pad, todo, shape[1], int(half)), todo, int(half))
    covered = np.isfinite(splat)
    splat_out = np.where(covered, splat, np.float32(0.0)).astype(np.float32)
    return GroundTruthRender(depth.reshape(shape), splat_out, int(pp.z.size), int(visible.sum()))


# --- what the scanner saw empty ---------------------------------------------------------------


@dataclass(frozen=True)
class ScanView:
    """A scan as its scanner saw it: the nearest range per (elevation, azimuth) cell.

    ranges: (n_el, n_az) float32 metres; inf where the scanner got no return (sky: empty space)
    and NaN in the rows outside the elevation band the scan covers (never looked at). Each cell
    holds the minimum over its 3 x 3 neighbourhood, so a direction counts as seen up to the
    nearest surface around it (conservative at silhouettes and between irregular beams).
    step: cell size, radians; el_min: elevation of the first row's lower edge, radians.
    """

    ranges: np.ndarray
    step: float
    el_min: float

    @classmethod
    def of(cls, points_tls: np.ndarray, step_rad: float) -> ScanView:
        """Bin a scan (N, 3) (metres, scanner frame, origin at the scanner) at `step_rad`."""
        p = np.asarray(points_tls, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
            raise RenderError(f"ScanView: expected points (N, 3), got shape {p.shape}")
        if not (math.isfinite(step_rad) and step_rad > 0):
            raise RenderError(f"ScanView: step must be positive, got {step_rad}")
        r, az, el = _spherical(p)
        n_az = max(1, math.ceil(2 * math.pi / step_rad))
        el_min, el_max = float(el.min()), float(el.max())
        n_el = max(1, math.ceil((el_max - el_min) / step_rad) + 1)
        ia = np.minimum(((az + math.pi) / step_rad).astype(np.int64), n_az - 1)
        ie = np.minimum(((el - el_min) / step_rad).astype(np.int64), n_el - 1)
        ranges = np.full(n_el * n_az, np.inf, dtype=np.float32)
        np.minimum.at(ranges, ie * n_az + ia, r.astype(np.float32))
        ranges = ranges.reshape(n_el, n_az)
        ranges = ndimage.minimum_filter(ranges, size=3, mode=("nearest", "wrap"))
        return cls(ranges, float(step_rad), el_min)

    def seen_empty(
        self, points_tls: np.ndarray, *, margin_rel: float = 0.02, margin_m: float = 0.1
    ) -> np.ndarray:
        """Whether points (M, 3) (scanner frame) lie in space the scanner saw empty: in front
        of the nearest surface in their direction (within the margins), or where it got no
        return. Points outside the scanned elevation band are not (unknown space)."""
        r, az, el = _spherical(np.asarray(points_tls))
        n_el, n_az = self.ranges.shape
        ia = np.clip(((az + math.pi) / self.step).astype(np.int64), 0, n_az - 1)
        ie_f = np.floor((el - self.el_min) / self.step)
        inside = (ie_f >= 0) & (ie_f < n_el)
        ie = np.clip(ie_f, 0, n_el - 1).astype(np.int64)
        wall = self.ranges[ie, ia]
        return inside & (r <= wall * np.float32(1.0 + margin_rel) + np.float32(margin_m))


def _spherical(p: np.ndarray):
    """(range, azimuth in (-pi, pi], elevation) of points (N, 3)."""
    r = np.linalg.norm(p, axis=1)
    az = np.arctan2(p[:, 1], p[:, 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        el = np.arcsin(np.clip(p[:, 2] / r, -1.0, 1.0))
    return r, az, np.nan_to_num(el)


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
    xy = _unproject(intrinsics, np.column_stack([cols, rows]).astype(np.float64))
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


def _unproject(intrinsics: Intrinsics, uv: np.ndarray) -> np.ndarray:
    from rig.camera import unproject_pixels

    return unproject_pixels(intrinsics, uv)


# --- moving objects ----------------------------------------------------------------------------


def _disk(radius: int) -> np.ndarray:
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
        conflict = ndimage.binary_dilation(conflict, structure=_disk(int(dilate_px)))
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
    out[p_out[flat.any(axis=0)[p_out]]] = True
    return out.reshape(h, w)


def invalidate(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """A copy of `depth` (H, W) with the pixels of `mask` set to 0 (invalid)."""
    out = np.array(depth, dtype=np.float32, copy=True)
    out[np.asarray(mask, dtype=bool)] = 0.0
    return out


# --- scoring against a known truth ------------------------------------------------------------


@dataclass(frozen=True)
class GroundTruthScore:
    """How a rendered ground truth compares with the true depth of the scene.

    mean_rel_error: mean |gt - truth| / truth over valid gt pixels that have a truth.
    leak_fraction: share of valid gt pixels off by more than `leak_rel` (relative), counting gt
        depth where the truth has none (sky) as off.
    coverage: share of the pixels with a true depth in (0, coverage_range_m] that have a valid gt.
    n_valid: valid gt pixels; n_seen: pixels with a true depth within the coverage range.
    """

    mean_rel_error: float
    leak_fraction: float
    coverage: float
    n_valid: int
    n_seen: int

    def passes(self, *, max_rel_error=0.005, max_leak_fraction=0.005, min_coverage=0.70) -> bool:
        """The targets of the ground truth (issue 5): < 0.5 %, <= 0.5 %, >= 70 %."""
        return (
            self.mean_rel_error < max_rel_error
            and self.leak_fraction <= max_leak_fraction
            and self.coverage >= min_coverage
        )


def score_ground_truth(
    gt: np.ndarray,
    truth: np.ndarray,
    *,
    leak_rel: float = 0.05,
    coverage_range_m: float = 300.0,
) -> GroundTruthScore:
    """The three figures of a ground truth against the true depth (both (H, W) metres, 0 =
    none): mean relative error, share of leaks (off by more than `leak_rel`), and coverage of the
    pixels the camera sees within `coverage_range_m`."""
    gt = np.asarray(gt, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    if gt.shape != truth.shape or gt.ndim != 2:
        raise RenderError(f"score_ground_truth: shapes differ: {gt.shape} vs {truth.shape}")
    valid = (gt > 0) & np.isfinite(gt)
    has_truth = (truth > 0) & np.isfinite(truth)
    both = valid & has_truth
    rel = np.abs(gt[both] - truth[both]) / truth[both]
    n_valid = int(valid.sum())
    leaks = int((rel > leak_rel).sum()) + int((valid & ~has_truth).sum())
    seen = has_truth & (truth <= coverage_range_m)
    n_seen = int(seen.sum())
    return GroundTruthScore(
        mean_rel_error=float(rel.mean()) if rel.size else 0.0,
        leak_fraction=leaks / n_valid if n_valid else 0.0,
        coverage=float((valid & seen).sum() / n_seen) if n_seen else 0.0,
        n_valid=n_valid,
        n_seen=n_seen,
    )
