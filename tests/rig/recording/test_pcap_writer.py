"""The pcap writer (rig.recording.PcapWriter) checked with our reader and with dpkt's
Ethernet/IP/UDP parsers."""

from __future__ import annotations

import dpkt
import numpy as np
import pytest

from rig.errors import FormatError, PacketError
from rig.recording import PcapReader, PcapWriter, datagram_buffer
from tests.conftest import PTP_T0, make_packets, tele15_stream
from tests.rig.recording.conftest import livox_frames, read_all


@pytest.mark.parametrize("nanosecond", [True, False])
def test_writer_frames_parse_with_dpkt(tmp_path, nanosecond):
    payloads, stamps = livox_frames(4)
    path = tmp_path / "w.pcap"
    with PcapWriter(path, nanosecond=nanosecond) as w:
        for p, t in zip(payloads, stamps):
            w.write(p, t, src=("10.222.1.12", 60001), dst=("10.222.1.1", 56001))
    with open(path, "rb") as f:
        rows = list(dpkt.pcap.Reader(f))
    assert len(rows) == len(payloads)
    for (ts, frame), p, t in zip(rows, payloads, stamps):
        eth = dpkt.ethernet.Ethernet(frame)
        ip = eth.data
        assert isinstance(ip, dpkt.ip.IP) and isinstance(ip.data, dpkt.udp.UDP)
        assert dpkt.in_cksum(bytes(frame[14:34])) == 0  # the IPv4 header checksum is valid
        assert (ip.src, ip.dst) == (bytes([10, 222, 1, 12]), bytes([10, 222, 1, 1]))
        assert (ip.data.sport, ip.data.dport, bytes(ip.data.data)) == (60001, 56001, p)
        assert ip.len == 28 + len(p) and ip.data.ulen == 8 + len(p)
        if nanosecond:
            assert int(ts * 10**9) == t
        else:
            assert round(float(ts) * 1e6) == t // 1000
    _, got, ts, _, _ = read_all(path)
    assert got == payloads
    assert ts == (stamps if nanosecond else [t // 1000 * 1000 for t in stamps])


def test_write_many_equals_write(tmp_path):
    pk = make_packets(2, 20, seed=2)
    stamps = pk.stamps_ns + 5
    with PcapWriter(tmp_path / "a.pcap") as w:
        for row, t in zip(pk.rows, stamps):
            w.write(row.tobytes(), int(t))
    with PcapWriter(tmp_path / "b.pcap") as w:
        w.write_many(pk.rows, stamps)
    with PcapWriter(tmp_path / "c.pcap") as w:
        w.write_many(pk.payloads(), stamps)
    a = (tmp_path / "a.pcap").read_bytes()
    assert a == (tmp_path / "b.pcap").read_bytes() == (tmp_path / "c.pcap").read_bytes()


def test_write_many_variable_lengths_and_per_datagram_sources(tmp_path):
    stream = tele15_stream(30)
    n = len(stream.payloads)
    ports = np.where(stream.is_imu, 60003, 60001)
    ips = np.full(n, 0x0ADE010C, np.uint32)
    buf, offsets, lengths = datagram_buffer(stream.payloads)
    with PcapWriter(tmp_path / "v.pcap") as w:
        w.write_datagrams(buf, offsets, lengths, stream.stamps_ns, src_ips=ips, src_ports=ports)
    _, got, ts, sports, _ = read_all(tmp_path / "v.pcap")
    assert got == stream.payloads and ts == stream.stamps_ns.tolist()
    assert sports == ports.tolist()
    with open(tmp_path / "v.pcap", "rb") as f:
        for _, frame in dpkt.pcap.Reader(f):
            assert dpkt.in_cksum(bytes(frame[14:34])) == 0
            assert dpkt.ethernet.Ethernet(frame).data.src == bytes([10, 222, 1, 12])


def test_writer_leaves_no_file_on_error(tmp_path):
    path = tmp_path / "x.pcap"
    with pytest.raises(RuntimeError), PcapWriter(path) as w:
        w.write(b"\x05" * 42, PTP_T0)
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(FormatError, match="capture times must be 0 to 2"), PcapWriter(path) as w:
        w.write(b"abc", -1)
    with pytest.raises(FormatError, match="expected an IPv4 address"), PcapWriter(path) as w:
        w.write(b"abc", 0, src=("not-an-ip", 1))
    with pytest.raises(PacketError, match="UDP payloads must be 0 to 65507"), PcapWriter(path) as w:
        w.write(bytes(70000), 0)
    assert list(tmp_path.iterdir()) == []


def test_writer_is_fast_enough_for_a_minute_of_traffic(tmp_path):
    # 150,000 datagrams (60 s of Tele-15) in one vectorised call: a functional check that the
    # vectorised path handles the volume; the speed itself is reported by the bench.
    pk = make_packets(2, 1000, seed=3)
    rows = np.tile(pk.rows, (150, 1))
    stamps = PTP_T0 + np.arange(len(rows), dtype=np.int64) * 399_360
    with PcapWriter(tmp_path / "big.pcap") as w:
        w.write_many(rows, stamps)
    assert (tmp_path / "big.pcap").stat().st_size == 24 + 150_000 * (16 + 42 + 1362)
    chunks = list(PcapReader(tmp_path / "big.pcap").datagram_chunks())
    assert sum(len(c) for c in chunks) == 150_000
    assert chunks[-1].capture_ns[-1] == stamps[-1]
