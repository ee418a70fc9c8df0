"""The control client (LidarControl, discover) against the fake Tele-15 on loopback."""

from __future__ import annotations

import socket

import pytest

from rig.errors import ControlError
from rig.live import protocol as p
from rig.live.control import DiscoveredLidar, LidarControl, discover
from rig.live.fake_sensor import FakeTele15, ReplayPackets
from rig.timebase import UtcTime
from tests.rig.live.conftest import client, synthetic_payloads, wait_for


def test_connect_heartbeat_sampling_set_utc_disconnect(fake):
    with client(fake, heartbeat_interval_s=0.05) as ctl:
        ctl.connect("127.0.0.1", "127.0.0.1", data_port=40001, cmd_port=0, sensor_port=40002)
        assert ctl.connected
        assert fake.handshake == p.HandshakeRequest(
            "127.0.0.1", 40001, ctl.handshake.cmd_port, 40002
        )
        assert ctl.handshake.cmd_port != 0
        ack = ctl.heartbeat()
        status = int.from_bytes(fake.packets.payloads[0][4:8], "little")
        assert ack == p.HeartbeatAck(0, p.WorkState.NORMAL, 0, status)
        assert wait_for(lambda: ctl.heartbeats_acked >= 2)
        ctl.start_sampling()
        assert fake.sampling
        ctl.set_utc(UtcTime(2024, 9, 17, 15, 47, 55))
        assert fake.utc_request == p.SetUtcRequest(2024, 9, 17, 15, 2_875_000_000)
        ctl.stop_sampling()
        assert not fake.sampling
        ctl.disconnect()
        assert not ctl.connected and not fake.connected
    assert fake.stats.commands["disconnect"] == 1
    assert fake.stats.commands["heartbeat"] >= 3


def test_discover_finds_the_broadcast_on_loopback():
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # a free port for the broadcasts
    packets = ReplayPackets.from_payloads(synthetic_payloads(2))
    with FakeTele15(packets, broadcast_port=port, broadcast_interval_s=0.05) as fake:
        found = discover(3.0, bind_ip="127.0.0.1", port=port)
    assert found == DiscoveredLidar("127.0.0.1", fake.address[1], fake.info)
    assert found.info.broadcast_code == "FAKETELE1500001" and found.info.dev_type == 2


def test_discover_times_out_with_a_clear_message():
    with pytest.raises(ControlError, match=r"no LiDAR broadcast on 127.0.0.1:\d+ within 0.1 s"):
        discover(0.1, bind_ip="127.0.0.1", port=0)


def test_no_answer_gives_up_after_the_retries():
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    try:
        ctl = LidarControl(lidar_port=silent.getsockname()[1], timeout_s=0.05, retries=2)
        with pytest.raises(ControlError, match=r"no ACK to handshake from 127.0.0.1:\d+ after 2 tries of 0.05 s"):  # fmt: skip
            ctl.connect("127.0.0.1", "127.0.0.1", cmd_port=0)
        assert not ctl.connected
        received = 0
        silent.settimeout(0.5)
        while received < 2:
            data, _ = silent.recvfrom(2048)
            assert p.decode_frame(data).command == p.HANDSHAKE
            received += 1
    finally:
        silent.close()


def test_requests_need_a_connection():
    with pytest.raises(ControlError, match="cannot send start/stop sampling: not connected"):
        LidarControl().start_sampling()


def test_refused_handshake_is_a_control_error(fake):
    # Bound to the wildcard address, the client announces 0.0.0.0: not loopback, so refused.
    with client(fake) as ctl:
        with pytest.raises(ControlError, match="LiDAR refused handshake: ret_code 1, expected 0"):
            ctl.connect("127.0.0.1", "0.0.0.0", cmd_port=0)
        assert not ctl.connected
