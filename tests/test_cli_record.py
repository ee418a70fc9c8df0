"""lead-record end to end against the fake Tele-15 on loopback: what it records reads back as
exactly the datagrams the sensor sent."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import cli
from rig.live import FakeTele15, ReplayPackets
from rig.livox import TimestampType, cartesian_samples, encode_packets, imu_samples
from rig.nmea import format_rmc
from rig.recording import LvxReader, PcapReader, open_recording

ROOT = Path(__file__).resolve().parents[1]
CAPTURE = Path(__file__).resolve().parents[1].parent / "shared/data/livox_tele15_small.pcap"
needs_capture = pytest.mark.skipif(not CAPTURE.exists(), reason=f"real capture absent: {CAPTURE}")

LOOPBACK = ["--host-ip", "127.0.0.1", "--data-port", "0", "--cmd-port", "0"]


def synthetic_stream(n_points: int = 240, imu_every: int = 12) -> list[bytes]:
    """Type-2 packets with distinct contents and increasing stamps, an IMU packet every 12."""
    xyz = np.zeros((n_points * 96, 3))
    xyz[:, 0] = np.repeat(10.0 + np.arange(n_points) * 0.01, 96)
    xyz[:, 1] = np.tile(np.linspace(-1, 1, 96), n_points)
    refl = np.full(n_points * 96, 30, np.uint8)
    stamps = (2_000_000_000 + np.arange(n_points) * 399_360).astype(np.uint64)
    rows = encode_packets(2, cartesian_samples(2, xyz, refl, np.full(n_points * 96, 0x10)), stamps)
    out: list[bytes] = []
    for i, row in enumerate(rows):
        out.append(row.tobytes())
        if i % imu_every == imu_every - 1:
            imu = imu_samples(np.array([[0.0, 0.01 * i, 0.0]]), np.array([[0.0, 0.0, 1.0]]))
            out.append(encode_packets(6, imu, stamps[i : i + 1])[0].tobytes())
    return out


def recorded_payloads(path: Path) -> list[bytes]:
    if path.suffix == ".pcap":
        return [p for ch in PcapReader(path).datagram_chunks() for p in ch.payloads()]
    return [pkg.payload for pkg in LvxReader(path).packages()]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_record(capsys, argv) -> tuple[int, str, str]:
    rc = cli.record_main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


@needs_capture
@pytest.mark.parametrize("suffix", [".pcap", ".lvx"])
def test_records_the_real_capture_replayed_by_the_fake(tmp_path, capsys, suffix):
    replay = ReplayPackets.from_capture(CAPTURE)
    out = tmp_path / f"rec{suffix}"
    with FakeTele15(replay) as fake:
        argv = [out, "--lidar-ip", "127.0.0.1", "--lidar-port", fake.address[1], *LOOPBACK]
        rc, stdout, _ = run_record(capsys, [*argv, "--packets", len(replay.payloads)])
    assert rc == 0, stdout
    # One pass of the replay is the capture itself, byte for byte.
    assert recorded_payloads(out) == list(replay.payloads)
    commands = dict(fake.stats.commands)
    commands.pop("heartbeat", None)  # one a second: none or one in this short run
    assert commands == {"handshake": 1, "start sampling": 1, "stop sampling": 1, "disconnect": 1}
    with open_recording(out) as rec:
        batches = list(rec.chunks())
    packets = np.concatenate([b.packets for b in batches])
    assert len(packets) == 1000 and int((packets["data_type"] == 2).sum()) == 926
    assert sum(len(b.points) for b in batches) == 926 * 96
    assert f"recorded {out} (1000 packets)" in stdout
    assert "packets 1000" in stdout and "bad 0" in stdout and "gaps 0 (0 missing)" in stdout


@pytest.mark.parametrize("suffix", [".pcap", ".lvx"])
def test_records_a_synthetic_stream_found_by_discovery(tmp_path, capsys, suffix):
    stream = synthetic_stream()
    bport = free_udp_port()
    out = tmp_path / f"syn{suffix}"
    replay = ReplayPackets.from_payloads(stream, 40_000)
    with FakeTele15(
        replay, broadcast_port=bport, broadcast_interval_s=0.05, keep_sent=True
    ) as fake:
        argv = [out, "--discover", "--broadcast-port", bport, *LOOPBACK, "--packets", 500]
        rc, stdout, stderr = run_record(capsys, argv)
    assert rc == 0, stderr
    assert f"found LiDAR FAKETELE1500001 at 127.0.0.1:{fake.address[1]}" in stderr
    got = recorded_payloads(out)
    assert len(got) == 500 and got == fake.sent[:500]
    assert got[: len(stream)] == stream  # the first pass unchanged, the next one restamped
    if suffix == ".lvx":
        (device,) = LvxReader(out).devices
        assert device.broadcast_code == "FAKETELE1500001" and device.device_type == 2
    else:  # pcap keeps each datagram's real source port: points and IMU come from two
        chunks = list(PcapReader(out).datagram_chunks())
        ports = np.concatenate([ch.src_port for ch in chunks])
        is_imu = np.array([p[9] == 6 for p in got])
        assert set(ports[is_imu].tolist()) == {fake.imu_source[1]}
        assert set(ports[~is_imu].tolist()) == {fake.point_source[1]}
    assert "gaps 0 (0 missing)" in stdout and "time jumps 0" in stdout


def test_listen_only_records_a_stream_without_control(tmp_path, capsys):
    port = free_udp_port()
    replay = ReplayPackets.from_payloads(synthetic_stream(60), 200_000)
    out = tmp_path / "listen.pcap"
    with FakeTele15(replay, stream_to=("127.0.0.1", port), keep_sent=True) as fake:
        argv = [out, "--no-control", "--host-ip", "127.0.0.1", "--data-port", port]
        rc, _, _ = run_record(capsys, [*argv, "--packets", 100])
    assert rc == 0
    got = recorded_payloads(out)
    start = fake.sent.index(got[0])  # the fake streamed before the recorder listened
    assert len(got) == 100 and got == fake.sent[start : start + 100]
    assert fake.stats.commands == {}


class NmeaServer:
    """A TCP port on loopback that sends NMEA lines once a client connects (pyserial's
    socket:// URL reads it like a serial port)."""

    def __init__(self, lines: list[str]) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(1)
        self.sock.settimeout(5.0)
        self.url = f"socket://127.0.0.1:{self.sock.getsockname()[1]}"
        self.lines = lines
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        conn, _ = self.sock.accept()
        with conn:
            for line in self.lines:
                conn.sendall(line.encode() + b"\r\n")
                time.sleep(0.05)
            time.sleep(2.0)  # keep the port open while the recording runs

    def close(self) -> None:
        self.sock.close()


def test_gnss_sync_makes_the_recorded_packets_gps_stamped(tmp_path, capsys):
    utc_ns = 1_726_588_075 * 10**9
    lines = ["$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47"]
    lines += [format_rmc(utc_ns + k * 10**9, 48.1, 11.5) for k in range(3)]
    server = NmeaServer(lines)
    replay = ReplayPackets.from_payloads(synthetic_stream(), 100_000)
    out = tmp_path / "gps.lvx"
    try:
        with FakeTele15(replay) as fake:
            argv = [out, "--lidar-ip", "127.0.0.1", "--lidar-port", fake.address[1], *LOOPBACK]
            rc, stdout, stderr = run_record(
                capsys, [*argv, "--gnss", server.url, "--duration", 0.6]
            )
    finally:
        server.close()
    assert rc == 0, stderr
    assert fake.stats.commands["set UTC"] >= 1
    with open_recording(out) as rec:
        packets = np.concatenate([b.packets for b in rec.chunks()])
    types = packets["timestamp_type"]
    first = int(np.argmax(types == TimestampType.GPS))
    assert types[first] == TimestampType.GPS and np.all(types[first:] == TimestampType.GPS)
    assert abs(int(packets["timestamp_ns"][first]) - utc_ns) < 10**9
    assert "set-UTC" in stdout


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["x.las", "--lidar-ip", "127.0.0.1"], "output must end in .lvx or .pcap, got 'x.las'"),
        (["x.pcap"], "give --lidar-ip or --discover"),
        (["x.pcap", "--no-control", "--gnss", "loop://"], "--gnss needs the control link"),
        (["x.pcap", "--no-control", "--packets", "0"], "--packets must be > 0"),
    ],
)
def test_bad_arguments_are_one_line_and_exit_2(tmp_path, capsys, argv, message):
    rc, _, err = run_record(capsys, [tmp_path / argv[0], *argv[1:]])
    assert rc == 2
    assert err.count("\n") == 1 and message in err and err.startswith("lead-record: error:")


def test_a_silent_lidar_fails_cleanly_without_a_file(tmp_path, capsys):
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    out = tmp_path / "none.pcap"
    try:
        argv = [out, "--lidar-ip", "127.0.0.1", "--lidar-port", silent.getsockname()[1], *LOOPBACK]
        rc, _, err = run_record(capsys, [*argv, "--timeout", 0.1])
    finally:
        silent.close()
    assert rc == 2 and err.count("\n") == 1
    assert "no ACK to handshake from 127.0.0.1" in err and "after 3 tries of 0.1 s" in err
    assert list(tmp_path.iterdir()) == []


def test_no_packets_is_an_error_and_leaves_no_file(tmp_path, capsys):
    out = tmp_path / "empty.lvx"
    argv = [out, "--no-control", "--host-ip", "127.0.0.1", "--data-port", 0, "--duration", 0.2]
    rc, _, err = run_record(capsys, argv)
    assert rc == 2 and "no Livox packets arrived on 127.0.0.1" in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_or_sigterm_finishes_a_valid_file(tmp_path, sig):
    """systemd, docker and `timeout` stop with SIGTERM: it ends a recording as Ctrl-C does."""
    replay = ReplayPackets.from_payloads(synthetic_stream(), 400_000)
    out = tmp_path / "int.pcap"
    with FakeTele15(replay) as fake:
        cmd = [
            sys.executable, "-c", "import sys, cli; sys.exit(cli.record_main(sys.argv[1:]))",
            str(out), "--lidar-ip", "127.0.0.1", "--lidar-port", str(fake.address[1]), *LOOPBACK,
        ]  # fmt: skip
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 20.0
            while fake.stats.packets_sent < 200 and time.monotonic() < deadline:
                time.sleep(0.02)
            assert fake.stats.packets_sent >= 200, "the recorder never started sampling"
            proc.send_signal(sig)
            stdout, _ = proc.communicate(timeout=20.0)
        finally:
            proc.kill()
    assert proc.returncode == 0
    assert "interrupted" in stdout
    got = recorded_payloads(out)
    k = min(len(got), len(replay.payloads))
    assert k > 0 and got[:k] == list(replay.payloads[:k])
    assert fake.stats.commands.get("stop sampling") == 1 and fake.stats.commands["disconnect"] == 1
    assert not [p for p in tmp_path.iterdir() if p.name != out.name]  # no temporary file left
