"""Benchmark: reading a 60 s Tele-15 stream (14.4 M points + IMU) from a CustomMsg ROS 1 bag,
ours vs rosbags' per-message deserialisation into Python objects followed by numpy conversion
(the code a user writes first).

Run by hand against the installed package (`pip install -e .`):

    .venv/bin/python bench/bench_bag.py [--bag PATH] [--capture PCAP] [--seconds 60] [--repeat 3]

It builds the bag (unless --bag names an existing one): the 60 s LVX stream of
bench_inspect.py (the real capture's packets repeated with their stamps shifted), written by
`lead-convert` as livox_ros_driver records it (10 Hz CustomMsg, sensor_msgs/Imu). Then, each as
a whole process (Python start-up included), best of --repeat, wall and CPU (user + sys):
  (a) ours: every point (xyz, time, reflectivity, tag) and IMU sample as numpy arrays, through
      `rig.recording.open_recording(bag).chunks()`;
  (b) `lead-inspect BAG --json`;
  (c) the peer: rosbags' AnyReader + `deserialize` per message, then numpy arrays of the
      points and IMU samples;
and the ratio peer / ours.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_inspect import REAL_CAPTURE, build_lvx, compile_installed, time_process

from rig.recording import convert_recording

OURS = """
import sys
import numpy as np
from rig.recording import open_recording
n = imu = 0
check = 0.0
with open_recording(sys.argv[1]) as rec:
    for batch in rec.chunks():
        p = batch.points
        n += len(p)
        imu += len(batch.imu)
        check += float(p.timestamp_ns[-1] % 1000) if len(p) else 0.0
print(n, imu)
"""

PEER = """
import sys
from pathlib import Path
import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
point = np.dtype([("t", "<i8"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                  ("reflectivity", "u1"), ("tag", "u1")])
n = imu = 0
with AnyReader([Path(sys.argv[1])], default_typestore=get_typestore(Stores.ROS1_NOETIC)) as r:
    conns = [c for c in r.connections if c.topic in ("/livox/lidar", "/livox/imu")]
    for conn, _, raw in r.messages(connections=conns):
        msg = r.deserialize(raw, conn.msgtype)
        if conn.topic == "/livox/lidar":
            pts = np.array([(msg.timebase + p.offset_time, p.x, p.y, p.z, p.reflectivity, p.tag)
                            for p in msg.points], point)
            n += len(pts)
        else:
            w, a = msg.angular_velocity, msg.linear_acceleration
            sample = np.array([[w.x, w.y, w.z], [a.x, a.y, a.z]], np.float32)
            imu += 1
print(n, imu)
"""


def build_bag(path: Path, seconds: float, capture: Path) -> str:
    """The 60 s stream as a CustomMsg ROS 1 bag; returns where it came from."""
    with tempfile.TemporaryDirectory() as tmp:
        lvx = Path(tmp) / "stream.lvx"
        _, origin = build_lvx(lvx, seconds, capture)
        convert_recording(lvx, path)
    return origin


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bag", type=Path, help="use (or create) this .bag file")
    parser.add_argument("--capture", type=Path, default=REAL_CAPTURE, help="pcap to repeat")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--peer-repeat", type=int, default=1, help="runs of the (slow) peer")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = args.bag or Path(tmp) / "bench.bag"
        if not path.exists():
            start = time.perf_counter()
            origin = build_bag(path, args.seconds, args.capture)
            print(f"built {path} ({path.stat().st_size / 1e6:.1f} MB) from {origin} in "
                  f"{time.perf_counter() - start:.1f} s")  # fmt: skip
        run(args, path)


def best(cmd: list[str], repeat: int) -> tuple[float, float, str]:
    runs = [time_process(cmd) for _ in range(repeat)]
    return min(r[0] for r in runs), min(r[1] for r in runs), runs[0][2]


def run(args: argparse.Namespace, path: Path) -> None:
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, {os.cpu_count()} CPUs; "
          f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")  # fmt: skip
    compile_installed()
    wall, cpu, out = best([sys.executable, "-c", OURS, str(path)], args.repeat)
    points, imu = (int(v) for v in out.split())
    print(f"(a) ours, points + IMU as numpy (whole process): best wall {wall:.2f} s "
          f"({points / wall / 1e6:.1f} M points/s), best CPU {cpu:.2f} s "
          f"({points:,} points, {imu:,} IMU samples)")  # fmt: skip
    script = Path(sys.executable).parent / "lead-inspect"
    w_in, c_in, _ = best([str(script), str(path), "--json"], args.repeat)
    print(f"(b) lead-inspect --json (whole process): best wall {w_in:.2f} s, best CPU {c_in:.2f} s")
    w_peer, c_peer, out = best([sys.executable, "-c", PEER, str(path)], args.peer_repeat)
    peer_points, peer_imu = (int(v) for v in out.split())
    assert (peer_points, peer_imu) == (points, imu), (peer_points, peer_imu)
    print(f"(c) peer rosbags deserialize + numpy (whole process): wall {w_peer:.2f} s "
          f"({peer_points / w_peer / 1e6:.2f} M points/s), CPU {c_peer:.2f} s")  # fmt: skip
    print(f"speed ours / peer (peer time over ours, (a) vs (c)): wall {w_peer / wall:.1f}x, "
          f"CPU {c_peer / cpu:.1f}x")  # fmt: skip


if __name__ == "__main__":
    main()
