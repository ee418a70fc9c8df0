"""Reading LVX v1.0 / v1.1 files (layout: `rig.recording.lvx_format`) as a stream.

The reader walks the file a block of frames at a time (`batch_bytes`, ~1 MiB) with seeks and
reads, never holding the whole file, and decodes each block with one `decode_datagrams` call
(`decode_v10` for v1.0 packages). LVX2 (version 2.x) is recognised and refused with a clear error.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from rig.errors import FormatError, PacketError
from rig.livox import (
    DATA_TYPES,
    HEADER_DTYPE,
    HEADER_SIZE,
    PACKET_RECORD,
    PAYLOAD_SIZE_BY_TYPE,
    PROTOCOL_VERSION,
    ImuSamples,
    LidarPoints,
    PacketBatch,
    TimestampType,
    decode_datagrams,
    gather_rows,
    stamps_to_ns,
)
from rig.recording.lvx_format import (
    DEFAULT_FRAME_DURATION_MS,
    DEVICE_V10,
    DEVICE_V11,
    FRAME_V10,
    FRAME_V11,
    MAGIC,
    MAX_FRAME_BYTES,
    PACKAGE_V10_SIZE,
    PUBLIC_HEADER,
    SIGNATURE,
    LvxDevice,
    code_text,
)
from rig.timebase import gps_stamp_valid

BATCH_BYTES = 1 << 20  # frames read and decoded together: ~770 Tele-15 packages


@dataclass(frozen=True)
class LvxFrame:
    """One frame: its index and header offsets, its packets decoded, and each packet's device."""

    index: int  # the header's frame_index
    offset: int  # byte offset of the frame header (its current_offset)
    next_offset: int  # byte offset of the next frame, as the header says
    devices: tuple[LvxDevice, ...]
    batch: PacketBatch
    device_index: np.ndarray  # (P,) uint8, aligned with `batch.packets`


@dataclass(frozen=True)
class LvxPackage:
    """One raw package of an LVX file."""

    device_index: int  # the device it came from
    offset: int  # byte offset of its datagram in the file
    payload: bytes  # the datagram


@dataclass(frozen=True)
class PackageBlock:
    """Packages of a run of frames lying in one buffer read from the file.

    buf: (B,) uint8, the file bytes from `base_offset` on; offsets, lengths: (n,) int64 datagram
    positions in `buf` (after each package's device_index byte); device_index: (n,) uint8;
    frames: (index, header offset, first package, end package) per frame of the block.
    """

    buf: np.ndarray
    base_offset: int
    offsets: np.ndarray
    lengths: np.ndarray
    device_index: np.ndarray
    frames: list[tuple[int, int, int, int]]


def _sizes_list(version_minor: int) -> list[int]:
    """Package payload size (without the device byte) by data type byte; 0 = unknown type."""
    if version_minor == 0:
        return [PACKAGE_V10_SIZE - 1 if dt in DATA_TYPES and dt != 6 else 0 for dt in range(256)]
    return PAYLOAD_SIZE_BY_TYPE.tolist()


class LvxReader:
    """Streaming reader of an LVX v1.0 / v1.1 file.

    strict: raise FormatError naming the byte offset and what was expected vs found on the first
    violation (header, device infos, frame offsets and indices, package device index, data type and
    size) and PacketError on a bad Livox packet; otherwise skip the bad package / frame, count it in
    `bad` (reset at each pass; the header's counts are kept) and go on: after a garbled frame
    header the reader looks for the next plausible one ("resync"), a truncated tail ends the
    pass. point_interval_ns: time between samples; None takes the data type's default.
    batch_bytes: file bytes read and decoded at once.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        strict: bool = True,
        point_interval_ns: int | None = None,
        batch_bytes: int = BATCH_BYTES,
    ) -> None:
        self.path = Path(path)
        self.strict = strict
        self.point_interval_ns = point_interval_ns
        self.batch_bytes = max(int(batch_bytes), 1)  # 1: frame by frame
        self.format = "lvx"
        self.bad: dict[str, int] = {}
        self.skipped: dict[str, int] = {}  # an LVX file holds Livox data only: nothing to skip
        self.file_size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            self._read_header(f)
        self._header_bad = dict(self.bad)  # counted again in every pass

    def _count(self, reason: str, n: int = 1) -> None:
        self.bad[reason] = self.bad.get(reason, 0) + n

    def _fail(self, reason: str, message: str, offset: int) -> None:
        if self.strict:
            raise FormatError(message, offset)
        self._count(reason)

    def _read_header(self, f: BinaryIO) -> None:
        head = f.read(PUBLIC_HEADER.size)
        if len(head) < PUBLIC_HEADER.size:
            raise FormatError(
                f"LVX public header needs {PUBLIC_HEADER.size} bytes, the file has {len(head)}", 0
            )
        signature, v0, v1, v2, v3, magic = PUBLIC_HEADER.unpack(head)
        if signature != SIGNATURE.ljust(16, b"\0"):
            raise FormatError(
                f"LVX signature is {signature.rstrip(bytes(1))!r}, expected b'livox_tech'", 0
            )
        self.version_tuple = (v0, v1, v2, v3)
        self.version = f"{v0}.{v1}.{v2}.{v3}"
        if v0 == 2:
            raise FormatError(
                f"this is an LVX2 file (version {self.version}, Livox Viewer 2, for Mid-360 / "
                "HAP on the SDK-2 protocol); this SDK-1 toolkit reads LVX 1.0 and 1.1 only",
                16,
            )
        if v0 != 1 or v1 not in (0, 1):
            raise FormatError(f"LVX version {self.version}, expected 1.0.0.0 or 1.1.0.0", 16)
        if magic != MAGIC:
            self._fail("magic", f"LVX magic 0x{magic:08X}, expected 0x{MAGIC:08X}", 20)
        self.minor = v1
        if v1 == 1:
            private = f.read(5)
            if len(private) < 5:
                raise FormatError("LVX private header is truncated: expected 5 bytes", 24)
            self.frame_duration_ms, count = struct.unpack("<IB", private)
            device_struct, self._frame_struct = DEVICE_V11, FRAME_V11
        else:
            private = f.read(1)
            if len(private) < 1:
                raise FormatError("LVX private header is truncated: expected 1 byte", 24)
            self.frame_duration_ms, count = DEFAULT_FRAME_DURATION_MS, private[0]
            device_struct, self._frame_struct = DEVICE_V10, FRAME_V10
        if count == 0:
            raise FormatError("LVX device count is 0, expected 1 to 255", 24 + len(private) - 1)
        devices = []
        offset = 24 + len(private)
        for k in range(count):
            raw = f.read(device_struct.size)
            if len(raw) < device_struct.size:
                raise FormatError(
                    f"LVX device info {k} of {count} is truncated: expected {device_struct.size} "
                    f"bytes, got {len(raw)}",
                    offset,
                )
            fields = device_struct.unpack(raw)
            if v1 == 1:
                code, hub, index, dtype, ext, *pose = fields
            else:
                code, hub, index, dtype, *pose = fields
                ext = 0
            if index >= count:
                self._fail(
                    "device_info",
                    f"LVX device info {k} has device index {index}, expected below the device "
                    f"count {count}",
                    offset + 32,
                )
            devices.append(
                LvxDevice(code_text(code), code_text(hub), int(index), int(dtype), bool(ext), *pose)
            )
            offset += device_struct.size
        self.devices = tuple(devices)
        self.data_start = offset
        sizes = _sizes_list(v1)
        self._sizes = np.asarray(sizes, np.int64)  # datagram size by data type byte
        self._steps = [size + 1 if size else 0 for size in sizes]  # package size, 0 unknown

    # -- the block walk

    def blocks(self) -> Iterator[PackageBlock]:
        """Packages of consecutive frames, ~`batch_bytes` of the file at a time, in file order."""
        self.bad = dict(self._header_bad)
        fh = self._frame_struct
        size = self.file_size
        pos, expected = self.data_start, 0
        with open(self.path, "rb", buffering=0) as f:
            while pos < size:
                f.seek(pos)
                data = f.read(min(max(self.batch_bytes, fh.size), size - pos))
                i, resume = 0, None
                offsets: list[np.ndarray] = []
                lengths: list[np.ndarray] = []
                frames: list[tuple[int, int, int, int]] = []
                n_packages = 0
                while pos + i < size:
                    at = pos + i
                    if at + fh.size > size:
                        self._fail(
                            "truncated",
                            f"LVX file is truncated: a {fh.size}-byte frame header at byte {at}, "
                            f"the file has {size - at} bytes left",
                            at,
                        )
                        resume = size
                        break
                    if i + fh.size > len(data):
                        break  # the next window starts here
                    cur, nxt, index = fh.unpack_from(data, i)[:3]
                    problem = self._frame_problem(at, cur, nxt)
                    if problem:
                        reason, message, where = problem
                        self._fail(reason, message, where)
                        resume = self._resync(f, at + 1)
                        break
                    if index != expected:
                        self._fail(
                            "frame_index",
                            f"LVX frame at byte {at} has frame_index {index}, expected {expected}",
                            at + 16,
                        )
                    end = nxt
                    if nxt > size:
                        self._fail(
                            "truncated",
                            f"LVX frame {index} at byte {at} ends at next_offset {nxt}, past the "
                            f"end of the {size}-byte file (truncated)",
                            at + 8,
                        )
                        end = size
                    if end - pos > len(data):
                        if frames:
                            break  # the next window starts with this frame
                        # One frame larger than the window: read the rest of it.
                        f.seek(pos + len(data))
                        data += f.read(end - pos - len(data))
                    self._walk_packages(data, i + fh.size, end - pos, pos, offsets, lengths)
                    frames.append((int(index), at, n_packages, n_packages + len(offsets[-1])))
                    n_packages += len(offsets[-1])
                    expected = index + 1
                    i = end - pos
                if frames:
                    buf = np.frombuffer(data, np.uint8)
                    offs = np.concatenate(offsets)
                    yield PackageBlock(
                        buf, pos, offs, np.concatenate(lengths), buf[offs - 1], frames
                    )
                pos = resume if resume is not None else pos + i

    def _frame_problem(self, at: int, cur: int, nxt: int) -> tuple[str, str, int] | None:
        """(reason, message, offset) when a frame header's offsets are impossible."""
        fh = self._frame_struct.size
        if cur != at:
            return (
                "frame",
                f"LVX frame header at byte {at} has current_offset {cur}, expected {at}"
                + (" (the data start)" if at == self.data_start else ""),
                at,
            )
        if nxt < cur + fh:
            return (
                "frame",
                f"LVX frame at byte {at} has next_offset {nxt}, expected at least {cur + fh} "
                f"(current_offset + the {fh}-byte frame header)",
                at + 8,
            )
        if nxt - cur > MAX_FRAME_BYTES:
            return (
                "frame",
                f"LVX frame at byte {at} has next_offset {nxt}: a frame of {nxt - cur} bytes, "
                f"expected at most {MAX_FRAME_BYTES}",
                at + 8,
            )
        return None

    def _resync(self, f: BinaryIO, start: int) -> int:
        """Lenient mode: the next byte offset q >= start holding a plausible frame header
        (current_offset == q, a next_offset after its header), or the file size if none."""
        fh = self._frame_struct.size
        q = start
        while q + fh <= self.file_size:
            f.seek(q)
            data = f.read(min(max(self.batch_bytes, 1 << 16), self.file_size - q))
            if len(data) < fh:
                break
            view = np.ndarray(shape=(len(data) - 7,), dtype="<u8", buffer=data, strides=(1,))
            hits = np.flatnonzero(view == np.arange(q, q + len(view), dtype=np.uint64))
            for h in hits.tolist():
                if h + 16 <= len(data):
                    nxt = int(np.frombuffer(data, "<u8", 1, h + 8)[0])
                    if q + h + fh <= nxt:
                        self._count("resync")
                        return q + h
            if q + len(data) >= self.file_size:
                break
            q += len(data) - 15
        return self.file_size

    def _walk_packages(
        self,
        data: bytes,
        start: int,
        end: int,
        pos: int,
        offsets: list[np.ndarray],
        lengths: list[np.ndarray],
    ) -> None:
        """Append the datagram offsets and lengths (arrays) of the packages in data[start:end].

        Only the chain of package sizes is followed in Python; the checks are vectorised."""
        steps = self._steps
        found: list[int] = []
        append = found.append
        p = start
        try:
            while p < end:
                step = steps[data[p + 10]]
                if not step:
                    break
                append(p)
                p += step
        except IndexError:
            pass  # the frame ends inside a package header
        if p > end:  # the last package runs past the end of its frame
            p = found.pop()
        at = np.asarray(found, np.int64)
        arr = np.frombuffer(data, np.uint8)
        count = len(self.devices)
        dev_bad = arr[at] >= count
        if dev_bad.any():
            k = int(at[np.flatnonzero(dev_bad)[0]])
            self._fail(
                "device_index",
                f"LVX package has device index {data[k]}, expected below the device count {count}",
                pos + k,
            )
            self._count("device_index", int(dev_bad.sum()) - 1)
            at = at[~dev_bad]
        if p < end:
            left = end - p
            dt = data[p + 10] if left > 10 else None
            if dt is not None and not steps[dt]:
                self._fail(
                    "data_type",
                    f"LVX package has data type {dt}, expected "
                    + ("0 to 8" if self.minor else "a point type 0-5, 7, 8 (v1.0)"),
                    pos + p + 10,
                )
            else:
                need = f"{steps[dt]} bytes" if dt is not None else f"at least {1 + HEADER_SIZE}"
                self._fail(
                    "package",
                    f"LVX package needs {need}, its frame has {left} bytes left",
                    pos + p,
                )
        offsets.append(at + 1)
        lengths.append(self._sizes[arr[at + 10]])

    # -- decoding

    def decode_block(self, block: PackageBlock, sel: slice | None = None) -> PacketBatch:
        """Decode the packages of a block (or `sel` of them) with one decoder call."""
        offsets = block.offsets if sel is None else block.offsets[sel]
        lengths = block.lengths if sel is None else block.lengths[sel]
        if self.minor == 0:
            return decode_v10(
                block.buf,
                offsets,
                strict=self.strict,
                base_offset=block.base_offset,
                point_interval_ns=self.point_interval_ns,
            )
        return decode_datagrams(
            block.buf,
            offsets,
            lengths,
            strict=self.strict,
            base_offset=block.base_offset,
            point_interval_ns=self.point_interval_ns,
        )

    def chunks(self) -> Iterator[PacketBatch]:
        """Decoded packets, one `PacketBatch` per block of frames, in file order.

        Bad packets counted by the decoder are in each batch's `bad`; `self.bad` holds the
        container's (frames, packages)."""
        for block in self.blocks():
            yield self.decode_block(block)

    def frames(self) -> Iterator[LvxFrame]:
        """Frames one by one: index, header offsets, device infos, decoded packets."""
        fh = self._frame_struct
        for block in self.blocks():
            for index, at, lo, hi in block.frames:
                batch = self.decode_block(block, slice(lo, hi))
                nxt = fh.unpack_from(block.buf.data, at - block.base_offset)[1]
                yield LvxFrame(
                    index, at, int(nxt), self.devices, batch, _good_devices(block, lo, hi, batch)
                )

    def packages(self) -> Iterator[LvxPackage]:
        """Raw packages (device index, datagram offset in the file, datagram bytes)."""
        for block in self.blocks():
            raw = block.buf
            for off, n, dev in zip(
                block.offsets.tolist(), block.lengths.tolist(), block.device_index.tolist()
            ):
                yield LvxPackage(dev, block.base_offset + off, bytes(raw[off : off + n]))


def _good_devices(block: PackageBlock, lo: int, hi: int, batch: PacketBatch) -> np.ndarray:
    """Device index of each packet that survived decoding (lenient decoding drops bad ones)."""
    offsets = block.offsets[lo:hi] + block.base_offset
    keep = np.isin(offsets, batch.packets["offset"])
    return block.device_index[lo:hi][keep]


# --- v1.0 packages -------------------------------------------------------------------------------

_V10_POINT = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("reflectivity", "u1")])
V10_PACKET = np.dtype([*HEADER_DTYPE.descr, ("points", _V10_POINT, (100,))])
assert V10_PACKET.itemsize == PACKAGE_V10_SIZE - 1


def decode_v10(
    buf: np.ndarray,
    offsets: np.ndarray,
    *,
    strict: bool = True,
    base_offset: int = 0,
    point_interval_ns: int | None = None,
) -> PacketBatch:
    """Decode LVX v1.0 packages (100 float32 points in metres + reflectivity each) at `offsets`.

    Checked like datagrams: protocol version 5, a point data type, a valid timestamp type. Points
    with (0, 0, 0) or a non-finite coordinate are flagged invalid. tag and return_index are 0.
    """
    raw = np.asarray(buf).reshape(-1).view(np.uint8)
    offsets = np.asarray(offsets, np.int64)
    size = V10_PACKET.itemsize
    if len(offsets) and (offsets.min() < 0 or int(offsets.max()) + size > raw.size):
        raise PacketError(f"v1.0 package extends past the end of its {raw.size}-byte buffer")
    pk = gather_rows(raw, offsets, size).view(V10_PACKET).reshape(-1)
    tt, dt = pk["timestamp_type"], pk["data_type"]
    checks = [
        ("version", pk["version"] != PROTOCOL_VERSION, "Livox packet version {v}, expected 5"),
        (
            "data_type",
            (dt == 6) | (dt > 8),
            "LVX v1.0 package data type {d}, expected a point type 0-5, 7, 8",
        ),
        (
            "timestamp",
            (tt == TimestampType.RESERVED)
            | (tt > 4)
            | ((tt == TimestampType.GPS) & ~gps_stamp_valid(pk["timestamp"])),
            "Livox timestamp type {t} with stamp 0x{s:016x} is not a valid time",
        ),
    ]
    good = np.ones(len(pk), bool)
    bad: dict[str, int] = {}
    for reason, mask, message in checks:
        mask = mask & good
        if mask.any():
            k = int(np.flatnonzero(mask)[0])
            if strict:
                raise PacketError(
                    message.format(
                        v=int(pk["version"][k]),
                        d=int(dt[k]),
                        t=int(tt[k]),
                        s=int(pk["timestamp"][k]),
                    ),
                    base_offset + int(offsets[k]),
                )
            bad[reason] = int(mask.sum())
            good &= ~mask
    pk, offsets = pk[good], offsets[good]
    n = len(pk)
    packets = np.zeros(n, PACKET_RECORD)
    packets["offset"] = offsets + base_offset
    for name in ("slot", "id", "status", "timestamp_type", "data_type"):
        packets[name] = pk[name]
    stamps = stamps_to_ns(pk["timestamp"], pk["timestamp_type"])
    packets["timestamp_ns"] = stamps
    pts = pk["points"]
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=-1).reshape(-1, 3).astype(np.float32)
    valid = np.isfinite(xyz).all(axis=1) & (xyz != 0).any(axis=1)
    xyz[~valid] = 0.0
    interval = np.array(
        [DATA_TYPES[int(d)].point_interval_ns if d in DATA_TYPES else 0 for d in range(9)]
    )
    step = (
        interval[np.minimum(pk["data_type"], 8)]
        if point_interval_ns is None
        else np.full(n, point_interval_ns)
    )
    t = stamps[:, None] + np.arange(100, dtype=np.int64)[None, :] * step[:, None]
    points = LidarPoints(
        xyz,
        pts["reflectivity"].reshape(-1).copy(),
        np.zeros(n * 100, np.uint8),
        np.zeros(n * 100, np.uint8),
        t.reshape(-1),
        valid,
    )
    return PacketBatch(points, ImuSamples.empty(), packets, bad)
