"""`Recording`: one opened recording and the passes over it (chunks, frames, sweeps).

A format reader (`PcapReader`, `LvxReader`) does the container work behind the
`RecordingReader` protocol; `Recording` adds what every format shares: the counts of each pass,
packet frames (the LVX file's own, or the LVX writer's cut over a pcap) and sweeps.

Times are integer nanoseconds on the sensor's clock (see `rig.livox.stamps_to_ns`).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path
from typing import Protocol, Self

import numpy as np

from rig.livox import PacketBatch
from rig.recording.batches import (
    DEFAULT_FRAME_NS,
    FrameCut,
    PacketFrame,
    RecordingStats,
    concat_batches,
    frame_starts,
    slice_batch,
)
from rig.recording.lvx_format import LvxDevice
from rig.recording.lvx_reader import LvxReader
from rig.recording.sweeps import Sweep, SweepCutter
from rig.ros.reader import BagReader


class RecordingReader(Protocol):
    """What `Recording` needs of a format reader.

    format: "pcap", "pcapng", "lvx", "rosbag1", "rosbag2" or "mcap"; version: the container
    version ("2.4", "1.1.0.0", "2.0").
    bad / skipped: the container-level counts of the latest pass (by reason / by kind).
    chunks(): one pass, the decoded packets in file order, a block of the file at a time.
    """

    @property
    def format(self) -> str: ...

    @property
    def version(self) -> str: ...

    @property
    def bad(self) -> dict[str, int]: ...

    @property
    def skipped(self) -> dict[str, int]: ...

    def chunks(self) -> Iterator[PacketBatch]: ...


class Recording:
    """A recorded file opened by `open_recording`.

    format: "pcap", "pcapng" or "lvx"; version: the container version ("2.4", "1.0", "1.1.0.0").
    devices: LVX device infos, empty for pcap.
    stats: what the latest pass (chunks, frames, sweeps) skipped; reset when a pass starts.
    reader: the format's reader (`PcapReader` or `LvxReader`).
    """

    def __init__(self, path: Path, reader: RecordingReader) -> None:
        self.path = path
        self.reader = reader
        self.format = reader.format
        self.version = reader.version
        self.devices: tuple[LvxDevice, ...] = (
            reader.devices if isinstance(reader, LvxReader) else ()
        )
        self.stats = RecordingStats()

    def begin_pass(self) -> RecordingStats:
        """Reset `stats` for a new pass over the file (the passes below call this)."""
        self.stats = RecordingStats()
        return self.stats

    def end_pass(self, stats: RecordingStats) -> None:
        """Add the reader's container-level counts to `stats` once a pass is done."""
        stats.add_bad(self.reader.bad)
        stats.add_skipped(self.reader.skipped)

    def chunks(self) -> Iterator[PacketBatch]:
        """Decoded packets in file order, ~1000 datagrams a batch."""
        stats = self.begin_pass()
        for batch in self.reader.chunks():
            stats.add_bad(batch.bad)
            yield batch
        self.end_pass(stats)

    def frames(self, duration_ns: int = DEFAULT_FRAME_NS) -> Iterator[PacketFrame]:
        """LVX frames as written in the file; a bag's point messages; for pcap, windows of
        `duration_ns` of packet stamps (the same cut `LvxWriter` makes)."""
        stats = self.begin_pass()
        if isinstance(self.reader, BagReader):  # a bag's frames are its point messages
            for index, batch in enumerate(self.reader.chunks()):
                stats.add_bad(batch.bad)
                yield PacketFrame(index, index, batch, np.zeros(len(batch.packets), np.uint8))
            self.end_pass(stats)
            return
        if isinstance(self.reader, LvxReader):
            for f in self.reader.frames():
                stats.add_bad(f.batch.bad)
                yield PacketFrame(f.index, f.offset, f.batch, f.device_index)
            self.end_pass(stats)
            return
        cut = FrameCut()
        pending: list[PacketBatch] = []
        index = 0
        for batch in self.reader.chunks():
            stats.add_bad(batch.bad)
            n = len(batch.packets)
            if not n:
                continue
            opens = set(frame_starts(batch.packets["timestamp_ns"], duration_ns, cut).tolist())
            for lo, hi in itertools.pairwise(sorted({0, n, *opens})):
                if lo in opens and pending:
                    yield _frame(index, pending)
                    index += 1
                    pending = []
                pending.append(slice_batch(batch, lo, hi))
        if pending:
            yield _frame(index, pending)
        self.end_pass(stats)

    def sweeps(self, duration_ns: int, start_ns: int | None = None) -> Iterator[Sweep]:
        """Fixed windows [start + k*duration, start + (k+1)*duration) of point and IMU timestamps.

        start_ns: grid origin; None takes the first sample's time. Windows with no sample are
        skipped. Samples more than one window out of time order are dropped and counted in
        `stats.late_points` / `stats.late_imu`; a jump back by more than
        `rig.recording.sweeps.CLOCK_RESET_NS` restarts the grid there.
        """
        stats = self.begin_pass()
        cutter = SweepCutter(duration_ns, start_ns, stats)
        for batch in self.reader.chunks():
            stats.add_bad(batch.bad)
            yield from cutter.push(batch.points, batch.imu)
        yield from cutter.flush()
        self.end_pass(stats)

    def close(self) -> None:
        """Nothing to release: the readers open the file for each pass and close it after."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _frame(index: int, parts: list[PacketBatch]) -> PacketFrame:
    batch = concat_batches(parts)
    offset = int(batch.packets["offset"][0]) if len(batch.packets) else 0
    return PacketFrame(index, offset, batch, np.zeros(len(batch.packets), np.uint8))
