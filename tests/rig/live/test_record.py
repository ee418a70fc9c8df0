"""record(): a whole session against the fake Tele-15, as a library call, with what it tells its
monitor on the way (the CLI's own tests run it end to end through lead-record)."""

from __future__ import annotations

import contextlib
import socket

import pytest

from rig.errors import FormatError, RigError
from rig.live.control import DiscoveredLidar
from rig.live.fake_sensor import FakeTele15, ReplayPackets
from rig.live.record import RecordOptions, RecordStatus, check_output, record
from rig.recording import LvxReader
from tests.rig.live.conftest import synthetic_payloads


class Events:
    """A RecordMonitor that keeps what it is told."""

    def __init__(self) -> None:
        self.lidars: list[DiscoveredLidar] = []
        self.statuses: list[RecordStatus] = []
        self.warnings: list[str] = []
        self.inside = False

    def found(self, lidar: DiscoveredLidar) -> None:
        self.lidars.append(lidar)

    def recording(self):
        @contextlib.contextmanager
        def loop():
            self.inside = True
            yield
            self.inside = False

        return loop()

    def status(self, status: RecordStatus) -> None:
        assert self.inside  # only while receiving
        self.statuses.append(status)

    def warning(self, message: str) -> None:
        self.warnings.append(message)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_record_discovers_connects_and_writes_what_the_sensor_sent(tmp_path):
    bport = free_udp_port()
    replay = ReplayPackets.from_payloads(synthetic_payloads(40), 50_000)
    events = Events()
    with FakeTele15(replay, broadcast_port=bport, broadcast_interval_s=0.05, keep_sent=True) as f:
        options = RecordOptions(
            discover=True,
            broadcast_port=bport,
            host_ip="127.0.0.1",
            data_port=0,
            cmd_port=0,
            max_packets=60,
        )
        result = record(tmp_path / "r.lvx", options, events)
    assert result.packets == 60 and not result.interrupted
    assert [p.payload for p in LvxReader(result.path).packages()] == f.sent[:60]
    assert result.lidar is not None and result.lidar.info.broadcast_code == "FAKETELE1500001"
    assert events.lidars == [result.lidar] and events.warnings == []
    assert events.statuses and events.statuses[-1].stats.packets <= 60
    assert result.status.stats.packets == 60 and result.status.gnss is None
    assert result.status.heartbeats_missed == 0
    assert f.stats.commands["start sampling"] == 1 and f.stats.commands["disconnect"] == 1


def test_record_refuses_other_outputs_and_needs_an_address_with_control(tmp_path):
    with pytest.raises(FormatError, match=r"output must end in \.lvx or \.pcap, got 'x\.las'"):
        check_output(tmp_path / "x.las")
    with pytest.raises(RigError, match="needs the LiDAR's address or discovery"):
        record(tmp_path / "x.pcap", RecordOptions(host_ip="127.0.0.1", data_port=0))
    assert list(tmp_path.iterdir()) == []
