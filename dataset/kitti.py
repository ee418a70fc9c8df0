"""KITTI (the paper's second benchmark): the raw-data layout, its calibration, the projected
Velodyne ground truth, and the paper's four resampling modes that simulate a MEMS LiDAR.

Layout read (the depth-completion ground truth merged into the raw tree, as Monodepth2 expects):

    ROOT/<date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt
    ROOT/<date>/<drive>/image_02/data/<frame>.png        (image_03 for the right camera)
    ROOT/<date>/<drive>/velodyne_points/data/<frame>.bin  float32 x, y, z, reflectance
    ROOT/<date>/<drive>/proj_depth/groundtruth/image_02/<frame>.png   (optional) uint16 / 256
    ROOT/<date>/<drive>/oxts/data/<frame>.txt, oxts/timestamps.txt,
        image_02/timestamps.txt                                     (optional) speed, times

Ground truth is the improved depth where it exists, else the Velodyne scan projected as the
KITTI devkit does: P = P_rect_0c @ R_rect_00 @ T_cam0_velo, points with x_velo < 0 dropped,
pixel = round(u) - 1 (the devkit's MATLAB-born convention, kept so that the projection lines up
with the official maps), nearest depth wins.

The OXTS packets' speed, integrated between the camera's timestamps, gives each frame's
distance driven from and to its neighbours (`drive_travel`, the dataset's `travel_m`).

Partial depth (the model's input) is resampled from the ground truth (paper, "KITTI Eigen
split"): `center` (a centred window), `sparse` (the centred window on a regular grid of every
`stride`-th row and column), `random` (the window shifted at random around the centre) and
`bottom` (the window centred horizontally on the bottom edge). The window follows the Tele-15 to
camera field-of-view ratio: its size is 2 f tan(fov / 2) for the Tele-15's 14.5 x 16.2 degrees.
"""

from __future__ import annotations

import math
import re
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dataset.errors import DatasetError

TELE15_FOV_DEG = (14.5, 16.2)  # horizontal, vertical (Livox)
MODES = ("center", "sparse", "random", "bottom")
CAMERAS = {"l": "02", "r": "03"}  # Eigen split side letters -> KITTI camera numbers
_SPLIT_LINE = re.compile(r"^(\S+)/(\S+)\s+(\d+)(?:\s+([lr]))?\s*$")


class KittiError(DatasetError):
    """A KITTI file or folder that does not follow the raw-data layout."""


# --- calibration -------------------------------------------------------------------------------


def read_calib_file(path: str | Path) -> dict[str, np.ndarray]:
    """A KITTI calibration text file (`key: v1 v2 ...` lines) -> {key: float64 values}.
    Non-numeric entries (calib_time) are skipped."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise KittiError(f"{path}: no such calibration file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise KittiError(f"{path}: unreadable calibration file ({err})") from None
    out: dict[str, np.ndarray] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, value = line.partition(":")
        if not sep:
            raise KittiError(f"{path}: line {number}: expected 'key: values', found {line!r}")
        try:
            out[key.strip()] = np.array([float(v) for v in value.split()], dtype=np.float64)
        except ValueError:
            continue  # calib_time: 09-Jan-2012 13:57:47
    return out


def _entry(calib: dict, key: str, size: int, path: Path) -> np.ndarray:
    v = calib.get(key)
    if v is None:
        raise KittiError(f"{path}: no {key}")
    if v.size != size:
        raise KittiError(f"{path}: {key} has {v.size} values, expected {size}")
    return v


@dataclass(frozen=True)
class KittiCalibration:
    """The calibration of one recording date.

    P_rect: {camera "00".."03": (3, 4) rectified projection}; R_rect_00: (3, 3); T_cam0_velo:
    (4, 4) Velodyne -> camera 0 (unrectified); image_size: {camera: (width, height)} from
    S_rect_0c.
    """

    P_rect: dict[str, np.ndarray]
    R_rect_00: np.ndarray
    T_cam0_velo: np.ndarray
    image_size: dict[str, tuple[int, int]]

    @classmethod
    def from_folder(cls, date_dir: str | Path) -> KittiCalibration:
        date_dir = Path(date_dir)
        c2c_path = date_dir / "calib_cam_to_cam.txt"
        v2c_path = date_dir / "calib_velo_to_cam.txt"
        c2c, v2c = read_calib_file(c2c_path), read_calib_file(v2c_path)
        P, sizes = {}, {}
        for cam in ("00", "01", "02", "03"):
            if f"P_rect_{cam}" in c2c:
                P[cam] = _entry(c2c, f"P_rect_{cam}", 12, c2c_path).reshape(3, 4)
            if f"S_rect_{cam}" in c2c:
                w, h = _entry(c2c, f"S_rect_{cam}", 2, c2c_path)
                sizes[cam] = (round(float(w)), round(float(h)))
        R_rect = _entry(c2c, "R_rect_00", 9, c2c_path).reshape(3, 3)
        T = np.eye(4)
        T[:3, :3] = _entry(v2c, "R", 9, v2c_path).reshape(3, 3)
        T[:3, 3] = _entry(v2c, "T", 3, v2c_path)
        return cls(P, R_rect, T, sizes)

    def projection(self, cam: str) -> np.ndarray:
        """(3, 4) P_rect_0c @ R_rect_00 @ T_cam0_velo: Velodyne points -> camera c's rectified
        image (homogeneous; the third row is the rectified z-depth)."""
        if cam not in self.P_rect:
            raise KittiError(f"calibration has no P_rect_{cam}")
        R = np.eye(4)
        R[:3, :3] = self.R_rect_00
        return self.P_rect[cam] @ R @ self.T_cam0_velo

    def K(self, cam: str) -> np.ndarray:
        """(3, 3) intrinsics of camera c's rectified images (no distortion)."""
        if cam not in self.P_rect:
            raise KittiError(f"calibration has no P_rect_{cam}")
        return self.P_rect[cam][:, :3].copy()


# --- Velodyne scans and their projection -------------------------------------------------------


def read_velodyne(path: str | Path) -> np.ndarray:
    """A Velodyne .bin scan -> (N, 4) float32: x, y, z (metres, Velodyne frame), reflectance."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise KittiError(f"{path}: no such Velodyne scan") from None
    if len(data) % 16:
        raise KittiError(
            f"{path}: {len(data)} bytes is not a whole number of 16-byte points (x y z r float32)"
        )
    return np.frombuffer(data, dtype="<f4").reshape(-1, 4).astype(np.float32)


def project_velodyne(points: np.ndarray, P: np.ndarray, width: int, height: int) -> np.ndarray:
    """Depth map of a Velodyne scan, the KITTI devkit way (see the module text).

    points: (N, 3+) metres, Velodyne frame. P: (3, 4) Velodyne -> image. Returns (height, width)
    float32 metres, 0 = no point.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise KittiError(f"project_velodyne: expected points (N, 3+), got shape {pts.shape}")
    pts = pts[pts[:, 0] >= 0, :3]
    uvz = pts @ P[:, :3].T + P[:, 3]
    z = uvz[:, 2]
    front = z > 0
    uvz, z = uvz[front], z[front]
    col = np.round(uvz[:, 0] / z).astype(np.int64) - 1
    row = np.round(uvz[:, 1] / z).astype(np.int64) - 1
    ok = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    idx = row[ok] * width + col[ok]
    depth = np.full(width * height, np.inf, dtype=np.float32)
    np.minimum.at(depth, idx, z[ok].astype(np.float32))
    depth[depth == np.inf] = 0.0
    return depth.reshape(height, width)


# --- the layout --------------------------------------------------------------------------------


@dataclass(frozen=True)
class KittiFrame:
    """One camera frame of a drive, with its files (paths absolute; optional ones may be None)."""

    date: str
    drive: str
    cam: str  # "02" or "03"
    frame: str  # the zero-padded file stem, e.g. "0000000069"
    image: Path
    velodyne: Path | None
    groundtruth: Path | None
    prev_image: Path | None
    next_image: Path | None

    @property
    def drive_dir(self) -> Path:
        return self.image.parents[2]

    @property
    def date_dir(self) -> Path:
        return self.image.parents[3]


def drive_frames(root: str | Path, date: str, drive: str, cam: str = "02") -> list[KittiFrame]:
    """Every frame of a drive's camera folder, in order, with neighbours and optional files."""
    drive_dir = Path(root) / date / drive
    img_dir = drive_dir / f"image_{cam}" / "data"
    if not img_dir.is_dir():
        raise KittiError(f"{img_dir}: no such image folder")
    images = sorted(img_dir.glob("*.png"))
    velo_dir = drive_dir / "velodyne_points" / "data"
    gt_dir = drive_dir / "proj_depth" / "groundtruth" / f"image_{cam}"
    frames = []
    for k, img in enumerate(images):
        velo = velo_dir / f"{img.stem}.bin"
        gt = gt_dir / f"{img.stem}.png"
        frames.append(
            KittiFrame(
                date=date,
                drive=drive,
                cam=cam,
                frame=img.stem,
                image=img,
                velodyne=velo if velo.is_file() else None,
                groundtruth=gt if gt.is_file() else None,
                prev_image=images[k - 1] if k > 0 else None,
                next_image=images[k + 1] if k + 1 < len(images) else None,
            )
        )
    return frames


def find_drives(root: str | Path) -> list[tuple[str, str]]:
    """(date, drive) of every drive folder under ROOT/<date>/ that has a calibration."""
    root = Path(root)
    if not root.is_dir():
        raise KittiError(f"{root}: not a KITTI raw-data folder")
    out = []
    for date_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        if not (date_dir / "calib_cam_to_cam.txt").is_file():
            continue
        for drive_dir in sorted(p for p in date_dir.iterdir() if p.is_dir()):
            if (drive_dir / "image_02").is_dir() or (drive_dir / "image_03").is_dir():
                out.append((date_dir.name, drive_dir.name))
    if not out:
        raise KittiError(f"{root}: no <date>/<drive>/image_0x folders with a calibration")
    return out


def read_split_file(path: str | Path) -> list[tuple[str, str, int, str]]:
    """An Eigen-style split file: lines `<date>/<drive> <frame> [l|r]` -> (date, drive, frame
    index, camera "02"/"03"); the side defaults to l."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise KittiError(f"{path}: no such split file") from None
    out = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        m = _SPLIT_LINE.match(line.strip())
        if not m:
            raise KittiError(
                f"{path}: line {number}: expected '<date>/<drive> <frame> [l|r]', found {line!r}"
            )
        date, drive, frame, side = m.groups()
        out.append((date, drive, int(frame), CAMERAS[side or "l"]))
    return out


def frames_by_split(
    root: str | Path, split_files: dict[str, str | Path] | None = None
) -> list[tuple[str, KittiFrame]]:
    """(split, frame) pairs: the frames listed in the split files (a frame missing from the tree
    is an error), or every left-camera frame of every drive as "train" when there are none."""
    root = Path(root)
    if not split_files:
        out: list[tuple[str, KittiFrame]] = []
        for date, drive in find_drives(root):
            if (root / date / drive / "image_02").is_dir():
                out.extend(("train", f) for f in drive_frames(root, date, drive, "02"))
        return out
    cache: dict[tuple[str, str, str], dict[int, KittiFrame]] = {}
    out = []
    for split, file in split_files.items():
        for date, drive, index, cam in read_split_file(file):
            key = (date, drive, cam)
            if key not in cache:
                cache[key] = {int(f.frame): f for f in drive_frames(root, date, drive, cam)}
            frame = cache[key].get(index)
            if frame is None:
                raise KittiError(f"{file}: {date}/{drive} has no frame {index} in image_{cam}")
            out.append((split, frame))
    return out


# --- OXTS: the distance driven between frames --------------------------------------------------

OXTS_FIELDS = 30  # lat lon alt roll pitch yaw vn ve vf vl vu ax ... (the devkit's dataformat.txt)
_OXTS_VELOCITY = slice(8, 11)  # vf, vl, vu: m/s, forward / left / up in the vehicle's frame


def read_timestamps(path: str | Path) -> np.ndarray:
    """A KITTI timestamps.txt (`YYYY-MM-DD HH:MM:SS.fffffffff` per line, line k = file k) ->
    (N,) int64 ns, read as UTC (KITTI writes local time; only differences are used)."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise KittiError(f"{path}: no such timestamps file") from None
    try:
        stamps = np.array([line.strip().replace(" ", "T") for line in lines if line.strip()],
                          dtype="datetime64[ns]")  # fmt: skip
    except ValueError as err:
        raise KittiError(
            f"{path}: expected 'YYYY-MM-DD HH:MM:SS.fffffffff' lines ({err})"
        ) from None
    return stamps.astype(np.int64)


def read_oxts_speed(path: str | Path) -> float:
    """One OXTS packet (oxts/data/<frame>.txt, 30 numbers) -> the vehicle's speed, m/s: the norm
    of its velocity (vf, vl, vu)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise KittiError(f"{path}: no such OXTS packet") from None
    try:
        values = np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise KittiError(f"{path}: expected {OXTS_FIELDS} numbers, found {text[:60]!r}") from None
    if values.size != OXTS_FIELDS:
        raise KittiError(f"{path}: expected {OXTS_FIELDS} numbers, found {values.size}")
    speed = float(np.linalg.norm(values[_OXTS_VELOCITY]))
    if not math.isfinite(speed):
        raise KittiError(f"{path}: velocity {values[_OXTS_VELOCITY].tolist()} is not finite")
    return speed


def drive_travel(drive_dir: str | Path, cam: str = "02") -> dict[str, tuple[float, float]]:
    """{frame stem: (metres driven from the previous frame, to the next one)} for the frames of a
    drive's camera folder, NaN where unknown: the OXTS speed integrated over the camera's
    timestamps (`rig.gnss.travelled_m`, speed linear between packets, no span across a gap of
    more than 3 s). The packets are timed by oxts/timestamps.txt, which holds for the synced
    (one packet per frame) and the unsynced (100 Hz) releases alike. {} when the drive has no
    oxts folder or either timestamps file is missing; a malformed file is a KittiError.

    The pose network's translation is the chord between the frames, this is the arc; at 10 Hz
    on a road's curves they differ by well under a per cent."""
    from rig.nmea import SpeedTrack, travelled_m

    drive_dir = Path(drive_dir)
    oxts_dir, img_dir = drive_dir / "oxts", drive_dir / f"image_{cam}"
    if not (oxts_dir / "timestamps.txt").is_file() or not (img_dir / "timestamps.txt").is_file():
        return {}
    oxts_t = read_timestamps(oxts_dir / "timestamps.txt")
    packets = [(int(p.stem), p) for p in sorted((oxts_dir / "data").glob("*.txt"))
               if p.stem.isdigit() and int(p.stem) < len(oxts_t)]  # fmt: skip
    if len(packets) < 2:
        return {}
    t = oxts_t[[k for k, _ in packets]]
    v = np.array([read_oxts_speed(p) for _, p in packets])
    order = np.argsort(t, kind="stable")
    t, v = t[order], v[order]
    first = np.concatenate([[True], np.diff(t) > 0])  # a repeated time keeps its first packet
    track = SpeedTrack(t[first], v[first])
    cam_t = read_timestamps(img_dir / "timestamps.txt")
    if not len(cam_t):
        return {}
    stems = [p.stem for p in sorted((img_dir / "data").glob("*.png"))]
    idx = np.array([int(s) if s.isdigit() else -1 for s in stems], dtype=np.int64)
    known = (idx >= 0) & (idx < len(cam_t))
    times = np.where(known, cam_t[np.clip(idx, 0, len(cam_t) - 1)], 0)
    step = np.full(max(len(stems) - 1, 0), np.nan)
    both = known[:-1] & known[1:]
    step[both] = travelled_m(track, times[:-1][both], times[1:][both])
    prev = np.concatenate([[np.nan], step])
    nxt = np.concatenate([step, [np.nan]])
    return {s: (float(a), float(b)) for s, a, b in zip(stems, prev, nxt)}


# --- resampling (the paper's four modes) -------------------------------------------------------


def crop_size(K: np.ndarray, width: int, height: int, fov_deg=TELE15_FOV_DEG) -> tuple[int, int]:
    """(width, height) in pixels of the window a LiDAR of field of view `fov_deg` (h, v) covers
    in a pinhole camera K: 2 f tan(fov / 2), at most the image."""
    w = 2.0 * K[0, 0] * math.tan(math.radians(fov_deg[0]) / 2.0)
    h = 2.0 * K[1, 1] * math.tan(math.radians(fov_deg[1]) / 2.0)
    return (max(1, min(width, round(float(w)))), max(1, min(height, round(float(h)))))


def sample_rng(seed: int, key: str) -> np.random.Generator:
    """A Generator that depends only on `seed` and the sample's key (reproducible reruns)."""
    return np.random.default_rng([int(seed), zlib.crc32(key.encode("utf-8"))])


def crop_window(
    mode: str,
    width: int,
    height: int,
    size: tuple[int, int],
    *,
    rng: np.random.Generator | None = None,
    random_shift: float = 0.5,
) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of the resampling window (x1, y1 exclusive) of a mode.

    center / sparse: centred on the image. bottom: centred horizontally, on the bottom edge.
    random: the centred window shifted by up to `random_shift` of the free margin on each axis
    (uniform; 1 reaches the image edges), drawn from `rng`.
    """
    if mode not in MODES:
        raise KittiError(f"unknown resampling mode {mode!r}, expected one of {list(MODES)}")
    cw, ch = size
    x0, y0 = (width - cw) // 2, (height - ch) // 2
    if mode == "bottom":
        y0 = height - ch
    elif mode == "random":
        if rng is None:
            raise KittiError("crop_window: mode 'random' needs an rng")
        if not 0.0 <= random_shift <= 1.0:
            raise KittiError(f"random_shift must be in [0, 1], got {random_shift}")
        mx, my = (width - cw) / 2.0, (height - ch) / 2.0
        x0 = round(float(mx + rng.uniform(-1.0, 1.0) * random_shift * mx))
        y0 = round(float(my + rng.uniform(-1.0, 1.0) * random_shift * my))
        x0, y0 = min(max(x0, 0), width - cw), min(max(y0, 0), height - ch)
    return (x0, y0, x0 + cw, y0 + ch)


def resample(
    depth: np.ndarray, mode: str, window: tuple[int, int, int, int], *, stride: int = 4
) -> np.ndarray:
    """The partial depth of a mode: `depth` (H, W) kept inside the window (on a grid of every
    `stride`-th row and column from its corner for `sparse`), 0 elsewhere."""
    if mode not in MODES:
        raise KittiError(f"unknown resampling mode {mode!r}, expected one of {list(MODES)}")
    if stride < 1:
        raise KittiError(f"sparse stride must be >= 1, got {stride}")
    x0, y0, x1, y1 = window
    out = np.zeros_like(depth, dtype=np.float32)
    s = stride if mode == "sparse" else 1
    out[y0:y1:s, x0:x1:s] = depth[y0:y1:s, x0:x1:s]
    return out
