"""Fuzzing with hypothesis: real packets (synthetic ones when ../shared is absent), pcap, pcapng and
LVX files, mutated by byte flips, overwrites, truncation, insertion and deletion.

Every case must give a result or raise a LeadError subclass: never another exception, a hang or
unbounded memory. In lenient mode, once a file is open, reading it must not raise at all.
A SIGALRM guard turns a hang into a failure, and tracemalloc bounds each case's memory.
"""

from __future__ import annotations

import contextlib
import signal
import tracemalloc
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rig.errors import LeadError
from rig.livox import decode_datagrams
from rig.recording import LvxReader, PcapReader, open_recording, summarize
from tests.conftest import (
    PTP_T0,
    REAL_CAPTURE,
    imu_packets,
    lvx_file,
    make_packets,
    pcap_file,
    pcapng_file,
    real_datagrams,
    udp_frame,
)


def fuzz(max_examples: int) -> settings:
    return settings(
        max_examples=max_examples,
        deadline=None,
        database=None,
        suppress_health_check=[
            HealthCheck.too_slow,
            HealthCheck.data_too_large,
            HealthCheck.function_scoped_fixture,
        ],
    )


MEMORY_LIMIT = 64 << 20  # inputs are < 40 KB: anything near this is unbounded growth


def seed_payloads() -> list[bytes]:
    """A handful of real datagrams (points and IMU), or synthetic ones without ../shared."""
    if REAL_CAPTURE.exists():
        rows = real_datagrams()
        points = [p for _, sport, _, p in rows if sport == 60001][:6]
        imu = [p for _, sport, _, p in rows if sport == 60003][:2]
    else:
        points, imu = make_packets(2, 6).payloads(), imu_packets(2).payloads()
    extra = make_packets(5, 1).payloads() + make_packets(8, 1).payloads()
    return [points[0], imu[0], *points[1:4], imu[1], *points[4:], *extra]


PAYLOADS = seed_payloads()
PCAP = pcap_file([(PTP_T0 + i * 1000, udp_frame(p)) for i, p in enumerate(PAYLOADS)])
PCAPNG = pcapng_file([(PTP_T0 + i * 1000, udp_frame(p)) for i, p in enumerate(PAYLOADS[:5])])
LVX = lvx_file([[(0, p) for p in PAYLOADS[:3]], [(0, p) for p in PAYLOADS[3:6]],
                [(0, p) for p in PAYLOADS[6:]]])  # fmt: skip


@st.composite
def mutated(draw, base: bytes, max_ops: int = 4) -> bytes:
    """base with up to max_ops mutations, each at a position drawn over the current length."""
    data = bytearray(base)
    for _ in range(draw(st.integers(1, max_ops))):
        op = draw(st.sampled_from(["flip", "byte", "u64", "truncate", "insert", "delete"]))
        pos = draw(st.integers(0, max(0, len(data) - 1)))
        if op == "flip" and data:
            data[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "byte" and data:
            data[pos] = draw(st.integers(0, 255))
        elif op == "u64" and len(data) >= 8:
            pos = min(pos, len(data) - 8)
            value = draw(st.one_of(st.integers(0, 2**64 - 1), st.integers(0, len(data) + 100)))
            data[pos : pos + 8] = value.to_bytes(8, "little")
        elif op == "truncate":
            del data[pos:]
        elif op == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=64))
        elif op == "delete":
            del data[pos : pos + draw(st.integers(1, 64))]
    return bytes(data)


@contextlib.contextmanager
def bounded(seconds: float = 10.0):
    """Fail (TimeoutError, not a LeadError) if the body runs longer than `seconds`, and check its
    memory peak."""

    def on_alarm(signum, frame):
        raise TimeoutError(f"a fuzz case ran longer than {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    tracemalloc.start()
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert peak < MEMORY_LIMIT, f"a fuzz case allocated {peak} bytes"


def consume(reader) -> int:
    n = 0
    for batch in reader.chunks():
        n += len(batch.packets) + len(batch.points)
    return n


def written(tmp_path_factory, name: str, data: bytes) -> Path:
    """`data` as a file of this name in the session's temporary folder (each case rewrites it)."""
    path = tmp_path_factory.getbasetemp() / name
    path.write_bytes(data)
    return path


def read_both_modes(path: Path, open_reader) -> None:
    """Strict: a result or a LeadError. Lenient: if it opens, reading never raises."""
    with bounded():
        with contextlib.suppress(LeadError):
            consume(open_reader(path, strict=True))
        try:
            reader = open_reader(path, strict=False)
        except LeadError:
            return
        consume(reader)


# --- datagrams -----------------------------------------------------------------------------------


@fuzz(1200)
@given(st.lists(st.sampled_from(range(len(PAYLOADS))), min_size=1, max_size=6), st.data())
def test_fuzz_decode_datagrams(picks, data):
    payloads = [data.draw(mutated(PAYLOADS[i], 3)) for i in picks]
    lengths = np.array([len(p) for p in payloads], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    buf = b"".join(payloads)
    with bounded():
        with contextlib.suppress(LeadError):
            decode_datagrams(buf, offsets, lengths)
        batch = decode_datagrams(buf, offsets, lengths, strict=False)
    assert len(batch.packets) + batch.bad_count == len(payloads)


# --- files ---------------------------------------------------------------------------------------


@fuzz(400)
@given(mutated(PCAP))
def test_fuzz_pcap(tmp_path_factory, data):
    path = written(tmp_path_factory, "fuzz.pcap", data)
    read_both_modes(path, lambda p, strict: PcapReader(p, strict=strict, block_size=4096))
    read_both_modes(path, lambda p, strict: PcapReader(p, strict=strict, port=56001))


@fuzz(400)
@given(mutated(PCAPNG))
def test_fuzz_pcapng(tmp_path_factory, data):
    path = written(tmp_path_factory, "fuzz.pcapng", data)
    read_both_modes(path, lambda p, strict: PcapReader(p, strict=strict, block_size=4096))


@fuzz(600)
@given(mutated(LVX))
def test_fuzz_lvx(tmp_path_factory, data):
    path = written(tmp_path_factory, "fuzz.lvx", data)
    read_both_modes(path, lambda p, strict: LvxReader(p, strict=strict))
    read_both_modes(path, lambda p, strict: LvxReader(p, strict=strict, batch_bytes=1))
    with bounded():
        try:
            reader = LvxReader(path, strict=False)
        except LeadError:
            return
        for frame in reader.frames():
            assert len(frame.device_index) == len(frame.batch.packets)


@fuzz(300)
@given(st.one_of(st.binary(max_size=200), mutated(LVX[:200]), mutated(PCAP[:300])))
def test_fuzz_open_recording(tmp_path_factory, data):
    path = written(tmp_path_factory, "fuzz.bin", data)
    with bounded():
        for strict in (True, False):
            try:
                rec = open_recording(path, strict=strict)
                summarize(rec)
                list(rec.sweeps(10_000_000))
            except LeadError:
                pass
