"""Writing Livox datagrams into an LVX v1.1 file, cut into frames by their packet stamps."""

from __future__ import annotations

import itertools
import os
import struct
from collections.abc import Sequence

import numpy as np

from rig.errors import FormatError, PacketError
from rig.livox import HEADER_DTYPE, HEADER_SIZE, PAYLOAD_SIZE_BY_TYPE, gather_rows, stamps_to_ns
from rig.recording.batches import FrameCut, frame_starts
from rig.recording.datagrams import (
    DatagramFile,
    check_inside,
    datagram_arrays,
    datagram_buffer,
    prefixed_datagrams,
)
from rig.recording.lvx_format import (
    DEFAULT_FRAME_DURATION_MS,
    FRAME_V11,
    MAGIC,
    PUBLIC_HEADER,
    SIGNATURE,
    LvxDevice,
)

MAX_FRAME_PACKAGES = 8192  # the writer's cap on one frame, whatever the packet stamps say


class LvxWriter(DatagramFile):
    """Write Livox datagrams into an LVX v1.1 file, cut into frames of `frame_duration_ms`.

    Packages go into frames by their packet header stamp (`rig.livox.stamps_to_ns`), in the order
    given (see `rig.recording.batches.frame_starts` for the cut). Point and IMU packets alike;
    each payload must be a whole datagram of its data type. The file is written under a temporary
    name and renamed on close (removed on error). Use as a context manager.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        devices: list[LvxDevice],
        frame_duration_ms: int = DEFAULT_FRAME_DURATION_MS,
    ) -> None:
        devices = list(devices)
        if not 1 <= len(devices) <= 255:
            raise FormatError(f"an LVX file needs 1 to 255 devices, got {len(devices)}")
        indices = sorted(int(d.device_index) for d in devices)
        if indices != list(range(len(devices))):
            raise FormatError(
                f"LVX device indices must be 0 to {len(devices) - 1}, each once, got {indices}"
            )
        if not 1 <= int(frame_duration_ms) < 1 << 32:
            raise FormatError(f"LVX frame duration must be >= 1 ms, got {frame_duration_ms}")
        super().__init__(path)
        self.devices = tuple(devices)
        self.frame_duration_ms = int(frame_duration_ms)
        self._duration_ns = self.frame_duration_ms * 1_000_000
        header = PUBLIC_HEADER.pack(SIGNATURE, 1, 1, 0, 0, MAGIC)
        header += struct.pack("<IB", self.frame_duration_ms, len(devices))
        header += b"".join(d.pack() for d in sorted(devices, key=lambda d: d.device_index))
        self._write(header)
        self._position = len(header)
        self.frames = 0
        self._frame_parts: list[bytes] = []
        self._frame_size = 0
        self._cut = FrameCut()

    def write(self, payload: bytes, device_index: int = 0) -> None:
        """Append one datagram (point or IMU) of device `device_index`."""
        payload = bytes(payload)
        self.write_datagrams(payload, np.array([0]), np.array([len(payload)]), device_index)

    def write_many(self, rows_or_list: np.ndarray | Sequence[bytes], device_index: int = 0) -> None:
        """Append datagrams: an (n, size) uint8 array or a sequence of bytes, in order."""
        buf, offsets, lengths = datagram_buffer(rows_or_list)
        self.write_datagrams(buf, offsets, lengths, device_index)

    def write_datagrams(
        self,
        buf: bytes | np.ndarray,
        offsets: np.ndarray,
        lengths: np.ndarray,
        device_index: int | np.ndarray = 0,
    ) -> None:
        """Append `buf[offsets[i] : offsets[i] + lengths[i]]` (vectorised core).

        device_index: one index for all, or (n,) per datagram.
        """
        raw, offsets, lengths = datagram_arrays(buf, offsets, lengths)
        n = len(offsets)
        if not n:
            return
        if len(lengths) != n:
            raise PacketError(f"expected one length per datagram, got {n} and {len(lengths)}")
        devices = np.broadcast_to(np.asarray(device_index, np.int64), (n,))
        if devices.min() < 0 or devices.max() >= len(self.devices):
            raise FormatError(
                f"LVX device index must be 0 to {len(self.devices) - 1}, got {int(devices.max())}"
            )
        check_inside(raw, offsets, lengths)
        short = np.flatnonzero(lengths < HEADER_SIZE)
        if len(short):
            k = int(short[0])
            raise PacketError(
                f"datagram {k} of {int(lengths[k])} bytes is shorter than the 18-byte Livox header"
            )
        hdr = gather_rows(raw, offsets, HEADER_SIZE).view(HEADER_DTYPE).reshape(-1)
        expected = PAYLOAD_SIZE_BY_TYPE[hdr["data_type"]]
        wrong = np.flatnonzero(expected != lengths)
        if len(wrong):
            k = int(wrong[0])
            dt = int(hdr["data_type"][k])
            if expected[k] == 0:
                raise PacketError(f"datagram {k} has unknown Livox data type {dt}, expected 0 to 8")
            raise PacketError(
                f"Livox data type {dt} needs a {int(expected[k])}-byte datagram, "
                f"datagram {k} has {int(lengths[k])} bytes"
            )
        stamps = stamps_to_ns(hdr["timestamp"], hdr["timestamp_type"])
        starts = frame_starts(stamps, self._duration_ns, self._cut, MAX_FRAME_PACKAGES)
        opens = set(starts.tolist())
        for lo, hi in itertools.pairwise(sorted({0, n, *opens})):
            if lo in opens:
                self._flush()
            # A package is the device index byte, then the datagram.
            prefix = devices[lo:hi].astype(np.uint8).reshape(-1, 1)
            part = prefixed_datagrams(prefix, raw, offsets[lo:hi], lengths[lo:hi]).tobytes()
            self._frame_parts.append(part)
            self._frame_size += len(part)
        self.count += n

    def _flush(self) -> None:
        """Write the open frame: its header, then its packages."""
        if not self._frame_parts:
            return
        cur = self._position
        nxt = cur + FRAME_V11.size + self._frame_size
        self._write(FRAME_V11.pack(cur, nxt, self.frames))
        for part in self._frame_parts:
            self._write(part)
        self._position = nxt
        self.frames += 1
        self._frame_parts, self._frame_size = [], 0
