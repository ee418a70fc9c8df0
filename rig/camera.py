"""The camera model: pinhole + distortion intrinsics (OpenCV model), projection, unprojection
and undistortion. Image files and folders of timestamped frames are `rig.frames`.

Pixel convention (OpenCV): pixel (u, v) = (column, row) has its centre at integer coordinates, so
the image spans [-0.5, width - 0.5] x [-0.5, height - 0.5] and a centred principal point is
((width - 1) / 2, (height - 1) / 2). Points are in the camera frame of `rig.geometry` (x right,
y down, z forward, metres).

Distortion follows OpenCV's `projectPoints` exactly: with x' = X/Z, y' = Y/Z, r^2 = x'^2 + y'^2,
    radial = (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)
    x'' = x' radial + 2 p1 x' y' + p2 (r^2 + 2 x'^2)
    y'' = y' radial + p1 (r^2 + 2 y'^2) + 2 p2 x' y'
    u = fx x'' + cx,  v = fy y'' + cy
with `dist = (k1, k2, p1, p2[, k3[, k4, k5, k6]])` (0, 4, 5 or 8 coefficients).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from rig.errors import CameraError

_DIST_LENGTHS = (0, 4, 5, 8)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera with OpenCV distortion. Sizes and focal lengths in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value <= 0:
                raise CameraError(f"intrinsics: {name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        for name in ("fx", "fy", "cx", "cy"):
            value = _finite_float(getattr(self, name), f"intrinsics: {name}")
            if name in ("fx", "fy") and value <= 0:
                raise CameraError(f"intrinsics: {name} must be positive, got {value}")
            object.__setattr__(self, name, value)
        try:
            dist = tuple(_finite_float(d, "intrinsics: dist coefficient") for d in self.dist)
        except TypeError as err:
            raise CameraError(f"intrinsics: dist must be a sequence, got {self.dist!r}") from err
        if len(dist) not in _DIST_LENGTHS:
            raise CameraError(
                f"intrinsics: expected 0, 4, 5 or 8 distortion coefficients "
                f"(k1, k2, p1, p2[, k3[, k4, k5, k6]]), got {len(dist)}"
            )
        object.__setattr__(self, "dist", dist)

    @property
    def K(self) -> np.ndarray:
        """The (3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_array(self) -> np.ndarray:
        """Distortion coefficients as OpenCV wants them: (n,) float64, empty for none."""
        return np.array(self.dist, dtype=np.float64)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height), the order OpenCV takes image sizes in."""
        return (self.width, self.height)

    @property
    def fov_deg(self) -> tuple[float, float]:
        """(horizontal, vertical) pinhole field of view in degrees, edge to edge of the image
        (distortion not included)."""
        h = math.atan((self.cx + 0.5) / self.fx) + math.atan((self.width - 0.5 - self.cx) / self.fx)
        v = math.atan((self.cy + 0.5) / self.fy) + math.atan(
            (self.height - 0.5 - self.cy) / self.fy
        )
        return (math.degrees(h), math.degrees(v))

    @classmethod
    def from_fov(
        cls, width: int, height: int, hfov_deg: float, vfov_deg: float, dist: Sequence[float] = ()
    ) -> Intrinsics:
        """A camera with the given edge-to-edge field of view and a centred principal point."""
        for name, fov in (("hfov_deg", hfov_deg), ("vfov_deg", vfov_deg)):
            if not (0.0 < fov < 180.0):
                raise CameraError(f"intrinsics: {name} must be in (0, 180), got {fov}")
        fx = width / (2.0 * math.tan(math.radians(hfov_deg) / 2.0))
        fy = height / (2.0 * math.tan(math.radians(vfov_deg) / 2.0))
        return cls(width, height, fx, fy, (width - 1) / 2.0, (height - 1) / 2.0, tuple(dist))

    def scaled(self, factor: float) -> Intrinsics:
        """The intrinsics of this camera's images resized by `factor` (as `cv2.resize` does to
        size (round(width * factor), round(height * factor))).

        With pixel centres at integers, pixel edges scale: u' + 0.5 = s (u + 0.5), so
        cx' = s (cx + 0.5) - 0.5 (not s cx). The scale per axis is the realised size ratio.
        Distortion acts on normalised coordinates and does not change.
        """
        if not (np.isfinite(factor) and factor > 0):
            raise CameraError(f"intrinsics: scale factor must be positive, got {factor}")
        width, height = round(self.width * factor), round(self.height * factor)
        if width < 1 or height < 1:
            raise CameraError(f"intrinsics: scaling by {factor} leaves an empty image")
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            width,
            height,
            self.fx * sx,
            self.fy * sy,
            sx * (self.cx + 0.5) - 0.5,
            sy * (self.cy + 0.5) - 0.5,
            self.dist,
        )

    def to_dict(self) -> dict:
        """Plain types for YAML/JSON: width, height, fx, fy, cx, cy, dist (list)."""
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "dist": list(self.dist),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Intrinsics:
        """Inverse of `to_dict`; unknown or missing keys are errors (`dist` may be left out)."""
        if not isinstance(d, dict):
            raise CameraError(f"intrinsics: expected a mapping, got {type(d).__name__}")
        required = {"width", "height", "fx", "fy", "cx", "cy"}
        missing, unknown = required - d.keys(), d.keys() - required - {"dist"}
        if missing or unknown:
            raise CameraError(
                f"intrinsics: missing keys {sorted(missing)}, unknown keys {sorted(unknown)}"
            )
        return cls(**{k: d[k] for k in required}, dist=tuple(d.get("dist") or ()))

    @functools.cached_property
    def max_normalized_radius(self) -> float:
        """Largest normalised radius r = |(X/Z, Y/Z)| up to which the radial distortion keeps
        mapping r to a growing distorted radius (inf without distortion).

        Beyond it the polynomial model folds back and would place points far outside the field of
        view inside the image; `project` refuses them. The search covers 4x the radius of the
        image corners, so points beyond that are refused too (they are outside the image).
        """
        if not any(self.dist[:2] + self.dist[4:]):
            return math.inf
        corners = np.array([[-0.5, -0.5], [self.width - 0.5, self.height - 0.5]])
        rc = np.abs((corners - [self.cx, self.cy]) / [self.fx, self.fy]).max(axis=0)
        r = np.linspace(0.0, 4.0 * max(float(np.hypot(*rc)), 0.25), 8193)
        rd = r * _radial(self.dist_array, r * r)
        # Not increasing (or NaN/inf where a rational denominator crosses zero) ends the domain.
        bad = np.flatnonzero(~(np.diff(rd) > 0))
        return float(r[bad[0]] if bad.size else r[-1])


def _finite_float(value, what: str) -> float:
    try:
        f = float(value)
    except (TypeError, ValueError) as err:
        raise CameraError(f"{what} must be a number, got {value!r}") from err
    if not math.isfinite(f):
        raise CameraError(f"{what} must be finite, got {f}")
    return f


def _radial(dist: np.ndarray, r2: np.ndarray) -> np.ndarray:
    k = np.zeros(8)
    k[: dist.size] = dist
    k1, k2, _, _, k3, k4, k5, k6 = k
    num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
    return num / den


class Projection(NamedTuple):
    """Result of `project`: pixel coordinates (N, 2) (NaN where the point does not project),
    depth z (N,) metres along the optical axis, and in_front (N,) bool (z > 0). Float32 for
    float32 points, float64 otherwise."""

    uv: np.ndarray
    z: np.ndarray
    in_front: np.ndarray


def _as_float(a: np.ndarray) -> np.ndarray:
    """float32 stays float32 (large clouds); anything else becomes float64."""
    a = np.asarray(a)
    return a.astype(np.float32 if a.dtype == np.float32 else np.float64, copy=False)


def _series(r2: np.ndarray, coeffs: tuple[np.floating, ...]) -> np.ndarray | np.floating:
    """1 + r2 (c0 + r2 (c1 + r2 c2)), evaluated as written (Horner) but with the products by a
    zero coefficient left out: for finite r2 they add exactly 0, so the result is the same bit
    for bit (the common 5-coefficient model has no rational part, and often no k3)."""
    acc: np.ndarray | np.floating = coeffs[-1]
    for c in (*coeffs[-2::-1], r2.dtype.type(1.0)):
        acc = c + r2 * acc if isinstance(acc, np.ndarray) or acc != 0 else c
    return acc


def _distort(
    intrinsics: Intrinsics, x: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OpenCV's distortion of normalised coordinates x, y (N,), in their dtype, and whether each
    lies within the model's valid radius (`Intrinsics.max_normalized_radius`)."""
    f = x.dtype.type
    dist = (*intrinsics.dist, *(0.0,) * (8 - len(intrinsics.dist)))
    k1, k2, p1, p2, k3, k4, k5, k6 = (f(d) for d in dist)
    r_max = intrinsics.max_normalized_radius
    r2 = x * x + y * y
    inside = r2 <= (f(np.finfo(f).max) if math.isinf(r_max) else f(r_max * r_max))
    radial = _series(r2, (k1, k2, k3))
    den = _series(r2, (k4, k5, k6))
    if isinstance(den, np.ndarray):
        radial = radial / den
    xd = x * radial if isinstance(radial, np.ndarray) else x.copy()
    yd = y * radial if isinstance(radial, np.ndarray) else y.copy()
    # Terms with a zero coefficient add (signed) zeros only: left out, the same result.
    if p1 or p2:
        two_xy = f(2.0) * x * y
        if p1:
            xd += p1 * two_xy
            yd += p1 * (r2 + f(2.0) * y * y)
        if p2:
            xd += p2 * (r2 + f(2.0) * x * x)
            yd += p2 * two_xy
    return xd, yd, inside


def distort_normalized(intrinsics: Intrinsics, xy: np.ndarray) -> np.ndarray:
    """Apply the distortion to normalised coordinates (N, 2) (x' = X/Z, y' = Y/Z) -> (N, 2),
    float32 for float32 input, float64 otherwise."""
    xy = _as_float(xy)
    xd, yd, _ = _distort(intrinsics, xy[:, 0], xy[:, 1])
    return np.stack([xd, yd], axis=1)


def pixel_coordinates(
    intrinsics: Intrinsics,
    points_cam: np.ndarray,
    *,
    z_min: float | None = None,
    z_max: float = math.inf,
    shift: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The projection itself, column by column: pixel coordinates u + shift, v + shift (N,)
    and depth z (N,) (a contiguous copy) of points (N, 3) in the camera frame, metres.

    Float32 points are projected in float32 (clouds of tens of millions of points), anything
    else in float64. u is non-finite for a point that does not project: z outside
    [z_min, z_max] (z_min None: z > 0), or beyond `intrinsics.max_normalized_radius` (v may
    then be finite). `shift` is added to the principal point (a z-buffer shifts by 1.5 so that
    truncating finds the pixel, `floor(u + 0.5) + 1`, without a branch for negative u).
    """
    pts = _as_float(points_cam)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise CameraError(f"project: expected points (N, 3), got shape {pts.shape}")
    f = pts.dtype.type
    z = pts[:, 2].copy()  # contiguous: comparisons on a strided column are many times slower
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = f(1.0) / z
        ok = z > 0 if z_min is None else z >= f(z_min)
        ok &= z <= f(z_max)
        inv /= ok  # x / 1 = x exactly; x / 0 = inf (or NaN) marks the point invalid
        u = pts[:, 0] * inv
        v = pts[:, 1] * inv
        if any(intrinsics.dist):
            u, v, inside = _distort(intrinsics, u, v)
            u /= inside
        u *= f(intrinsics.fx)
        u += f(intrinsics.cx) + f(shift)
        v *= f(intrinsics.fy)
        v += f(intrinsics.cy) + f(shift)
    return u, v, z


def project(intrinsics: Intrinsics, points_cam: np.ndarray) -> Projection:
    """Project points (N, 3) in the camera frame (metres) to pixels with the distortion model
    (`pixel_coordinates`; float32 points in float32, others in float64).

    `uv` is NaN for points that do not project: behind or on the camera plane (z <= 0), or
    beyond `intrinsics.max_normalized_radius` where the distortion polynomial folds back.
    Points in front but outside the image keep their (out-of-range) coordinates.
    """
    u, v, z = pixel_coordinates(intrinsics, points_cam)
    uv = np.stack([u, v], axis=1)
    uv[~np.isfinite(u)] = np.nan
    return Projection(uv, z, z > 0)


def unproject_pixels(intrinsics: Intrinsics, uv: np.ndarray) -> np.ndarray:
    """Undistorted normalised coordinates (N, 2) (x = X/Z, y = Y/Z) of pixels (N, 2).

    Inverts the distortion iteratively (OpenCV's `undistortPoints`, run to convergence rather
    than its default 5 iterations); exact for points inside `max_normalized_radius`.
    """
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise CameraError(f"unproject_pixels: expected pixels (N, 2), got shape {uv.shape}")
    if uv.shape[0] == 0:
        return np.zeros((0, 2))
    if not intrinsics.dist:
        return (uv - [intrinsics.cx, intrinsics.cy]) / [intrinsics.fx, intrinsics.fy]
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    out = cv2.undistortPoints(
        uv.reshape(-1, 1, 2), intrinsics.K, intrinsics.dist_array, criteria=criteria
    )
    return out.reshape(-1, 2)


def pixel_rays(intrinsics: Intrinsics, *, unit: bool = False) -> np.ndarray:
    """Rays (H, W, 3) float64 in the camera frame through every pixel centre (distortion
    removed). With `unit=False` each ray has z = 1, so `depth * ray` is the 3D point of a pixel
    whose z-depth is `depth`; with `unit=True` rays have norm 1 (for range images / ray casts)."""
    v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width]
    uv = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    xy = unproject_pixels(intrinsics, uv)
    rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    if unit:
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return rays.reshape(intrinsics.height, intrinsics.width, 3)


def undistorted_intrinsics(intrinsics: Intrinsics, alpha: float | None = None) -> Intrinsics:
    """The pinhole intrinsics of the undistorted image (same size, no distortion).

    `alpha=None` keeps K (the usual choice: same scale and centre). A number in [0, 1] uses
    OpenCV's optimal new camera matrix instead: 0 keeps only valid pixels (zoom in), 1 keeps every
    source pixel (black borders).
    """
    if alpha is None or not intrinsics.dist:
        return Intrinsics(
            *intrinsics.size, intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
        )
    if not (0.0 <= alpha <= 1.0):
        raise CameraError(f"undistorted_intrinsics: alpha must be in [0, 1], got {alpha}")
    K, _ = cv2.getOptimalNewCameraMatrix(
        intrinsics.K, intrinsics.dist_array, intrinsics.size, alpha, intrinsics.size
    )
    return Intrinsics(*intrinsics.size, K[0, 0], K[1, 1], K[0, 2], K[1, 2])


@functools.lru_cache(maxsize=8)
def _undistort_maps(src: Intrinsics, dst: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    map_x, map_y = cv2.initUndistortRectifyMap(
        src.K, src.dist_array, None, dst.K, dst.size, cv2.CV_32FC1
    )
    return map_x, map_y


def undistort_image(
    image: np.ndarray,
    intrinsics: Intrinsics,
    new_intrinsics: Intrinsics | None = None,
    interpolation: int = cv2.INTER_LINEAR,
) -> np.ndarray:
    """Resample a distorted image (H, W[, C]) into the pinhole camera `new_intrinsics`
    (default `undistorted_intrinsics(intrinsics)`). Pixels with no source are 0. The remap
    tables are cached per (intrinsics, new_intrinsics) pair."""
    if image.shape[:2] != (intrinsics.height, intrinsics.width):
        raise CameraError(
            f"undistort_image: image is {image.shape[1]}x{image.shape[0]}, "
            f"intrinsics are for {intrinsics.width}x{intrinsics.height}"
        )
    dst = new_intrinsics or undistorted_intrinsics(intrinsics)
    if dst.dist:
        raise CameraError("undistort_image: the target intrinsics must have no distortion")
    map_x, map_y = _undistort_maps(intrinsics, dst)
    return cv2.remap(image, map_x, map_y, interpolation, borderMode=cv2.BORDER_CONSTANT)
