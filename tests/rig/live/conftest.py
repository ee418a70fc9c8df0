"""Helpers the live-sensor tests share: synthetic Tele-15 payloads, a fake sensor streaming them
on loopback, a client pointed at it, and waiting for a condition."""

from __future__ import annotations

import time

import numpy as np
import pytest

from rig.live.control import LidarControl
from rig.live.fake_sensor import FakeTele15, ReplayPackets
from rig.livox import cartesian_samples, encode_packets

# A heartbeat frame as published (Livox reference notes, OpenPyLivox's constants).
HEARTBEAT_SEQ0 = bytes.fromhex("aa010f0000000004d7000338ba8d0c")


def synthetic_payloads(n: int, start_ns: int = 1_000_000_000) -> np.ndarray:
    xyz = np.tile([[20.0, 1.0, -0.5]], (n * 96, 1))
    samples = cartesian_samples(2, xyz, np.full(n * 96, 40, np.uint8), np.full(n * 96, 0x10))
    stamps = (start_ns + np.arange(n, dtype=np.int64) * 399_360).astype(np.uint64)
    return encode_packets(2, samples, stamps)


@pytest.fixture
def fake():
    with FakeTele15(ReplayPackets.from_payloads(synthetic_payloads(8), 50_000)) as f:
        yield f


def client(fake, **kw) -> LidarControl:
    kw.setdefault("timeout_s", 0.3)
    return LidarControl(lidar_port=fake.address[1], **kw)


def wait_for(predicate, timeout_s: float = 3.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()
