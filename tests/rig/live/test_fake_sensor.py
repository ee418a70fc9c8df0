"""The fake Tele-15 answers as a real one: it refuses what a sensor refuses, ignores bad frames,
and drops a link without heartbeats."""

from __future__ import annotations

import socket

from rig.live import protocol as p
from rig.live.fake_sensor import FakeTele15, ReplayPackets
from tests.rig.live.conftest import HEARTBEAT_SEQ0, client, synthetic_payloads, wait_for


def raw_request(fake, frame: bytes) -> p.ControlFrame:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        s.settimeout(1.0)
        s.sendto(frame, fake.address)
        return p.decode_frame(s.recvfrom(2048)[0])


def test_fake_refuses_commands_before_handshake_and_non_loopback_hosts(fake):
    ack = raw_request(fake, p.sampling_frame(True, 5))
    assert (ack.cmd_type, ack.seq, ack.command) == (p.CmdType.ACK, 5, p.SAMPLING)
    assert p.GenericAck.unpack(ack.data).ret_code == p.RET_FAIL
    # Nothing is ever sent to a non-loopback address: the handshake itself is refused.
    ack = raw_request(fake, p.handshake_frame(p.HandshakeRequest("10.1.2.3", 1, 2, 3), 6))
    assert p.GenericAck.unpack(ack.data).ret_code == p.RET_FAIL
    assert not fake.connected


def test_fake_answers_unknown_commands_with_failure(fake):
    ack = raw_request(fake, p.ControlFrame(p.CmdType.CMD, 9, 1, 0x55).encode())
    assert (ack.seq, ack.command) == (9, (1, 0x55))
    assert p.GenericAck.unpack(ack.data).ret_code == p.RET_FAIL


def test_fake_ignores_bad_frames_and_drops_the_link_without_heartbeats():
    packets = ReplayPackets.from_payloads(synthetic_payloads(4), 50_000)
    with FakeTele15(packets, heartbeat_timeout_s=0.5) as fake:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(HEARTBEAT_SEQ0[:-1] + b"\0", fake.address)
        assert wait_for(lambda: fake.stats.bad_frames == 1)
        # heartbeat_interval_s far above the fake's timeout: the link drops.
        with client(fake, heartbeat_interval_s=60.0) as ctl:
            ctl.connect("127.0.0.1", "127.0.0.1", cmd_port=0)
            ctl.start_sampling()
            assert fake.sampling
            assert wait_for(lambda: not fake.connected)
            assert not fake.sampling
