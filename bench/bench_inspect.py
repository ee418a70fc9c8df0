"""Benchmark: reading a 60 s Tele-15 LVX file (14.4 M points), ours vs the PyPI peer livox-lvx.

Run by hand against the installed package (`pip install -e .`, the `bench` extra for the peer):

    .venv/bin/pip install livox-lvx==0.2.1     # the peer
    .venv/bin/python bench/bench_inspect.py [--lvx PATH] [--capture PCAP] [--seconds 60] [--repeat 3]

It builds the file (unless --lvx names an existing one) by repeating the real capture's packets
(--capture, by default ../shared/data/livox_tele15_small.pcap beside the repository) with their
stamps shifted, or synthetic Tele-15 packets when the capture is absent, then times:
  (a) in-process decode: `LvxReader.chunks()` over the whole file (M points/s, point slots);
  (b) `lead-inspect FILE --json` as a whole process, Python start-up included;
  (c) the peer reading every point of the same file as a whole process;
and prints each figure and the ratio ours / peer. Figures are the best of --repeat runs.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import rig
from rig import livox
from rig.recording import LvxDevice, LvxReader, LvxWriter, PcapReader

REAL_CAPTURE = Path(__file__).resolve().parents[2] / "shared/data/livox_tele15_small.pcap"
POINT_SPACING_NS = 96 * livox.POINT_INTERVAL_NS_EXTENDED  # 399,360 ns
IMU_PERIOD_NS = 5_000_000

PEER_SCRIPT = """
import sys
from lvx import LvxFileReader
points = 0
with open(sys.argv[1], "rb") as f:
    for frame in LvxFileReader(f):
        for package in frame.packages:
            if package.data_type != 6:
                points += len(package.points)
print(points)
"""


def source_datagrams(capture: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """One stretch of Tele-15 traffic: (flat buffer, offsets, lengths, where it came from)."""
    if capture.exists():
        parts = [c.payloads() for c in PcapReader(capture).datagram_chunks()]
        payloads = [p for chunk in parts for p in chunk]
        origin = f"real capture {capture.name} ({len(payloads)} datagrams)"
    else:
        payloads = synthetic_datagrams(926)
        origin = "synthetic Tele-15 packets (real capture absent)"
    lengths = np.array([len(p) for p in payloads], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    return np.frombuffer(b"".join(payloads), np.uint8).copy(), offsets, lengths, origin


def synthetic_datagrams(n_point: int) -> list[bytes]:
    """Type-2 packets every 399,360 ns with type-6 IMU packets every 5 ms, PTP stamps."""
    rng = np.random.default_rng(0)
    t0 = 1_726_588_075_000_000_000
    n = n_point * 96
    xyz = np.column_stack(
        [rng.uniform(15, 29, n), rng.uniform(-3.7, 3.7, n), rng.uniform(-4, 4, n)]
    )
    xyz[rng.random(n) < 0.0006] = 0.0
    tags = np.where(rng.random(n) < 0.003, 0x18, 0x10)
    samples = livox.cartesian_samples(2, xyz, rng.integers(0, 150, n), tags)
    stamps = t0 + np.arange(n_point, dtype=np.int64) * POINT_SPACING_NS
    rows = livox.encode_packets(2, samples, stamps.astype(np.uint64), status=0x40006840)
    n_imu = int(n_point * POINT_SPACING_NS // IMU_PERIOD_NS)
    imu_stamps = t0 + 1_000_000 + np.arange(n_imu, dtype=np.int64) * IMU_PERIOD_NS
    gyro = rng.normal(0, 0.002, (n_imu, 3))
    acc = np.tile([-0.073, -0.011, 0.992], (n_imu, 1))
    imu = livox.encode_packets(6, livox.imu_samples(gyro, acc), imu_stamps.astype(np.uint64))
    merged = sorted(
        [(int(t), r.tobytes()) for t, r in zip(stamps, rows)]
        + [(int(t), r.tobytes()) for t, r in zip(imu_stamps, imu)]
    )
    return [p for _, p in merged]


def build_lvx(path: Path, seconds: float, capture: Path) -> tuple[int, str]:
    """Write `seconds` of Tele-15 traffic to an LVX v1.1 file; returns (point slots, origin)."""
    buf, offsets, lengths, origin = source_datagrams(capture)
    is_point = livox.PAYLOAD_SIZE_BY_TYPE[buf[offsets + 9]] != 42
    n_point = int(is_point.sum())
    span = n_point * POINT_SPACING_NS
    reps = max(1, round(seconds * 1e9 / span))
    stamp_bytes = offsets[:, None] + 10 + np.arange(8)[None, :]
    stamps = buf[stamp_bytes].copy().view("<u8").reshape(-1)
    with LvxWriter(path, [LvxDevice("0TFDFCE00502151", device_type=2)]) as writer:
        for k in range(reps):
            shifted = (stamps + np.uint64(k * span)).view(np.uint8).reshape(-1, 8)
            buf[stamp_bytes] = shifted
            writer.write_datagrams(buf, offsets, lengths)
    return reps * n_point * 96, f"{origin} x {reps}"


def time_inprocess(path: Path) -> tuple[float, float, int]:
    """(wall s, CPU s, point slots) of decoding the whole file in this process."""
    start, cpu = time.perf_counter(), time.process_time()
    slots = 0
    for batch in LvxReader(path).chunks():
        slots += len(batch.points)
    return time.perf_counter() - start, time.process_time() - cpu, slots


def lead_inspect_command(path: Path) -> list[str]:
    """The installed console script, beside this interpreter (else the same entry point)."""
    script = Path(sys.executable).parent / "lead-inspect"
    if script.exists():
        return [str(script), str(path), "--json"]
    code = "import sys, cli; sys.exit(cli.inspect_main())"
    return [sys.executable, "-c", code, str(path), "--json"]


def compile_installed() -> None:
    """An installed package has its .pyc files (pip compiles them, as it did for the peer); with
    PYTHONDONTWRITEBYTECODE set, every start would recompile the package's source instead."""
    cli = importlib.util.find_spec("cli")
    paths = [str(Path(rig.__file__).parent), *([cli.origin] if cli and cli.origin else [])]
    subprocess.run([sys.executable, "-m", "compileall", "-q", *paths], check=True)


def time_process(cmd: list[str]) -> tuple[float, float, str]:
    """(wall s, CPU s = user + sys of the child, stdout) of one whole process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, done.stdout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lvx", type=Path, help="use (or create) this LVX file")
    parser.add_argument("--capture", type=Path, default=REAL_CAPTURE, help="pcap to repeat")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--skip-peer", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run(args, args.lvx or Path(tmp) / "bench.lvx")


def run(args: argparse.Namespace, path: Path) -> None:
    if not path.exists():
        start = time.perf_counter()
        slots, origin = build_lvx(path, args.seconds, args.capture)
        print(
            f"built {path} ({path.stat().st_size / 1e6:.1f} MB, {slots / 1e6:.2f} M point slots) "
            f"from {origin} in {time.perf_counter() - start:.2f} s"
        )
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, {os.cpu_count()} CPUs")

    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())} (others' work "
          "on this machine makes wall times noisy; CPU times are steadier)")  # fmt: skip
    runs = [time_inprocess(path) for _ in range(args.repeat)]
    t_in, c_in, slots = min(r[0] for r in runs), min(r[1] for r in runs), runs[0][2]
    print(
        f"(a) in-process decode: best wall {t_in:.3f} s = {slots / t_in / 1e6:.1f} M points/s; "
        f"best CPU {c_in:.3f} s = {slots / c_in / 1e6:.1f} M points/s ({slots:,} point slots)"
    )

    compile_installed()
    cmd = lead_inspect_command(path)
    runs = [time_process(cmd) for _ in range(args.repeat)]
    best, best_cpu = min(r[0] for r in runs), min(r[1] for r in runs)
    summary = json.loads(runs[0][2])
    print(
        f"(b) lead-inspect --json (whole process): best wall {best:.3f} s "
        f"({summary['point_slots'] / best / 1e6:.1f} M points/s), best CPU {best_cpu:.3f} s "
        f"({summary['points']:,} real returns of {summary['point_slots']:,} slots)"
    )
    if args.skip_peer:
        return
    peer = [sys.executable, "-c", PEER_SCRIPT, str(path)]
    try:
        t_peer, c_peer, out = time_process(peer)
    except subprocess.CalledProcessError as err:
        print(f"(c) peer livox-lvx failed (is it installed?): {err.stderr.strip()[-300:]}")
        return
    peer_points = int(out.strip())
    print(
        f"(c) peer livox-lvx 0.2.1 (whole process): wall {t_peer:.3f} s "
        f"({peer_points / t_peer / 1e6:.2f} M points/s), CPU {c_peer:.3f} s ({peer_points:,} points)"
    )
    print(
        f"speed ours / peer (whole process, peer time over ours): wall {t_peer / best:.1f}x, "
        f"CPU {c_peer / best_cpu:.1f}x"
    )


if __name__ == "__main__":
    main()
