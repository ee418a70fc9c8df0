"""Camera frames on disk: image files (8/16-bit PNG or TIFF, JPEG, Bayer mosaics) and frames
folders (one image per frame plus `timestamps.csv`).

A frames folder's `timestamps.csv` has the header `file,timestamp_ns` and one row per image, with
strictly increasing integer nanosecond stamps on the camera clock. A Bayer mosaic (pattern
RG/BG/GR/GB = the colours of the top-left 2x2 block read row by row: RG means R G / G B) is stored
as a single-channel 8/16-bit PNG or as a headerless little-endian `.raw` file whose width, height
and bit depth are given by the caller.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from rig.errors import CameraError
from rig.files import atomic_write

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


def _decode_encoded(data: bytes, path: Path | str) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CameraError(f"{path}: not a readable image (corrupt or truncated?)")
    if img.dtype not in (np.uint8, np.uint16):
        raise CameraError(f"{path}: expected 8- or 16-bit pixels, found {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    return img


def _to_rgb(img: np.ndarray, path: Path | str) -> np.ndarray:
    if img.ndim == 2:
        return img
    if img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    raise CameraError(f"{path}: expected 1, 3 or 4 channels, found {img.shape[2]}")


def decode_image(data: bytes, source: str, bayer: str | None = None) -> np.ndarray:
    """Decode PNG / TIFF / JPEG bytes (`source` names them in errors): (H, W, 3) RGB or (H, W)
    grey, uint8 or uint16; `bayer` demosaics a single-channel mosaic."""
    img = _decode_encoded(data, source)
    if bayer is None:
        return _to_rgb(img, source)
    if img.ndim != 2:
        raise CameraError(
            f"{source}: expected a single-channel Bayer mosaic, found {img.shape[2]} channels"
        )
    return demosaic(img, bayer)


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

    @property
    def stem(self) -> str:
        return self.path.stem

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def key(self) -> str:
        """Identifies the frame among every capture's frames: its file."""
        return str(self.path)

    def image(self) -> np.ndarray:
        """(H, W, 3) RGB or (H, W) grey, uint8 or uint16 (see `read_image`)."""
        return read_image(self.path, self.bayer, self.raw_format, self.size)


class Frame(Protocol):
    """A camera frame wherever it lies: a file (`CameraFrame`) or a bag message
    (`rig.ros.frames.BagFrame`). stem: its name without suffix (`frame_000012`); name: what
    messages call it; key: unique among every capture's frames."""

    @property
    def timestamp_ns(self) -> int: ...

    @property
    def bayer(self) -> str | None: ...

    @property
    def stem(self) -> str: ...

    @property
    def name(self) -> str: ...

    @property
    def key(self) -> str: ...

    def image(self) -> np.ndarray: ...


class Frames(Protocol):
    """A capture's camera frames in time order: a `FrameFolder` or `rig.ros.frames.BagFrames`.
    timestamps_ns: (F,) int64, camera clock."""

    timestamps_ns: np.ndarray
    bayer: str | None

    def __len__(self) -> int: ...

    def frame(self, i: int) -> Frame: ...

    def load(self, i: int) -> np.ndarray: ...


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
