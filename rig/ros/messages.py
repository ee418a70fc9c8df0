"""The sensor messages the toolkit reads and writes, between decoded message values (the nested
dicts of `rig.ros.codec`) and the toolkit's arrays.

Points (`LidarPoints`, metres, LiDAR frame):
  livox_ros_driver(2)/CustomMsg: per-point time = timebase + offset_time (ns); reflectivity,
    tag; `line` is not kept (SDK-1 packets do not say which laser fired; written as 0).
  sensor_msgs/PointCloud2: x, y, z; reflectivity from `reflectivity` or `intensity` (rounded,
    clipped to 0-255); `tag` where present. Per-point time from `offset_time` (ns after the
    header stamp, as the toolkit writes it) or `timestamp` (absolute: ns when above 1e15, else
    seconds; livox_ros_driver2's field), else the header stamp for every point (`POINT_TIMES`).
  In both, a point at (0, 0, 0) or with a non-finite coordinate is a no-return slot (`valid`
  False, xyz 0), and `return_index` is the point's place among consecutive points of one time.
IMU: sensor_msgs/Imu angular_velocity (rad/s) and linear_acceleration, in g as the Livox drivers
  write it (their field says m/s^2 but holds the sensor's g); the header stamp.
Images: sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8, mono16, bayer_{rggb,bggr,gbrg,grbg}8
  and 16) and CompressedImage (jpeg, png; a "bayer_xxxx8; ..." format is demosaiced) -> (H, W, 3)
  RGB or (H, W) grey, uint8 / uint16, as `rig.frames.read_image` gives.
GNSS: sensor_msgs/NavSatFix (header stamp, degrees, status) and nmea_msgs/Sentence (the text).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from rig.errors import CameraError, FormatError
from rig.livox import ImuSamples, LidarPoints

NS = 1_000_000_000
FRAME_ID = "livox_frame"  # the Livox drivers' frame name

# The per-point time a point message gave (the lead-inspect summary reports it).
POINT_TIMES = ("timebase + offset_time", "offset_time", "timestamp", "header stamp")
_MAX_STAMP_NS = 1 << 62  # ns: year 2116; leaves int64 room for offsets added to a stamp
_MAX_IMU = 1e6  # rad/s or g: far beyond any IMU, and inside float32


def stamp_ns(header: dict[str, Any]) -> int:
    """A std_msgs/Header's stamp as integer ns."""
    stamp = header["stamp"]
    return int(stamp["sec"]) * NS + int(stamp["nanosec"])


def header(t_ns: int, frame_id: str, ros1: bool, seq: int = 0) -> dict[str, Any]:
    """A std_msgs/Header value for `Codec.encode` (ROS 1's has a seq)."""
    sec, nsec = divmod(int(t_ns), NS)
    out: dict[str, Any] = {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame_id}
    return {"seq": seq, **out} if ros1 else out


# --- points --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PointMessage:
    """One point message: its header stamp, points, the Livox lidar_id (0 for PointCloud2) and
    where its per-point times came from (one of `POINT_TIMES`)."""

    stamp_ns: int
    points: LidarPoints
    lidar_id: int
    point_times: str


def _points(
    xyz: np.ndarray, reflectivity: np.ndarray, tag: np.ndarray, t: np.ndarray
) -> LidarPoints:
    xyz = np.ascontiguousarray(xyz, np.float32)
    # A point is a return unless all three coordinates are +-0 (bit-wise, one pass per column
    # rather than a slow axis-1 reduction) or one is not finite.
    bits = xyz.view(np.int32)
    nonzero = bits[:, 0] | bits[:, 1]
    nonzero |= bits[:, 2]
    nonzero &= 0x7FFFFFFF
    valid = nonzero != 0
    if not np.isfinite(xyz.sum(dtype=np.float64)):
        valid &= np.isfinite(xyz).all(axis=1)
    if not valid.all():
        xyz = xyz.copy()
        xyz[~valid] = 0.0
    return LidarPoints(xyz, reflectivity, tag, return_index(t), t, valid)


def return_index(t: np.ndarray) -> np.ndarray:
    """(N,) uint8: each point's place in its run of consecutive points with one time (the returns
    of one firing share their time); 0 for single-return data."""
    n = len(t)
    if n == 0:
        return np.zeros(0, np.uint8)
    starts = np.ones(n, bool)
    starts[1:] = t[1:] != t[:-1]
    if starts.all():
        return np.zeros(n, np.uint8)
    first = np.maximum.accumulate(np.where(starts, np.arange(n), 0))
    return np.minimum(np.arange(n) - first, 255).astype(np.uint8)


def custom_points(value: dict[str, Any]) -> PointMessage:
    """A CustomMsg's points; FormatError when point_num disagrees with the points it holds."""
    pts = value["points"]
    if not isinstance(pts, np.ndarray) or pts.dtype.names is None:
        raise FormatError("CustomMsg points are not a sequence of plain CustomPoint records")
    if int(value["point_num"]) != len(pts):
        raise FormatError(
            f"CustomMsg says point_num {int(value['point_num'])}, holds {len(pts)} points"
        )
    names = pts.dtype.names or ()
    missing = [k for k in ("offset_time", "x", "y", "z", "reflectivity", "tag") if k not in names]
    if missing:
        raise FormatError(f"CustomPoint lacks the fields {missing}")
    xyz = np.empty((len(pts), 3), np.float32)
    for i, c in enumerate("xyz"):
        xyz[:, i] = pts[c]
    timebase = int(value["timebase"])
    if not 0 <= timebase < _MAX_STAMP_NS:
        raise FormatError(f"CustomMsg timebase {timebase} ns is beyond any clock (2^62 ns)")
    t = np.int64(timebase) + pts["offset_time"].astype(np.int64)
    refl = pts["reflectivity"].astype(np.uint8)
    tag = pts["tag"].astype(np.uint8)
    return PointMessage(
        stamp_ns(value["header"]), _points(xyz, refl, tag, t), int(value["lidar_id"]),
        POINT_TIMES[0],
    )  # fmt: skip


# sensor_msgs/PointField datatypes
_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
POINTFIELD_CODES = {v: k for k, v in _FIELD_TYPES.items()}
_ABSOLUTE_NS = 1e15  # a `timestamp` above this is ns since the epoch, below it seconds


def cloud_records(value: dict[str, Any]) -> np.ndarray:
    """A PointCloud2's points as one (height * width,) numpy record array of its fields;
    FormatError when the fields, steps and data disagree."""
    h, w = int(value["height"]), int(value["width"])
    step, row = int(value["point_step"]), int(value["row_step"])
    data = value["data"]
    order = ">" if value["is_bigendian"] else "<"
    names, formats, offsets = [], [], []
    for f in value["fields"]:
        kind = _FIELD_TYPES.get(int(f["datatype"]))
        if kind is None:
            raise FormatError(f"PointCloud2 field {f['name']!r}: unknown datatype {f['datatype']}")
        count = max(int(f["count"]), 1)
        dt = np.dtype(order + kind) if kind[1] != "1" else np.dtype(kind)
        if int(f["offset"]) + dt.itemsize * count > step:
            raise FormatError(
                f"PointCloud2 field {f['name']!r} at byte {f['offset']} runs past the "
                f"{step}-byte point_step"
            )
        if f["name"] in names:
            raise FormatError(f"PointCloud2 lists the field {f['name']!r} twice")
        names.append(f["name"])
        formats.append(dt if count == 1 else (dt, (count,)))
        offsets.append(int(f["offset"]))
    if w and h and (step <= 0 or row < w * step):
        raise FormatError(f"PointCloud2 row_step {row} is less than width {w} x point_step {step}")
    if len(data) < row * h:
        raise FormatError(
            f"PointCloud2 of {h} x {w} points needs {row * h} data bytes, holds {len(data)}"
        )
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    if h * w == 0:
        return np.zeros(0, dtype)
    buf = np.ascontiguousarray(data, np.uint8)
    return np.ndarray((h, w), dtype, buf, 0, (row, step)).reshape(-1)


def cloud_points(value: dict[str, Any]) -> PointMessage:
    """A PointCloud2's points (see the module docstring for the fields it reads)."""
    rec = cloud_records(value)
    names = rec.dtype.names or ()
    scalars = ("x", "y", "z", "reflectivity", "intensity", "tag", "offset_time", "timestamp")
    for name in scalars:
        if name in names and rec[name].ndim != 1:
            raise FormatError(f"PointCloud2 field {name!r} has count > 1 (one value a point)")
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise FormatError(f"PointCloud2 has no {', '.join(missing)} field (fields: {list(names)})")
    n = len(rec)
    xyz = np.empty((n, 3), np.float32)
    for i, c in enumerate("xyz"):
        xyz[:, i] = rec[c]
    source = "reflectivity" if "reflectivity" in names else "intensity"
    if source in names:
        raw = np.nan_to_num(rec[source].astype(np.float64), nan=0.0)
        refl = np.clip(np.rint(raw), 0, 255).astype(np.uint8)
    else:
        refl = np.zeros(n, np.uint8)
    tag = rec["tag"].astype(np.uint8) if "tag" in names else np.zeros(n, np.uint8)
    t0 = stamp_ns(value["header"])
    if "offset_time" in names:
        t, how = t0 + rec["offset_time"].astype(np.int64), POINT_TIMES[1]
    elif "timestamp" in names:
        ts = rec["timestamp"].astype(np.float64)
        if n and not np.isfinite(ts).all():
            raise FormatError("PointCloud2 `timestamp` field holds non-finite times")
        scale = 1.0 if n and float(np.abs(ts).max()) > _ABSOLUTE_NS else 1e9
        if n and not (np.abs(ts * scale) < _MAX_STAMP_NS).all():
            raise FormatError("PointCloud2 `timestamp` field holds times beyond any clock")
        t, how = np.rint(ts * scale).astype(np.int64), POINT_TIMES[2]
    else:
        t, how = np.full(n, t0, np.int64), POINT_TIMES[3]
    return PointMessage(t0, _points(xyz, refl, tag, t), 0, how)


def _frame_offsets(points: LidarPoints, kind: str) -> tuple[int, np.ndarray]:
    """(the first point's time ns, (N,) each point's ns after it); FormatError when a point is
    before the first or beyond a u32 offset (4.29 s)."""
    base = int(points.timestamp_ns[0]) if len(points) else 0
    offset = points.timestamp_ns - base
    if len(points) and (offset.min() < 0 or offset.max() > 0xFFFFFFFF):
        raise FormatError(f"a {kind} holds points within 4.29 s after its first one, in time order")
    return base, offset


def custom_msg(
    points: LidarPoints, ros1: bool, seq: int = 0, lidar_id: int = 0, frame_id: str = FRAME_ID
) -> dict[str, Any]:
    """The CustomMsg of a frame of points (time order kept): timebase = the first point's time,
    header stamp = timebase, line 0."""
    n = len(points)
    base, offset = _frame_offsets(points, "CustomMsg")
    rec = np.zeros(n, [("offset_time", "<u4"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                       ("reflectivity", "u1"), ("tag", "u1"), ("line", "u1")])  # fmt: skip
    rec["offset_time"] = offset
    for i, c in enumerate("xyz"):
        rec[c] = points.xyz[:, i]
    rec["reflectivity"], rec["tag"] = points.reflectivity, points.tag
    return {
        "header": header(base, frame_id, ros1, seq),
        "timebase": base,
        "point_num": n,
        "lidar_id": lidar_id,
        "rsvd": np.zeros(3, np.uint8),
        "points": rec,
    }


# The PointCloud2 layout the toolkit writes: livox_ros_driver's x y z intensity tag line, plus
# offset_time (u32 ns after the header stamp) so that every point keeps its exact time.
CLOUD_POINT = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "offset_time", "tag", "line"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "u1", "u1"],
        "offsets": [0, 4, 8, 12, 16, 20, 21],
        "itemsize": 24,
    }
)


def pointcloud2_msg(
    points: LidarPoints, ros1: bool, seq: int = 0, frame_id: str = FRAME_ID
) -> dict[str, Any]:
    """The PointCloud2 of a frame of points (1 x N, unordered): header stamp = the first point's
    time, `offset_time` per point, intensity = reflectivity."""
    n = len(points)
    base, offset = _frame_offsets(points, "PointCloud2")
    rec = np.zeros(n, CLOUD_POINT)
    for i, c in enumerate("xyz"):
        rec[c] = points.xyz[:, i]
    rec["intensity"], rec["tag"], rec["offset_time"] = points.reflectivity, points.tag, offset
    fields = [
        {"name": name, "offset": CLOUD_POINT.fields[name][1],  # type: ignore[index]
         "datatype": POINTFIELD_CODES[CLOUD_POINT.fields[name][0].str.lstrip("<|")],  # type: ignore[index]
         "count": 1}
        for name in CLOUD_POINT.names or ()
    ]  # fmt: skip
    return {
        "header": header(base, frame_id, ros1, seq),
        "height": 1,
        "width": n,
        "fields": fields,
        "is_bigendian": False,
        "point_step": CLOUD_POINT.itemsize,
        "row_step": CLOUD_POINT.itemsize * n,
        "data": rec.view(np.uint8),
        "is_dense": bool(points.valid.all()),
    }


# --- IMU -----------------------------------------------------------------------------------------


def imu_sample(value: dict[str, Any]) -> tuple[int, list[float], list[float]]:
    """(stamp ns, gyro rad/s, acc g) of a sensor_msgs/Imu."""
    w, a = value["angular_velocity"], value["linear_acceleration"]
    gyro, acc = [w["x"], w["y"], w["z"]], [a["x"], a["y"], a["z"]]
    if not all(abs(v) < _MAX_IMU for v in gyro + acc):  # NaN fails too
        raise FormatError(f"Imu values beyond any sensor: gyro {gyro}, acc {acc}")
    return stamp_ns(value["header"]), gyro, acc


def imu_batch(samples: list[tuple[int, list[float], list[float]]]) -> ImuSamples:
    if not samples:
        return ImuSamples.empty()
    return ImuSamples(
        np.array([s[0] for s in samples], np.int64),
        np.array([s[1] for s in samples], np.float32).reshape(-1, 3),
        np.array([s[2] for s in samples], np.float32).reshape(-1, 3),
    )


def imu_msg(
    t_ns: int, gyro: np.ndarray, acc: np.ndarray, ros1: bool, seq: int = 0,
    frame_id: str = FRAME_ID,
) -> dict[str, Any]:  # fmt: skip
    """A sensor_msgs/Imu of one Livox IMU sample (acc in g, as the Livox drivers write it; no
    orientation: covariance[0] = -1)."""
    g, a = (float(v) for v in gyro), (float(v) for v in acc)
    cov = np.zeros(9)
    return {
        "header": header(t_ns, frame_id, ros1, seq),
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        "orientation_covariance": np.array([-1.0, *cov[1:]]),
        "angular_velocity": dict(zip("xyz", g)),
        "angular_velocity_covariance": cov,
        "linear_acceleration": dict(zip("xyz", a)),
        "linear_acceleration_covariance": cov,
    }


# --- images --------------------------------------------------------------------------------------

# encoding -> (channels, dtype, Bayer pattern)
IMAGE_ENCODINGS: dict[str, tuple[int, str, str | None]] = {
    "rgb8": (3, "u1", None),
    "bgr8": (3, "u1", None),
    "rgba8": (4, "u1", None),
    "bgra8": (4, "u1", None),
    "mono8": (1, "u1", None),
    "mono16": (1, "u2", None),
    **{f"bayer_{k}8": (1, "u1", p) for k, p in
       (("rggb", "RG"), ("bggr", "BG"), ("gbrg", "GB"), ("grbg", "GR"))},
    **{f"bayer_{k}16": (1, "u2", p) for k, p in
       (("rggb", "RG"), ("bggr", "BG"), ("gbrg", "GB"), ("grbg", "GR"))},
}  # fmt: skip
BAYER_ENCODINGS = {p: f"bayer_{k}" for k, p in (("rggb", "RG"), ("bggr", "BG"),
                                                  ("gbrg", "GB"), ("grbg", "GR"))}  # fmt: skip


def _pattern(encoded: str | None, given: str | None, what: str) -> str | None:
    """The Bayer pattern to demosaic with: the message's own, or rig.yaml's for mono images."""
    if encoded is not None and given is not None and encoded != given:
        raise CameraError(f"{what}: the image says Bayer {encoded}, camera.bayer says {given}")
    return encoded or given


def image_pixels(
    value: dict[str, Any], bayer: str | None = None, what: str = "image"
) -> np.ndarray:
    """A sensor_msgs/Image's pixels; `bayer` demosaics mono images (a mosaic published as
    mono8/mono16). CameraError for an unknown encoding or a size that disagrees with it."""
    enc = str(value["encoding"]).lower()
    if enc not in IMAGE_ENCODINGS:
        raise CameraError(f"{what}: unsupported encoding {value['encoding']!r} "
                          f"(expected one of {', '.join(IMAGE_ENCODINGS)})")  # fmt: skip
    channels, kind, pattern = IMAGE_ENCODINGS[enc]
    h, w, step = int(value["height"]), int(value["width"]), int(value["step"])
    dtype = np.dtype((">" if value["is_bigendian"] else "<") + kind)
    row = w * channels * dtype.itemsize
    data = value["data"]
    if h <= 0 or w <= 0 or step < row or len(data) < step * h:
        raise CameraError(
            f"{what}: a {w}x{h} {enc} image needs rows of {row} bytes (step {step}) and "
            f"{step * h} bytes, the message holds {len(data)}"
        )
    buf = np.ascontiguousarray(data, np.uint8)
    img = np.ndarray((h, w, channels), dtype, buf, 0, (step, channels * dtype.itemsize,
                                                        dtype.itemsize))  # fmt: skip
    img = img.astype(np.dtype(kind), copy=True)
    if enc.startswith("bgr"):
        img = img[:, :, 2::-1]
    elif channels == 4:
        img = img[:, :, :3]
    if channels == 1:
        img = img[:, :, 0]
        pattern = _pattern(pattern, bayer, what)
        if pattern is not None:
            from rig.frames import demosaic  # OpenCV: only where images are read

            return demosaic(np.ascontiguousarray(img), pattern)
    elif bayer is not None:
        raise CameraError(f"{what}: camera.bayer is {bayer} but the image is {enc}")
    return np.ascontiguousarray(img)


def compressed_pixels(
    value: dict[str, Any], bayer: str | None = None, what: str = "image"
) -> np.ndarray:
    """A sensor_msgs/CompressedImage's pixels (jpeg or png; image_transport's "ENC; png
    compressed ..." formats too). CameraError for another format or undecodable data."""
    fmt = str(value["format"]).lower()
    if "compresseddepth" in fmt or not any(k in fmt for k in ("jpeg", "jpg", "png")):
        raise CameraError(f"{what}: unsupported CompressedImage format {value['format']!r} "
                          "(expected jpeg or png)")  # fmt: skip
    encoded = fmt.split(";")[0].strip()
    pattern = IMAGE_ENCODINGS[encoded][2] if encoded in IMAGE_ENCODINGS else None
    pattern = _pattern(pattern, bayer, what)
    from rig.frames import decode_image  # OpenCV: only where images are read

    return decode_image(bytes(np.asarray(value["data"], np.uint8)), what, pattern)


def image_msg(
    t_ns: int, image: np.ndarray, ros1: bool, bayer: str | None = None, seq: int = 0,
    frame_id: str = "camera",
) -> dict[str, Any]:  # fmt: skip
    """A sensor_msgs/Image of an (H, W, 3) RGB or (H, W) image, uint8/uint16; `bayer` marks a
    single-channel image as a mosaic of that pattern (bayer_xxxx8 / 16)."""
    img = np.ascontiguousarray(image)
    if img.dtype not in (np.uint8, np.uint16) or img.ndim not in (2, 3):
        raise CameraError(
            f"expected an (H, W[, 3]) uint8/uint16 image, got {img.dtype} {img.shape}"
        )
    bits = "8" if img.dtype == np.uint8 else "16"
    if img.ndim == 3:
        if img.shape[2] != 3 or bits != "8":
            raise CameraError(f"expected an 8-bit RGB image (H, W, 3), got {img.dtype} {img.shape}")
        enc = "rgb8"
    else:
        enc = f"{BAYER_ENCODINGS[bayer]}{bits}" if bayer else f"mono{bits}"
    h, w = img.shape[:2]
    return {
        "header": header(t_ns, frame_id, ros1, seq),
        "height": h,
        "width": w,
        "encoding": enc,
        "is_bigendian": 0,
        "step": img.strides[0],
        "data": img.astype(img.dtype.newbyteorder("<"), copy=False).reshape(-1).view(np.uint8),
    }


# --- GNSS ----------------------------------------------------------------------------------------


def navsat_fix(value: dict[str, Any]) -> tuple[int, float, float, bool]:
    """(stamp ns, latitude deg, longitude deg, has a fix) of a sensor_msgs/NavSatFix."""
    ok = int(value["status"]["status"]) >= 0
    lat, lon = float(value["latitude"]), float(value["longitude"])
    ok = ok and np.isfinite(lat) and np.isfinite(lon)
    return stamp_ns(value["header"]), lat, lon, bool(ok)


def sentence_msg(t_ns: int, text: str, ros1: bool, seq: int = 0) -> dict[str, Any]:
    """An nmea_msgs/Sentence."""
    return {"header": header(t_ns, "gnss", ros1, seq), "sentence": text}
