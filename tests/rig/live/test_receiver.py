"""The live UDP receiver on loopback: exact counts of good, malformed and missing packets."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from rig.live.receiver import BAD_REASONS, UdpReceiver, source_runs
from rig.livox import (
    TimestampType,
    cartesian_samples,
    decode_datagrams,
    encode_packets,
    imu_samples,
)
from rig.timebase import ns_to_gps_stamp

SPACING = 96 * 4_160  # type-2 packet spacing, ns


def point_packets(stamps_ns, *, timestamp_type=TimestampType.PTP, raw=None) -> list[bytes]:
    """Type-2 datagrams, one per stamp, each with a distinct first x so that payloads differ."""
    n = len(stamps_ns)
    xyz = np.zeros((n * 96, 3))
    xyz[:, 0] = np.repeat(1.0 + np.arange(n) * 0.001, 96)
    samples = cartesian_samples(2, xyz, np.full(n * 96, 7, np.uint8), np.full(n * 96, 0x10))
    stamps = np.asarray(stamps_ns, np.int64).astype(np.uint64) if raw is None else raw
    rows = encode_packets(2, samples, stamps, timestamp_type=timestamp_type)
    return [r.tobytes() for r in rows]


def imu_packet(stamp_ns: int) -> bytes:
    s = imu_samples(np.array([[0.001, -0.002, 0.0]]), np.array([[0.0, 0.0, 1.0]]))
    return encode_packets(6, s, np.array([stamp_ns], np.uint64))[0].tobytes()


def corrupt(payload: bytes, at: int, value: int) -> bytes:
    b = bytearray(payload)
    b[at] = value
    return bytes(b)


def send_all(address, datagrams) -> tuple[str, int]:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.bind(("127.0.0.1", 0))
        for d in datagrams:
            tx.sendto(d, address)
        return tx.getsockname()


def collect(rx: UdpReceiver, **kw):
    got = []
    stats = rx.run(got.append, **kw)
    return got, stats


def test_counts_good_bad_and_missing_packets_exactly():
    t0 = 1_726_588_075_299_964_555
    stamps = t0 + np.arange(40) * SPACING
    stamps[25:] += 3 * SPACING  # packets 25, 26, 27 of the stream never sent: one gap, 3 missing
    good = point_packets(stamps)
    imu = [imu_packet(t0 + k * 5_000_000) for k in range(3)]
    template = good[0]
    bad = {
        "truncated": [template[:17], b""],
        "version": [corrupt(template, 0, 4)],
        "data_type": [corrupt(template, 9, 9), corrupt(template, 9, 200)],
        "length": [template[:1000], template + b"\0", bytes(3000)],  # 3000: cut by the kernel
        "timestamp": [
            corrupt(template, 8, 2),  # reserved type
            corrupt(template, 8, 5),
            point_packets([0], timestamp_type=3, raw=np.array([0x0D << 8 | 1 << 16], np.uint64))[0],
        ],
    }
    stream = good[:10] + imu[:1] + [d for v in bad.values() for d in v] + good[10:20]
    stream += imu[1:] + good[20:]  # the stream ends with a good packet: max_packets sees it all
    with UdpReceiver("127.0.0.1", 0) as rx:
        rx.start(max_packets=len(good) + len(imu))
        src = send_all(rx.address, stream)
        got = list(rx.batches())
        stats = rx.stats()
    assert stats.packets == 43 and stats.point_packets == 40 and stats.imu_packets == 3
    assert stats.bytes == 40 * 1362 + 3 * 42
    assert stats.points == 40 * 96
    assert stats.bad == {k: len(v) for k, v in bad.items()}
    assert stats.bad_count == 11
    assert (stats.gaps, stats.missing, stats.time_jumps) == (1, 3, 0)
    received = [p for b in got for p in b.payloads()]
    assert received == good[:10] + imu[:1] + good[10:20] + imu[1:] + good[20:]
    assert {s for b in got for s in b.sources} == {src}
    assert set(BAD_REASONS) == set(bad)


def test_batches_decode_and_carry_receive_times():
    stamps = 5_000_000_000 + np.arange(600) * SPACING
    good = point_packets(stamps)
    before = time.time_ns()
    with UdpReceiver("127.0.0.1", 0, batch_bytes=64 * 1024) as rx:
        rx.start(max_packets=600)
        send_all(rx.address, good)
        got = list(rx.batches())
    after = time.time_ns()
    assert len(got) > 1  # 64 KiB batches hold 47 datagrams
    decoded = [decode_datagrams(b.buffer, b.offsets, b.lengths) for b in got]
    packets = np.concatenate([d.packets for d in decoded])
    assert np.array_equal(packets["timestamp_ns"], stamps)
    assert sum(len(d.points) for d in decoded) == 600 * 96
    recv = np.concatenate([b.recv_ns for b in got])
    assert before <= recv.min() and recv.max() <= after
    assert np.all(np.diff(recv) >= 0)


def test_gps_stamps_and_timestamp_type_changes():
    ptp = point_packets(10_000 + np.arange(5) * SPACING)
    utc0 = 1_726_588_075_000_000_000
    gps_ns = utc0 + np.arange(6) * SPACING
    gps_ns[4:] += 2 * SPACING  # one gap of 2 in GPS time
    gps = point_packets(gps_ns, timestamp_type=3, raw=ns_to_gps_stamp(gps_ns))
    back = point_packets([utc0 - 10**9], timestamp_type=3, raw=ns_to_gps_stamp(utc0 - 10**9))
    with UdpReceiver("127.0.0.1", 0) as rx:
        rx.start(max_packets=12)
        send_all(rx.address, ptp + gps + back)
        list(rx.batches())
        stats = rx.stats()
    # PTP -> GPS is a clock change, the step back in GPS time a clock step: neither is a gap.
    assert (stats.packets, stats.gaps, stats.missing, stats.time_jumps) == (12, 1, 2, 2)
    assert stats.bad == {}


def test_stops_after_duration_and_on_request_without_data():
    with UdpReceiver("127.0.0.1", 0) as rx:
        start = time.monotonic()
        got, stats = collect(rx, duration_s=0.2)
        assert time.monotonic() - start >= 0.2
        assert got == [] and stats.packets == 0 and stats.elapsed_s >= 0.2
    with UdpReceiver("127.0.0.1", 0) as rx:
        rx.start()
        send_all(rx.address, point_packets([1, 2 + SPACING]))
        it = rx.batches()
        first = next(it)
        rx.stop()
        rest = list(it)
        assert len(first) + sum(len(b) for b in rest) == 2
        assert not rx.running


def test_source_runs_keep_arrival_order():
    with UdpReceiver("127.0.0.1", 0) as rx:
        rx.start(max_packets=6)
        a = send_all(rx.address, point_packets([1, 2]))
        b = send_all(rx.address, [imu_packet(3)])
        c = send_all(rx.address, point_packets([4, 5, 6]))
        got = list(rx.batches())
    runs = [(hi - lo, src) for batch in got for lo, hi, src in source_runs(batch)]
    merged: list = []
    for n, src in runs:  # batches may split a run; merge neighbours
        if merged and merged[-1][1] == src:
            merged[-1] = (merged[-1][0] + n, src)
        else:
            merged.append((n, src))
    assert merged == [(2, a), (1, b), (3, c)]


def test_bind_errors_are_rig_errors():
    from rig.errors import RigError

    with UdpReceiver("127.0.0.1", 0) as rx, pytest.raises(RigError, match="cannot listen"):
        UdpReceiver("127.0.0.1", rx.port)
    with UdpReceiver("127.0.0.1", 0) as rx:
        with pytest.raises(RigError, match="start"):
            next(rx.batches())
        rx.start(duration_s=0.01)
        with pytest.raises(RigError, match="runs once"):
            rx.start()
