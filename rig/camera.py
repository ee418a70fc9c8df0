"""The camera: pinhole + distortion intrinsics (OpenCV model), projection, undistortion, and
folders of timestamped frames.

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

A frames folder holds one image per frame plus `timestamps.csv` (header `file,timestamp_ns`, one
row per image, strictly increasing integer nanosecond stamps on the camera clock). Images are
8/16-bit PNG (or TIFF), JPEG, or a Bayer mosaic (pattern RG/BG/GR/GB = the colours of the top-left
2x2 block read row by row: RG means R G / G B) stored as a single-channel 8/16-bit PNG or as a
headerless little-endian `.raw` file whose width, height and bit depth are given by the caller.
"""

from __future__ import annotations

import csv
import functools
import io
import math
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from rig.errors import CameraError
from rig.files import atomic_write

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
    """Result of `project`: pixel coordinates (N, 2) float64 (NaN where the point does not
    project), depth z (N,) float64 metres along the optical axis, and in_front (N,) bool (z > 0)."""

    uv: np.ndarray
    z: np.ndarray
    in_front: np.ndarray


def distort_normalized(intrinsics: Intrinsics, xy: np.ndarray) -> np.ndarray:
    """Apply the distortion to normalised coordinates (N, 2) (x' = X/Z, y' = Y/Z) -> (N, 2)."""
    x, y = xy[:, 0], xy[:, 1]
    d = np.zeros(8)
    d[: len(intrinsics.dist)] = intrinsics.dist
    p1, p2 = d[2], d[3]
    r2 = x * x + y * y
    radial = _radial(d, r2)
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def project(intrinsics: Intrinsics, points_cam: np.ndarray) -> Projection:
    """Project points (N, 3) in the camera frame (metres) to pixels with the distortion model.

    `uv` is NaN for points that do not project: behind or on the camera plane (z <= 0), or
    beyond `intrinsics.max_normalized_radius` where the distortion polynomial folds back.
    Points in front but outside the image keep their (out-of-range) coordinates.
    """
    pts = np.asarray(points_cam, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise CameraError(f"project: expected points (N, 3), got shape {pts.shape}")
    z = pts[:, 2].copy()
    in_front = z > 0
    safe_z = np.where(in_front, z, 1.0)
    xy = pts[:, :2] / safe_z[:, None]
    ok = in_front & (np.hypot(xy[:, 0], xy[:, 1]) <= intrinsics.max_normalized_radius)
    xy = distort_normalized(intrinsics, xy) if intrinsics.dist else xy
    uv = xy * [intrinsics.fx, intrinsics.fy] + [intrinsics.cx, intrinsics.cy]
    uv[~ok] = np.nan
    return Projection(uv, z, in_front)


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


# --- Bayer mosaics -----------------------------------------------------------------------------

# Top-left 2x2 block, row by row, for each pattern name (the sensor datasheet naming).
BAYER_LAYOUTS: dict[str, str] = {"RG": "RGGB", "BG": "BGGR", "GR": "GRBG", "GB": "GBRG"}
# OpenCV's two-letter Bayer names are shifted by one pixel (they name the second row's second and
# third pixels), so sensor RGGB is COLOR_BayerBG2RGB; the four-letter aliases are unambiguous.
# tests/rig/test_camera.py checks every entry on a synthetic mosaic.
_BAYER_TO_RGB: dict[str, int] = {
    "RG": cv2.COLOR_BayerRGGB2RGB,
    "BG": cv2.COLOR_BayerBGGR2RGB,
    "GR": cv2.COLOR_BayerGRBG2RGB,
    "GB": cv2.COLOR_BayerGBRG2RGB,
}
_CHANNEL = {"R": 0, "G": 1, "B": 2}


def bayer_pattern(name: str) -> str:
    """Normalise a pattern name ("RG" or "RGGB", any case) to the two-letter form."""
    key = str(name).upper()
    for short, layout in BAYER_LAYOUTS.items():
        if key in (short, layout):
            return short
    raise CameraError(f"unknown Bayer pattern {name!r}: expected one of RG, BG, GR, GB")


def mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """Sample an RGB image (H, W, 3) through a Bayer colour filter -> mosaic (H, W), same dtype."""
    layout = BAYER_LAYOUTS[bayer_pattern(pattern)]
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise CameraError(f"mosaic: expected an RGB image (H, W, 3), got shape {rgb.shape}")
    out = np.empty(rgb.shape[:2], dtype=rgb.dtype)
    for k, colour in enumerate(layout):
        i, j = divmod(k, 2)
        out[i::2, j::2] = rgb[i::2, j::2, _CHANNEL[colour]]
    return out


def demosaic(raw: np.ndarray, pattern: str) -> np.ndarray:
    """Demosaic a Bayer mosaic (H, W) uint8/uint16 -> RGB (H, W, 3), same dtype (OpenCV bilinear)."""
    code = _BAYER_TO_RGB[bayer_pattern(pattern)]
    if raw.ndim != 2 or raw.dtype not in (np.uint8, np.uint16):
        raise CameraError(
            f"demosaic: expected a single-channel uint8/uint16 mosaic, got {raw.dtype} {raw.shape}"
        )
    if raw.shape[0] < 2 or raw.shape[1] < 2:
        raise CameraError(f"demosaic: a mosaic needs at least 2x2 pixels, got {raw.shape}")
    return cv2.cvtColor(raw, code)


# --- frames on disk ----------------------------------------------------------------------------

TIMESTAMPS_FILE = "timestamps.csv"
_CSV_HEADER = ["file", "timestamp_ns"]
_ENCODED_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg")
_LOSSY_SUFFIXES = (".jpg", ".jpeg")


@dataclass(frozen=True)
class RawFormat:
    """Layout of headerless `.raw` frames: width x height pixels, row-major, one byte per pixel
    for `bits` = 8, else one little-endian uint16 per pixel holding `bits` significant bits
    (values are returned as stored, not rescaled). Packed 10/12-bit layouts are not supported."""

    width: int
    height: int
    bits: int = 16

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise CameraError(f"raw format: size must be positive, got {self.width}x{self.height}")
        if not (8 <= self.bits <= 16) or self.bits == 9:
            raise CameraError(f"raw format: bits must be 8 or 10..16, got {self.bits}")

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(np.uint8) if self.bits == 8 else np.dtype("<u2")

    @property
    def nbytes(self) -> int:
        return self.width * self.height * self.dtype.itemsize


def _as_raw_format(raw_shape) -> RawFormat | None:
    if raw_shape is None or isinstance(raw_shape, RawFormat):
        return raw_shape
    try:
        return RawFormat(*raw_shape)
    except TypeError as err:
        raise CameraError(
            f"raw_shape: expected (width, height[, bits]), got {raw_shape!r}"
        ) from err


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError as err:
        raise CameraError(f"frame image {path} is missing") from err
    except OSError as err:
        raise CameraError(f"frame image {path} cannot be read: {err}") from err


def _decode_raw(data: bytes, path: Path, fmt: RawFormat | None) -> np.ndarray:
    if fmt is None:
        raise CameraError(f"{path}: .raw frames need raw_shape=(width, height, bits)")
    if len(data) != fmt.nbytes:
        raise CameraError(
            f"{path}: expected {fmt.nbytes} bytes for a {fmt.width}x{fmt.height} {fmt.bits}-bit "
            f"raw frame, found {len(data)}"
        )
    img = np.frombuffer(data, dtype=fmt.dtype).reshape(fmt.height, fmt.width)
    if fmt.bits not in (8, 16) and int(img.max(initial=0)) >> fmt.bits:
        raise CameraError(f"{path}: raw values exceed the declared {fmt.bits}-bit depth")
    return img.astype(np.uint16 if fmt.bits > 8 else np.uint8)


def _decode_encoded(data: bytes, path: Path) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CameraError(f"{path}: not a readable image (corrupt or truncated?)")
    if img.dtype not in (np.uint8, np.uint16):
        raise CameraError(f"{path}: expected 8- or 16-bit pixels, found {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    return img


def _to_rgb(img: np.ndarray, path: Path) -> np.ndarray:
    if img.ndim == 2:
        return img
    if img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    raise CameraError(f"{path}: expected 1, 3 or 4 channels, found {img.shape[2]}")


def read_image(
    path: str | os.PathLike,
    bayer: str | None = None,
    raw_shape: RawFormat | tuple | None = None,
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """Read one frame: (H, W, 3) RGB or (H, W) grey, uint8 or uint16.

    `bayer` demosaics a single-channel mosaic (PNG/TIFF or `.raw`); `raw_shape` is needed for
    `.raw`; `size` = (width, height) checks the frame size.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    pattern = None if bayer is None else bayer_pattern(bayer)
    if suffix == ".raw":
        img = _decode_raw(_read_bytes(path), path, _as_raw_format(raw_shape))
    elif suffix in _ENCODED_SUFFIXES:
        if pattern is not None and suffix in _LOSSY_SUFFIXES:
            raise CameraError(f"{path}: a Bayer mosaic cannot be stored as lossy JPEG")
        img = _decode_encoded(_read_bytes(path), path)
    else:
        raise CameraError(f"{path}: unsupported image type {suffix!r} (png, tif, jpg, raw)")
    if pattern is not None:
        if img.ndim != 2:
            raise CameraError(
                f"{path}: expected a single-channel Bayer mosaic, found {img.shape[2]} channels"
            )
        img = demosaic(img, pattern)
    else:
        img = _to_rgb(img, path)
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise CameraError(
            f"{path}: expected a {size[0]}x{size[1]} image, found {img.shape[1]}x{img.shape[0]}"
        )
    return img


@dataclass(frozen=True)
class CameraFrame:
    """One camera frame: its stamp (ns, camera clock) and file; the pixels load on `image()`."""

    timestamp_ns: int
    path: Path
    bayer: str | None = None
    raw_format: RawFormat | None = None
    size: tuple[int, int] | None = None

    def image(self) -> np.ndarray:
        """(H, W, 3) RGB or (H, W) grey, uint8 or uint16 (see `read_image`)."""
        return read_image(self.path, self.bayer, self.raw_format, self.size)


def _parse_timestamps(folder: Path) -> tuple[list[str], np.ndarray]:
    csv_path = folder / TIMESTAMPS_FILE
    try:
        text = csv_path.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise CameraError(f"{folder}: no {TIMESTAMPS_FILE} (is this a frames folder?)") from err
    except (OSError, UnicodeDecodeError) as err:
        raise CameraError(f"{csv_path}: cannot be read: {err}") from err
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or [c.strip() for c in rows[0]] != _CSV_HEADER:
        found = rows[0] if rows else "an empty file"
        raise CameraError(f"{csv_path}: expected header 'file,timestamp_ns', found {found}")
    names, stamps, lines = [], [], []
    for line, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 2:
            raise CameraError(f"{csv_path}: line {line}: expected 2 fields, found {len(row)}")
        name, stamp = row[0].strip(), row[1].strip()
        if not name or Path(name).name != name:
            raise CameraError(
                f"{csv_path}: line {line}: expected a plain file name, found {name!r}"
            )
        try:
            stamps.append(int(stamp))
        except ValueError as err:
            raise CameraError(
                f"{csv_path}: line {line}: expected an integer timestamp_ns, found {stamp!r}"
            ) from err
        names.append(name)
        lines.append(line)
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise CameraError(f"{csv_path}: file {dup!r} is listed more than once")
    ts = np.array(stamps, dtype=np.int64)
    steps = np.diff(ts)
    if np.any(steps <= 0):
        i = int(np.flatnonzero(steps <= 0)[0])
        kind = "duplicate" if steps[i] == 0 else "unsorted"
        raise CameraError(
            f"{csv_path}: {kind} timestamps: line {lines[i + 1]} has {ts[i + 1]} after {ts[i]} "
            f"(stamps must strictly increase)"
        )
    return names, ts


class FrameFolder:
    """A folder of camera frames listed in `timestamps.csv`, in time order.

    `bayer` ("RG", "BG", "GR", "GB") demosaics single-channel mosaics; `raw_shape` =
    (width, height, bits) or a RawFormat describes `.raw` files; `size` = (width, height) makes
    every load check the frame size. Missing files are found when the folder is opened;
    unreadable ones when loaded.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        bayer: str | None = None,
        raw_shape: RawFormat | tuple | None = None,
        size: tuple[int, int] | None = None,
    ) -> None:
        self.path = Path(path)
        self.bayer = None if bayer is None else bayer_pattern(bayer)
        self.raw_format = _as_raw_format(raw_shape)
        self.size = None if size is None else (int(size[0]), int(size[1]))
        if not self.path.is_dir():
            raise CameraError(f"{self.path}: not a folder of camera frames")
        names, self.timestamps_ns = _parse_timestamps(self.path)
        self._paths = [self.path / n for n in names]
        missing = [p.name for p in self._paths if not p.is_file()]
        if missing:
            raise CameraError(
                f"{self.path}: {len(missing)} image(s) listed in {TIMESTAMPS_FILE} are missing, "
                f"first {missing[0]!r}"
            )
        if self.raw_format is None and any(p.suffix.lower() == ".raw" for p in self._paths):
            raise CameraError(f"{self.path}: .raw frames need raw_shape=(width, height, bits)")

    def __len__(self) -> int:
        return len(self._paths)

    def frame(self, i: int) -> CameraFrame:
        """The i-th frame in time order (negative indices count from the end)."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range for {n} frames")
        i %= n
        return CameraFrame(
            int(self.timestamps_ns[i]), self._paths[i], self.bayer, self.raw_format, self.size
        )

    def __iter__(self) -> Iterator[CameraFrame]:
        return (self.frame(i) for i in range(len(self)))

    def load(self, i: int) -> np.ndarray:
        """Pixels of the i-th frame: (H, W, 3) RGB or (H, W) grey, uint8 or uint16."""
        return self.frame(i).image()


_WRITE_FORMATS = {"png": ".png", "jpg": ".jpg", "bayer-png": ".png", "raw": ".raw"}


def _encode(image: np.ndarray, fmt: str, bayer: str | None, jpeg_quality: int) -> bytes:
    img = np.asarray(image)
    if img.dtype not in (np.uint8, np.uint16):
        raise CameraError(f"write_frames: expected uint8 or uint16 pixels, got {img.dtype}")
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise CameraError(f"write_frames: expected (H, W) or (H, W, 3) images, got {img.shape}")
    if fmt in ("bayer-png", "raw") and bayer is not None and img.ndim == 3:
        img = mosaic(img, bayer)
    elif fmt in ("bayer-png", "raw") and img.ndim == 3:
        raise CameraError(f"write_frames: format {fmt!r} stores one channel; pass bayer=...")
    if fmt == "raw":
        return img.astype(img.dtype.newbyteorder("<"), copy=False).tobytes()
    if fmt == "jpg" and img.dtype != np.uint8:
        raise CameraError("write_frames: JPEG stores 8-bit pixels only, got uint16")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if fmt == "jpg" else []
    ok, buf = cv2.imencode(_WRITE_FORMATS[fmt], img, params)
    if not ok:
        raise CameraError(f"write_frames: OpenCV could not encode a {img.shape} {fmt} image")
    return buf.tobytes()


def write_frames(
    folder: str | os.PathLike,
    images: Iterable[np.ndarray],
    timestamps_ns: Sequence[int] | np.ndarray,
    fmt: str = "png",
    bayer: str | None = "RG",
    *,
    jpeg_quality: int = 95,
    overwrite: bool = False,
) -> list[Path]:
    """Write frames (RGB (H, W, 3) or grey (H, W), uint8/uint16) and their `timestamps.csv`.

    `fmt`: "png" (8/16-bit, colour or grey), "jpg" (8-bit, lossy), "bayer-png" / "raw"
    (single-channel mosaic: RGB input is sampled through `bayer`, grey input is taken as an
    existing mosaic; raw is little-endian, 1 or 2 bytes per pixel). Each file is written under a
    temporary name and renamed; `timestamps.csv` goes last, so a failed write leaves no frames
    folder (everything written by the call is removed). Returns the image paths.
    """
    if fmt not in _WRITE_FORMATS:
        raise CameraError(
            f"write_frames: unknown format {fmt!r}, expected one of {list(_WRITE_FORMATS)}"
        )
    pattern = None if bayer is None else bayer_pattern(bayer)
    ts = np.asarray(timestamps_ns)
    if ts.ndim != 1 or not np.issubdtype(ts.dtype, np.integer):
        raise CameraError(
            f"write_frames: expected 1-D integer timestamps_ns, got {ts.dtype} {ts.shape}"
        )
    if np.any(np.diff(ts) <= 0):
        raise CameraError(
            "write_frames: timestamps_ns must strictly increase (duplicate or unsorted)"
        )
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if (folder / TIMESTAMPS_FILE).exists():
        if not overwrite:
            raise CameraError(f"{folder}: already holds {TIMESTAMPS_FILE}; pass overwrite=True")
        # Drop the old index first: from here on a failure leaves no half-old frames folder.
        (folder / TIMESTAMPS_FILE).unlink()
    suffix = _WRITE_FORMATS[fmt]
    written: list[Path] = []
    try:
        count = 0
        for image in images:
            if count >= ts.size:
                raise CameraError(f"write_frames: more images than the {ts.size} timestamps")
            data = _encode(image, fmt, pattern, jpeg_quality)
            written.append(atomic_write(folder / f"frame_{count:06d}{suffix}", data, fsync=False))
            count += 1
        if count != ts.size:
            raise CameraError(f"write_frames: {count} images for {ts.size} timestamps")
        rows = "".join(f"{p.name},{int(t)}\n" for p, t in zip(written, ts))
        csv_text = ",".join(_CSV_HEADER) + "\n" + rows
        paths = list(written)
        written.append(atomic_write(folder / TIMESTAMPS_FILE, csv_text.encode(), fsync=False))
    except BaseException:
        for p in written:
            p.unlink(missing_ok=True)
        raise
    return paths
