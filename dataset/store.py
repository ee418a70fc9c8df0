"""The on-disk dataset (docs/dataset-format.md) and its torch-free reader.

    DS/dataset.json            {"format": "lead-dataset", "version": 1}
    DS/manifest.jsonl          one sample a line (`SampleRecord`), appended as samples finish
    DS/splits/<split>.txt      sample ids of each split, one a line (written when a build ends)
    DS/images/<source>/<frame>.png   8-bit RGB frames (a sample's image and its neighbours')
    DS/partial/<id>.tif        partial depth: (H, W) float32 metres, 0 = no depth
    DS/gt/<id>.tif             ground truth, same encoding (test samples)
    DS/card.md + DS/card/*.png the dataset card (`dataset.card`)

Depth maps are single-channel float32 TIFF, deflate-compressed (zlib, no predictor: the
floating-point predictor would need the imagecodecs package to write and to read): lossless at
any range (2,500 m included). `write_kitti_png` offers the KITTI 16-bit
PNG (value = round(depth * 256), 0 = invalid), which only holds depths under 256 m.

Safety: every file is written to a temporary name in its folder and renamed; a manifest line is
appended (one write, flushed and fsynced) only after all the files of its sample exist, so a
build killed at any instant leaves no line for a partial sample. A reader ignores a torn last
line (a line without its newline); the next build cuts it off before appending.
"""

from __future__ import annotations

import fcntl
import io
import json
import os
import re
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import tifffile
from pydantic import BaseModel, ConfigDict, Field, NonNegativeFloat, ValidationError

from dataset.errors import DatasetError
from rig.camera import Intrinsics
from rig.errors import CameraError
from rig.files import atomic_write
from rig.frames import check_declared_size, checked_imdecode
from rig.settings import validation_message

FORMAT_NAME = "lead-dataset"
FORMAT_VERSION = 1
HEADER_FILE = "dataset.json"
MANIFEST_FILE = "manifest.jsonl"
SPLITS_DIR = "splits"
SPLITS = ("train", "val", "test")
MAX_DEPTH_M = 2500.0
KITTI_SCALE = 256.0
KITTI_MAX_M = 65535 / KITTI_SCALE  # 255.996 m
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class StoreError(DatasetError):
    """A dataset folder, manifest or sample file that does not follow the format."""


# --- depth maps --------------------------------------------------------------------------------


def _check_depth(depth: np.ndarray, what: str) -> np.ndarray:
    d = np.asarray(depth)
    if d.ndim != 2 or d.size == 0:
        raise StoreError(f"{what}: expected a (H, W) depth map, got shape {d.shape}")
    if not np.issubdtype(d.dtype, np.floating):
        raise StoreError(f"{what}: expected float depths in metres, got {d.dtype}")
    d = d.astype(np.float32, copy=False)
    bad = ~np.isfinite(d) | (d < 0)
    if bad.any():
        raise StoreError(
            f"{what}: depths must be finite and >= 0 (0 = invalid), found {int(bad.sum())} "
            f"bad value(s), e.g. {d[bad][0]}"
        )
    return d


def encode_depth_tiff(depth: np.ndarray) -> bytes:
    """(H, W) float32 metres -> TIFF bytes (deflate, lossless)."""
    d = _check_depth(depth, "encode_depth_tiff")
    buf = io.BytesIO()
    tifffile.imwrite(
        buf, d, photometric="minisblack", compression="zlib",
        metadata=None, software=None,
    )  # fmt: skip
    return buf.getvalue()


def write_depth(path: str | os.PathLike, depth: np.ndarray, *, fsync: bool = True) -> Path:
    """Write a depth map (H, W) float32 metres, 0 = invalid, as a lossless TIFF (atomically)."""
    return atomic_write(path, encode_depth_tiff(depth), fsync=fsync)


def read_depth(path: str | os.PathLike) -> np.ndarray:
    """Read a depth TIFF -> (H, W) float32 metres, 0 = invalid. StoreError naming the file when
    it is not one, declares more than it can hold (checked before decoding), or holds a value
    that is not finite or is negative."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise StoreError(f"{path}: no such depth file") from None
    except IsADirectoryError:
        raise StoreError(f"{path}: expected a depth map file, got a folder") from None
    try:
        check_declared_size(data, path)  # before tifffile allocates what the header declares
    except CameraError as err:
        raise StoreError(str(err)) from None
    try:
        d = tifffile.imread(io.BytesIO(data))
    except Exception as err:  # tifffile raises many kinds on corrupt files
        raise StoreError(f"{path}: not a readable TIFF depth map ({_one_line(err)})") from err
    if d.size == 0:
        raise StoreError(f"{path}: not a readable TIFF depth map (no image data)")
    if d.ndim != 2 or d.dtype != np.float32:
        raise StoreError(
            f"{path}: expected a single-channel float32 depth map, got {d.dtype} {d.shape}"
        )
    return _check_depth(d, str(path))


def _one_line(err: Exception) -> str:
    return " ".join(str(err).split())[:300] or type(err).__name__


def write_kitti_png(
    path: str | os.PathLike, depth: np.ndarray, *, clip: bool = False, fsync: bool = True
) -> int:
    """Write the KITTI 16-bit PNG of a depth map: value = round(depth * 256), 0 = invalid.

    It holds depths below 256 m only. Deeper pixels make it refuse (StoreError), or with
    `clip=True` they are written as 0 (invalid, never a wrong depth). Returns how many pixels
    were clipped.
    """
    d = _check_depth(depth, "write_kitti_png")
    too_far = d > KITTI_MAX_M
    n_far = int(too_far.sum())
    if n_far and not clip:
        raise StoreError(
            f"write_kitti_png: {n_far} pixel(s) beyond {KITTI_MAX_M:.3f} m (max {float(d.max()):.1f} m) "
            "do not fit the KITTI 16-bit PNG; pass clip=True to write them as invalid"
        )
    value = np.where(too_far, 0.0, np.round(d.astype(np.float64) * KITTI_SCALE)).astype(np.uint16)
    ok, png = cv2.imencode(".png", value)
    if not ok:
        raise StoreError(f"write_kitti_png: OpenCV could not encode a {value.shape} PNG")
    atomic_write(path, png.tobytes(), fsync=fsync)
    return n_far


def read_kitti_png(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI 16-bit depth PNG -> (H, W) float32 metres (value / 256), 0 = invalid."""
    path = Path(path)
    raw = _decoded(path, cv2.IMREAD_UNCHANGED)
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise StoreError(
            f"{path}: expected a single-channel 16-bit PNG, got {raw.dtype} {raw.shape}"
        )
    return (raw.astype(np.float32) / np.float32(KITTI_SCALE)).astype(np.float32)


# --- images ------------------------------------------------------------------------------------


def encode_png(rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB (or (H, W) grey) -> PNG bytes."""
    img = np.asarray(rgb)
    if img.dtype == np.uint16:  # 16-bit cameras: keep the top 8 bits
        img = (img >> 8).astype(np.uint8)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise StoreError(f"encode_png: expected (H, W, 3) uint8 RGB, got {img.dtype} {img.shape}")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise StoreError(f"encode_png: OpenCV could not encode a {img.shape} image")
    return png.tobytes()


def read_image(path: str | os.PathLike) -> np.ndarray:
    """A stored image -> (H, W, 3) uint8 RGB."""
    path = Path(path)
    img = _decoded(path, cv2.IMREAD_COLOR)
    if img.ndim != 3:
        raise StoreError(f"{path}: not a readable image (decoded to {img.shape})")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _decoded(path: Path, flags: int) -> np.ndarray:
    """An image file decoded by OpenCV, its header checked first (`rig.frames.checked_imdecode`)."""
    try:
        return checked_imdecode(path.read_bytes(), path, flags)
    except FileNotFoundError:
        raise StoreError(f"{path}: no such image file") from None
    except CameraError as err:
        raise StoreError(str(err)) from None


# --- the manifest ------------------------------------------------------------------------------


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class IntrinsicsRecord(_Strict):
    """The camera of a sample (`rig.camera.Intrinsics` fields): pixels, OpenCV distortion."""

    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float
    fy: float
    cx: float
    cy: float
    dist: list[float] = Field(default_factory=list)

    def intrinsics(self) -> Intrinsics:
        return Intrinsics.from_dict(self.model_dump())

    @classmethod
    def of(cls, intr: Intrinsics) -> IntrinsicsRecord:
        return cls(**intr.to_dict())


class SourceRecord(_Strict):
    """Where a sample comes from: kind "lead" (a rig capture) or "kitti"; capture = the capture
    folder's name or the KITTI drive; station = the TLS station of a test sample; frame = the
    camera frame's file stem; timestamp_ns = its stamp (camera clock), when known."""

    kind: str
    capture: str
    frame: str
    station: str | None = None
    timestamp_ns: int | None = None


QualityFlags = dict[str, float | int | bool | str | None]  # a sample's checks, by name


class SampleRecord(_Strict):
    """One manifest line. Paths are relative to the dataset folder."""

    id: str
    split: str
    image: str
    partial_depth: str
    gt: str | None = None
    prev_image: str | None = None  # the neighbouring frames t-1 and t+1 (self-supervision)
    next_image: str | None = None
    intrinsics: IntrinsicsRecord
    source: SourceRecord
    resampling: str | None = None  # KITTI: center | sparse | random | bottom
    # Metres the vehicle drove from t-1 to t and from t to t+1 (GNSS speed over ground), each
    # None where unknown (no GNSS log, no fix around the frames, no such neighbour).
    travel_m: tuple[NonNegativeFloat | None, NonNegativeFloat | None] | None = None
    quality: QualityFlags = Field(default_factory=dict)

    def paths(self) -> list[str]:
        """Every file the sample refers to."""
        return [
            p
            for p in (self.image, self.partial_depth, self.gt, self.prev_image, self.next_image)
            if p
        ]


def check_sample_id(sample_id: str) -> str:
    if not isinstance(sample_id, str) or not _ID.match(sample_id) or len(sample_id) > 200:
        raise StoreError(
            f"sample id {sample_id!r} must be 1-200 characters of letters, digits, '_', '.', '-' "
            "(starting with a letter or digit)"
        )
    return sample_id


def _parse_line(line: str, path: Path, number: int) -> SampleRecord:
    try:
        rec = SampleRecord.model_validate_json(line)
    except ValidationError as err:
        raise StoreError(f"{path}: line {number}: {validation_message(err)}") from None
    check_sample_id(rec.id)
    if rec.split not in SPLITS:
        raise StoreError(
            f"{path}: line {number}: split must be one of {list(SPLITS)}, got {rec.split!r}"
        )
    for p in rec.paths():
        if Path(p).is_absolute() or ".." in Path(p).parts:
            raise StoreError(
                f"{path}: line {number}: paths must stay inside the dataset, got {p!r}"
            )
    return rec


def read_manifest(ds: str | os.PathLike) -> list[SampleRecord]:
    """The samples of a dataset in manifest order; a later line with the same id replaces an
    earlier one. A torn last line (no newline: a writer was killed mid-write) is ignored; any
    other malformed line is an error."""
    path = Path(ds) / MANIFEST_FILE
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise StoreError(f"{ds}: no {MANIFEST_FILE} (not a dataset folder?)") from None
    lines = data.split(b"\n")
    complete = lines[:-1]  # the last piece is b"" when the file ends with a newline, else torn
    records: dict[str, SampleRecord] = {}
    for number, raw in enumerate(complete, start=1):
        if not raw.strip():
            continue
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise StoreError(f"{path}: line {number}: not UTF-8") from None
        rec = _parse_line(text, path, number)
        records.pop(rec.id, None)
        records[rec.id] = rec
    return list(records.values())


class ManifestWriter:
    """Appends manifest lines, one `write` + flush + fsync each, holding an exclusive lock on the
    manifest (a second build on the same folder is refused). Opening cuts a torn last line."""

    def __init__(self, ds: str | os.PathLike) -> None:
        self.path = Path(ds) / MANIFEST_FILE
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a+b")  # noqa: SIM115 (closed in close())
        try:
            fcntl.flock(self._f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._f.close()
            raise StoreError(f"{self.path}: another build is writing this dataset") from None
        self._repair()

    def _repair(self) -> None:
        self._f.seek(0, os.SEEK_END)
        size = self._f.tell()
        if size == 0:
            return
        self._f.seek(max(0, size - 1))
        if self._f.read(1) == b"\n":
            return
        self._f.seek(0)
        data = self._f.read()
        keep = data.rfind(b"\n") + 1
        self._f.truncate(keep)
        self._f.flush()
        os.fsync(self._f.fileno())

    def append(self, record: SampleRecord) -> None:
        line = (record.model_dump_json() + "\n").encode("utf-8")
        self._f.seek(0, os.SEEK_END)
        self._f.write(line)
        self._f.flush()
        os.fsync(self._f.fileno())

    def rewrite(self, records: Sequence[SampleRecord]) -> None:
        """Replace the whole manifest (atomically, through a rename) by `records`, keeping the
        lock: used at the end of a build to leave the lines sorted by id."""
        data = "".join(r.model_dump_json() + "\n" for r in records).encode("utf-8")
        atomic_write(self.path, data)
        fcntl.flock(self._f.fileno(), fcntl.LOCK_UN)
        self._f.close()
        self._f = open(self.path, "a+b")  # noqa: SIM115
        fcntl.flock(self._f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)

    def close(self) -> None:
        if not self._f.closed:
            fcntl.flock(self._f.fileno(), fcntl.LOCK_UN)
            self._f.close()

    def __enter__(self) -> ManifestWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def check_dataset_folder(ds: str | os.PathLike) -> None:
    """StoreError unless `ds` is a dataset folder, an empty folder or absent (what
    `init_dataset` accepts); writes nothing."""
    ds = Path(ds)
    if (ds / HEADER_FILE).exists():
        check_header(ds)
    elif ds.exists() and not ds.is_dir():
        raise StoreError(f"{ds}: exists and is not a folder")
    elif ds.exists() and any(p for p in ds.iterdir() if not p.name.startswith(".")):
        raise StoreError(f"{ds}: exists, is not empty and is not a dataset folder")


def init_dataset(ds: str | os.PathLike) -> Path:
    """Create (or check) a dataset folder: its header file says which format it holds."""
    ds = Path(ds)
    header = ds / HEADER_FILE
    check_dataset_folder(ds)
    if header.exists():
        return ds
    payload = {"format": FORMAT_NAME, "version": FORMAT_VERSION}
    atomic_write(header, (json.dumps(payload) + "\n").encode())
    return ds


def check_header(ds: str | os.PathLike) -> None:
    header = Path(ds) / HEADER_FILE
    try:
        payload = json.loads(header.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise StoreError(f"{ds}: no {HEADER_FILE} (not a dataset folder)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise StoreError(f"{header}: unreadable ({err})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_NAME:
        raise StoreError(f"{header}: expected format {FORMAT_NAME!r}, found {payload!r}")
    if payload.get("version") != FORMAT_VERSION:
        raise StoreError(
            f"{header}: format version {payload.get('version')!r}, this toolkit reads {FORMAT_VERSION}"
        )


def complete_records(ds: str | os.PathLike, records: Iterable[SampleRecord]) -> list[SampleRecord]:
    """The records whose files all exist (what a resumed build may skip)."""
    ds = Path(ds)
    return [r for r in records if all((ds / p).is_file() for p in r.paths())]


def write_splits(ds: str | os.PathLike, records: Iterable[SampleRecord]) -> dict[str, int]:
    """Write splits/<split>.txt (ids sorted) for every split; returns the counts."""
    by_split: dict[str, list[str]] = {s: [] for s in SPLITS}
    for r in records:
        by_split[r.split].append(r.id)
    for split, ids in by_split.items():
        text = "".join(f"{i}\n" for i in sorted(ids))
        atomic_write(Path(ds) / SPLITS_DIR / f"{split}.txt", text.encode())
    return {s: len(v) for s, v in by_split.items()}


def read_split(ds: str | os.PathLike, split: str) -> list[str]:
    """The ids listed in splits/<split>.txt."""
    if split not in SPLITS:
        raise StoreError(f"split must be one of {list(SPLITS)}, got {split!r}")
    path = Path(ds) / SPLITS_DIR / f"{split}.txt"
    try:
        return [s for s in path.read_text(encoding="utf-8").splitlines() if s.strip()]
    except FileNotFoundError:
        raise StoreError(f"{path}: no such split file (the build did not finish?)") from None


# --- the reader --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Sample:
    """One sample, loaded.

    image: (H, W, 3) uint8 RGB. partial_depth: (H, W) float32 metres, 0 = none. gt: (H, W)
    float32 metres, 0 = invalid, or None (train samples). prev_image / next_image: the frames t-1
    and t+1, (H, W, 3) uint8, or None at the ends of a drive. K: (3, 3) float64 (distortion,
    if any, in `intrinsics.dist`). record: the manifest line.
    """

    image: np.ndarray
    partial_depth: np.ndarray
    gt: np.ndarray | None
    prev_image: np.ndarray | None
    next_image: np.ndarray | None
    K: np.ndarray
    intrinsics: Intrinsics
    record: SampleRecord

    @property
    def id(self) -> str:
        return self.record.id


class DatasetReader:
    """Random access to a dataset's samples (no torch: `model/` wraps it).

    split: None (all), one split name, or several. Records are in id order.
    """

    def __init__(self, ds: str | os.PathLike, split: str | Sequence[str] | None = None) -> None:
        self.root = Path(ds)
        check_header(self.root)
        wanted = None if split is None else ({split} if isinstance(split, str) else set(split))
        if wanted is not None and not wanted <= set(SPLITS):
            raise StoreError(f"split must be among {list(SPLITS)}, got {sorted(wanted)}")
        records = read_manifest(self.root)
        self.records: list[SampleRecord] = sorted(
            (r for r in records if wanted is None or r.split in wanted), key=lambda r: r.id
        )
        self._index = {r.id: i for i, r in enumerate(self.records)}
        self._real_root = self.root.resolve()

    def path(self, rel: str) -> Path:
        """A file of the dataset (`rel` from a manifest line); StoreError when it leads outside
        the dataset folder, symlinks followed."""
        p = self.root / rel
        real = p.resolve()
        if not real.is_relative_to(self._real_root):
            raise StoreError(f"{p}: leads outside the dataset (to {real})")
        return p

    def __len__(self) -> int:
        return len(self.records)

    def __iter__(self) -> Iterator[Sample]:
        return (self.sample(i) for i in range(len(self)))

    @property
    def ids(self) -> list[str]:
        return [r.id for r in self.records]

    def index_of(self, sample_id: str) -> int:
        try:
            return self._index[sample_id]
        except KeyError:
            raise StoreError(f"{self.root}: no sample {sample_id!r}") from None

    def sample(self, i: int) -> Sample:
        """Load the i-th sample (negative indices count from the end)."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"sample {i} out of range for {n} samples")
        rec = self.records[i % n]
        img = self._image(rec.image)
        partial = read_depth(self.path(rec.partial_depth))
        gt = None if rec.gt is None else read_depth(self.path(rec.gt))
        for what, m in (("partial depth", partial), ("ground truth", gt)):
            if m is not None and m.shape != img.shape[:2]:
                raise StoreError(f"{rec.id}: {what} is {m.shape}, the image {img.shape[:2]}")
        intr = rec.intrinsics.intrinsics()
        return Sample(
            image=img,
            partial_depth=partial,
            gt=gt,
            prev_image=None if rec.prev_image is None else self._image(rec.prev_image),
            next_image=None if rec.next_image is None else self._image(rec.next_image),
            K=intr.K,
            intrinsics=intr,
            record=rec,
        )

    def _image(self, rel: str) -> np.ndarray:
        return read_image(self.path(rel))


def export_kitti(
    ds: str | os.PathLike, out: str | os.PathLike, *, split: str | None = None, clip: bool = False
) -> dict[str, int]:
    """Write KITTI 16-bit PNGs of a dataset's depth maps: OUT/<split>/partial/<id>.png and
    OUT/<split>/gt/<id>.png (plus the images, copied). Refuses depths >= 256 m unless `clip`
    (then they become 0). Returns counts: samples, maps, clipped pixels."""
    reader = DatasetReader(ds, split)
    out = Path(out)
    counts = {"samples": 0, "maps": 0, "clipped_pixels": 0}
    for rec in reader.records:
        base = out / rec.split
        for kind, rel in (("partial", rec.partial_depth), ("gt", rec.gt)):
            if rel is None:
                continue
            depth = read_depth(reader.path(rel))
            counts["clipped_pixels"] += write_kitti_png(
                base / kind / f"{rec.id}.png", depth, clip=clip
            )
            counts["maps"] += 1
        atomic_write(base / "image" / f"{rec.id}.png", reader.path(rec.image).read_bytes())
        counts["samples"] += 1
    return counts
