"""Helpers the recording tests share: captures and LVX files built from synthetic packets, and
what a reader gives back from them."""

from __future__ import annotations

import numpy as np

from rig.livox import LidarPoints
from rig.recording import LvxDevice, LvxReader, PcapReader, Recording
from tests.conftest import PTP_T0, imu_packets, make_packets, pcap_file, tele15_stream, udp_frame

T0 = 1_726_588_075_123_456_789  # capture time, ns since the epoch


def pcap_of(payloads, stamps=None) -> bytes:
    """A libpcap file of the payloads (Ethernet/IPv4/UDP to the Livox port), captured at `stamps`
    (default PTP_T0, PTP_T0 + 1 ns, ...)."""
    stamps = stamps if stamps is not None else [PTP_T0 + i for i in range(len(payloads))]
    return pcap_file([(int(t), udp_frame(p)) for t, p in zip(stamps, payloads)])


def all_points(rec: Recording) -> LidarPoints:
    return LidarPoints.concat([b.points for b in rec.chunks()])


def read_all(path, **kw):
    """(reader, payloads, capture times, source ports, destination ports) of a capture."""
    reader = PcapReader(path, **kw)
    payloads, stamps, sports, dports = [], [], [], []
    for chunk in reader.datagram_chunks():
        payloads += chunk.payloads()
        stamps += chunk.capture_ns.tolist()
        sports += chunk.src_port.tolist()
        dports += chunk.dst_port.tolist()
    return reader, payloads, stamps, sports, dports


def livox_frames(n=5, seed=0):
    """n point packets (and the IMU packets of their span), with capture times 1 us apart."""
    stream = tele15_stream(n, seed=seed)
    return stream.payloads, [T0 + 1000 * i for i in range(len(stream.payloads))]


def devices_like_conftest(n: int) -> list[LvxDevice]:
    """The device infos conftest.lvx_file writes."""
    pose = [float(np.float32(v)) for v in (0.5, -1.0, 2.0, 0.1, 0.2, 0.3)]  # stored as f32
    return [LvxDevice(f"SN{i:013d}", "", i, 2, True, *pose) for i in range(n)]


def packages(reader: LvxReader) -> list[tuple[int, bytes]]:
    return [(p.device_index, p.payload) for p in reader.packages()]


def two_device_frames():
    a, b, imu = make_packets(2, 3, seed=1), make_packets(5, 2, seed=2), imu_packets(2)
    return [
        [(0, a.payloads()[0]), (1, b.payloads()[0]), (0, imu.payloads()[0])],
        [(0, a.payloads()[1]), (1, b.payloads()[1])],
        [],
        [(0, imu.payloads()[1]), (0, a.payloads()[2])],
    ]
