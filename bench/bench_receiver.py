"""Benchmark: the live UDP receiver at 10x the Tele-15 packet rate (25,000 datagrams/s) on loopback.

Run by hand against the installed package:

    .venv/bin/python bench/bench_receiver.py [--rate 25000] [--seconds 10] [--bad-every 1000]
                                             [--no-decode] [--no-baseline]

A sender process paces 1362-byte type-2 point datagrams with increasing stamps (one Tele-15
packet spacing, 399,360 ns, apart) to 127.0.0.1; every --bad-every-th datagram is a truncated
(malformed) one instead. The receiver (`rig.live.UdpReceiver`, its own thread) counts what it
got and, unless --no-decode, the consumer decodes every batch with `rig.livox.decode_datagrams`
as a live viewer would. The receiver's counts must equal the sender's: received = sent good
packets, malformed = sent bad ones, gaps = 0 (a kernel drop shows as a gap in the stamps).

Then, for a figure from the same run, a baseline receives the same stream the way a plain Python
driver does: `recvfrom` into a new bytes object per datagram, the default socket buffer, and
`decode_packet` per datagram (this is our own straightforward loop, not a third-party driver).
Printed: sent, received, lost, malformed, gaps, achieved rate, CPU seconds of the receiving
process, and the ratios ours / baseline.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import socket
import threading
import time

import numpy as np

from rig import livox
from rig.errors import PacketError
from rig.live import UdpReceiver

SPACING_NS = 96 * livox.POINT_INTERVAL_NS_EXTENDED
CHUNK = 2500  # datagrams prepared at once by the sender


def template_rows(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    xyz = rng.uniform([15, -2, -2], [29, 2, 2], (n * 96, 3))
    refl = rng.integers(0, 150, n * 96).astype(np.uint8)
    samples = livox.cartesian_samples(2, xyz, refl, np.full(n * 96, 0x10, np.uint8))
    return livox.encode_packets(2, samples, np.zeros(n, np.uint64))


def sender(address, rate: float, seconds: float, bad_every: int, start, result) -> None:
    """Send rate x seconds datagrams paced on a monotonic schedule; report what was sent."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
    rows = template_rows(CHUNK)
    stamp_bytes = rows[:, 10:18]
    bad = rows[0, :10].tobytes()  # shorter than the 18-byte header
    total = int(rate * seconds)
    base = 1_726_588_075_299_964_555
    sent_good = sent_bad = errors = stamp_index = 0
    start.wait()
    t0 = time.perf_counter()
    i = 0
    while i < total:
        k = min(CHUNK, total - i)
        idx = i + np.arange(k, dtype=np.int64)
        is_bad = (idx % bad_every == bad_every - 1) if bad_every else np.zeros(k, bool)
        # Only good packets advance the sensor clock: their stamps stay exactly one spacing apart.
        n_good = int((~is_bad).sum())
        stamps = base + (stamp_index + np.arange(n_good, dtype=np.int64)) * SPACING_NS
        stamp_bytes[:k][~is_bad] = stamps.astype("<u8").view(np.uint8).reshape(n_good, 8)
        stamp_index += n_good
        for row, b in zip(rows[:k], is_bad.tolist()):
            ahead = t0 + i / rate - time.perf_counter()
            if ahead > 0.0002:
                time.sleep(ahead)
            try:
                sock.sendto(bad if b else row, address)
                if b:
                    sent_bad += 1
                else:
                    sent_good += 1
            except OSError:
                errors += 1
            i += 1
    elapsed = time.perf_counter() - t0
    result.put((sent_good, sent_bad, errors, elapsed))
    sock.close()


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def run_ours(rate, seconds, bad_every, decode):
    ctx = mp.get_context("spawn")
    start, result = ctx.Event(), ctx.Queue()
    with UdpReceiver("127.0.0.1", 0) as rx:
        proc = ctx.Process(
            target=sender, args=(rx.address, rate, seconds, bad_every, start, result)
        )
        proc.start()
        rx.start()
        points = 0
        done: list = []

        def consume():
            nonlocal points
            for batch in rx.batches():
                if decode:
                    points += len(
                        livox.decode_datagrams(batch.buffer, batch.offsets, batch.lengths).points
                    )

        consumer = threading.Thread(target=consume)
        consumer.start()
        time.sleep(0.5)  # let the spawned sender import numpy before the clock starts
        c0, t0 = cpu_s(), time.perf_counter()
        start.set()
        done.append(result.get(timeout=seconds * 3 + 60))
        time.sleep(0.3)  # what is still in flight
        rx.stop()
        consumer.join()
        wall, cpu = time.perf_counter() - t0, cpu_s() - c0
        proc.join()
        stats = rx.stats()
    return done[0], stats, points, wall, cpu, rx.rcvbuf


def baseline_receiver(sock, counts, stop) -> None:
    while not stop.is_set():
        try:
            data = sock.recvfrom(2048)[0]
        except TimeoutError:
            continue
        try:
            livox.decode_packet(data)
            counts[0] += 1
        except PacketError:
            counts[1] += 1


def run_baseline(rate, seconds, bad_every):
    ctx = mp.get_context("spawn")
    start, result = ctx.Event(), ctx.Queue()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.1)
    rcvbuf = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    counts = [0, 0]
    stop = threading.Event()
    proc = ctx.Process(
        target=sender, args=(sock.getsockname(), rate, seconds, bad_every, start, result)
    )
    proc.start()
    thread = threading.Thread(target=baseline_receiver, args=(sock, counts, stop))
    thread.start()
    time.sleep(0.5)
    c0, t0 = cpu_s(), time.perf_counter()
    start.set()
    sent = result.get(timeout=seconds * 3 + 60)
    time.sleep(0.3)
    stop.set()
    thread.join()
    wall, cpu = time.perf_counter() - t0, cpu_s() - c0
    proc.join()
    sock.close()
    return sent, counts, wall, cpu, rcvbuf


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=25_000.0, help="datagrams per second")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--bad-every", type=int, default=1000, help="0: no malformed datagrams")
    ap.add_argument("--no-decode", action="store_true", help="count only, do not decode batches")
    ap.add_argument("--no-baseline", action="store_true")
    args = ap.parse_args()

    (good, bad, errors, send_s), st, points, wall, cpu, rcvbuf = run_ours(
        args.rate, args.seconds, args.bad_every, not args.no_decode
    )
    lost = good - st.packets
    print(f"ours: UdpReceiver, SO_RCVBUF {rcvbuf / 2**20:.1f} MiB, decode={not args.no_decode}")
    print(f"  sent        {good} good + {bad} malformed in {send_s:.2f} s "
          f"({(good + bad) / send_s:,.0f} datagrams/s), {errors} send errors")  # fmt: skip
    print(f"  received    {st.packets} good, {st.bad_count} malformed {st.bad}")
    print(f"  lost        {lost} good, {bad - st.bad_count} malformed")
    print(f"  gaps        {st.gaps} ({st.missing} missing by stamps), time jumps {st.time_jumps}")
    print(f"  rate        {st.packets / send_s:,.0f} packets/s received, "
          f"{st.points / send_s / 1e6:.2f} M point slots/s")  # fmt: skip
    if points:
        print(f"  decoded     {points} points ({points / send_s / 1e6:.2f} M points/s)")
    print(f"  CPU         {cpu:.2f} s in {wall:.2f} s wall (receiver process)")
    exact = lost == 0 and st.bad_count == bad and st.gaps == 0
    print(f"  exact count: {'yes' if exact else 'NO'}")
    if args.no_baseline:
        return 0 if exact else 1

    (bgood, bbad, berr, bsend_s), (brecv, bmal), bwall, bcpu, brcv = run_baseline(
        args.rate, args.seconds, args.bad_every
    )
    print(f"baseline: recvfrom + decode_packet per datagram, SO_RCVBUF {brcv / 1024:.0f} KiB")
    print(f"  sent        {bgood} good + {bbad} malformed in {bsend_s:.2f} s, {berr} send errors")
    print(f"  received    {brecv} good, {bmal} malformed; lost {bgood - brecv} good")
    print(f"  CPU         {bcpu:.2f} s in {bwall:.2f} s wall")
    print("ratio ours / baseline:")
    print(f"  received    {st.packets / max(brecv, 1):.3f}")
    print(f"  CPU per received packet {(cpu / max(st.packets, 1)) / (bcpu / max(brecv, 1)):.3f}")
    print(f"  wall        {wall / bwall:.3f} (both paced by the sender)")
    return 0 if exact else 1


if __name__ == "__main__":
    raise SystemExit(main())
