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
import struct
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
_INT64_MIN, _INT64_MAX = -(1 << 63), (1 << 63) - 1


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


# Pixels an image may declare: far above any camera (16384 x 8192), far below what exhausts
# memory when decoded. Checked on the header, before anything is allocated.
MAX_IMAGE_PIXELS = 1 << 27
_DEFLATE_RATIO = 1032  # the most a deflate (zlib) stream expands: PNG and deflated TIFF
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # by colour type
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame markers


def declared_image(data: bytes) -> tuple[int, int, int, int | None] | None:
    """What an encoded image's header declares: (width, height, decoded bytes, the most its
    encoding expands, or None when unbounded), for PNG, JPEG and TIFF; None for anything else
    (the decoder then judges the file)."""
    if data.startswith(_PNG_MAGIC) and len(data) >= 26 and data[12:16] == b"IHDR":
        w, h, bits, colour = struct.unpack(">IIBB", data[16:26])
        row = (w * _PNG_CHANNELS.get(colour, 4) * max(bits, 1) + 7) // 8
        return w, h, h * (1 + row), _DEFLATE_RATIO
    if data[:2] == b"\xff\xd8":
        return _jpeg_declared(data)
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        return _tiff_declared(data)
    return None


def _jpeg_declared(data: bytes) -> tuple[int, int, int, int | None] | None:
    pos = 2
    while pos + 9 < len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        (length,) = struct.unpack(">H", data[pos + 2 : pos + 4])
        if marker in _JPEG_SOF:
            h, w, comps = struct.unpack(">HHB", data[pos + 5 : pos + 10])
            return w, h, w * h * comps, None
        pos += 2 + length
    return None


def _tiff_declared(data: bytes) -> tuple[int, int, int, int | None] | None:
    import tifffile

    try:
        with tifffile.TiffFile(io.BytesIO(data)) as tif:
            page = tif.pages.first
            shape, compression = page.shape, int(page.compression)
            itemsize = 1 if page.dtype is None else page.dtype.itemsize
    except Exception:  # tifffile raises many kinds: the decoder then refuses the file
        return None
    h, w = (int(shape[0]), int(shape[1])) if len(shape) >= 2 else (1, int(np.prod(shape)))
    nbytes = int(np.prod(shape, dtype=np.int64)) * itemsize
    ratio = {1: 1, 8: _DEFLATE_RATIO, 32946: _DEFLATE_RATIO}.get(compression)
    return w, h, nbytes, ratio


def check_declared_size(data: bytes, path: Path | str, size: tuple[int, int] | None = None) -> None:
    """Refuse an image whose header declares more pixels than `MAX_IMAGE_PIXELS`, more than its
    bytes can hold, or another size than `size` = (width, height), before it is decoded."""
    declared = declared_image(data)
    if declared is None:
        return
    w, h, nbytes, ratio = declared
    if w * h > MAX_IMAGE_PIXELS:
        raise CameraError(
            f"{path}: the header declares {w}x{h} pixels, more than the {MAX_IMAGE_PIXELS:,} "
            "an image may have"
        )
    if ratio is not None and nbytes > ratio * len(data):
        raise CameraError(
            f"{path}: the header declares {w}x{h} pixels ({nbytes:,} bytes), more than its "
            f"{len(data):,} bytes can hold (truncated, or a decompression bomb)"
        )
    if size is not None and (w, h) != tuple(size):
        raise CameraError(f"{path}: expected a {size[0]}x{size[1]} image, found {w}x{h}")


def checked_imdecode(
    data: bytes,
    path: Path | str,
    flags: int = cv2.IMREAD_UNCHANGED,
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """OpenCV's decoding of an encoded image, its header checked first (`check_declared_size`);
    CameraError for an empty, unreadable or oversized file."""
    if not data:
        raise CameraError(f"{path}: an empty file, not an image")
    check_declared_size(data, path, size)
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as err:
        raise CameraError(f"{path}: not a readable image ({' '.join(str(err).split())})") from None
    if img is None:
        raise CameraError(f"{path}: not a readable image (corrupt or truncated?)")
    return img


def _decode_encoded(
    data: bytes, path: Path | str, size: tuple[int, int] | None = None
) -> np.ndarray:
    img = checked_imdecode(data, path, cv2.IMREAD_UNCHANGED, size)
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
        expected = None if size is None else (int(size[0]), int(size[1]))
        img = _decode_encoded(_read_bytes(path), path, expected)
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


def frame_index(i: int, n: int) -> int:
    """Index `i` of `n` frames as 0..n-1 (negative counts from the end); IndexError outside."""
    if not -n <= i < n:
        raise IndexError(f"frame {i} out of range for {n} frames")
    return i % n


class Frames(Protocol):
    """A capture's camera frames in time order: a `FrameFolder` or `rig.ros.frames.BagFrames`.
    timestamps_ns: (F,) int64, camera clock."""

    timestamps_ns: np.ndarray
    bayer: str | None

    def __len__(self) -> int: ...

    def frame(self, i: int) -> Frame: ...

    def load(self, i: int) -> np.ndarray: ...

    def check_size(self, size: tuple[int, int], what: str) -> None: ...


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
            value = int(stamp)
        except ValueError as err:
            raise CameraError(
                f"{csv_path}: line {line}: expected an integer timestamp_ns, found {stamp!r}"
            ) from err
        if not _INT64_MIN <= value <= _INT64_MAX:
            raise CameraError(
                f"{csv_path}: line {line}: timestamp_ns {stamp[:30]} does not fit 64 bits"
            )
        stamps.append(value)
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

    def check_size(self, size: tuple[int, int], what: str) -> None:
        """CameraError unless the first frame is `size` = (width, height) pixels, as its header
        declares (nothing is decoded); `what` names where `size` comes from. Intrinsics of
        another size would make every image-sized buffer of that size."""
        if not self._paths:
            return
        path = self._paths[0]
        if path.suffix.lower() == ".raw" and self.raw_format is not None:
            found = (self.raw_format.width, self.raw_format.height)
        else:
            declared = declared_image(_read_bytes(path))
            if declared is None:
                return  # not a header we read: loading the frame checks it
            found = declared[:2]
        if found != (int(size[0]), int(size[1])):
            raise CameraError(
                f"{self.path}: the frames are {found[0]}x{found[1]} pixels ({path.name}), "
                f"{what} {size[0]}x{size[1]}"
            )

    def frame(self, i: int) -> CameraFrame:
        """The i-th frame in time order (negative indices count from the end)."""
        i = frame_index(i, len(self))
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
