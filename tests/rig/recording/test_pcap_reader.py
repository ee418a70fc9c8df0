"""pcap / pcapng reading (rig.recording.PcapReader) against files laid out byte by byte, every
corruption case, and bounded memory."""

from __future__ import annotations

import struct

import pytest

from rig.errors import FormatError, PacketError
from rig.recording import PcapReader
from tests.conftest import (
    LINKTYPES,
    imu_packets,
    make_packets,
    pcap_file,
    pcap_record,
    pcapng_file,
    real_datagrams,
    requires_real_capture,
    udp_frame,
    write,
)
from tests.rig.recording.conftest import T0, livox_frames, read_all


@pytest.mark.parametrize("byte_order", ["<", ">"])
@pytest.mark.parametrize("nanosecond", [True, False])
def test_pcap_both_byte_orders_and_resolutions(tmp_path, byte_order, nanosecond):
    payloads, stamps = livox_frames(6)
    frames = [(t, udp_frame(p)) for t, p in zip(stamps, payloads)]
    path = write(
        tmp_path, "a.pcap", pcap_file(frames, byte_order=byte_order, nanosecond=nanosecond)
    )
    reader, got, ts, sports, dports = read_all(path)
    assert got == payloads
    assert ts == [t if nanosecond else t // 1000 * 1000 for t in stamps]
    assert set(dports) == {56001} and set(sports) == {60001}
    assert reader.format == "pcap" and reader.nanosecond == nanosecond and reader.linktype == 1
    assert reader.skipped == {} and reader.bad == {}


@pytest.mark.parametrize("byte_order", ["<", ">"])
@pytest.mark.parametrize("tsresol", [9, 6, None])
def test_pcapng(tmp_path, byte_order, tsresol):
    payloads, stamps = livox_frames(4)
    frames = [(t, udp_frame(p)) for t, p in zip(stamps, payloads)]
    path = write(tmp_path, "a.pcapng", pcapng_file(frames, byte_order=byte_order, tsresol=tsresol))
    reader, got, ts, _, _ = read_all(path)
    assert reader.format == "pcapng"
    assert got == payloads
    assert ts == [t if tsresol == 9 else t // 1000 * 1000 for t in stamps]


def test_pcapng_interfaces_with_different_link_types(tmp_path):
    payloads, stamps = livox_frames(4)
    frames = [(stamps[0], udp_frame(payloads[0])), (stamps[1], udp_frame(payloads[1], link="sll")),
              (stamps[2], udp_frame(payloads[2], link="raw")), (stamps[3], b"\x00" * 30)]  # fmt: skip
    data = pcapng_file(
        frames, interfaces=[(1, 9), (113, 6), (101, 9), (147, 9)], frame_interfaces=[0, 1, 2, 3]
    )
    reader, got, ts, _, _ = read_all(write(tmp_path, "m.pcapng", data))
    assert got == payloads[:3]
    assert ts == [stamps[0], stamps[1] // 1000 * 1000, stamps[2]]
    assert reader.skipped == {"link_type": 1}


@pytest.mark.parametrize("link", ["ethernet", "sll", "sll2", "raw", "null"])
@pytest.mark.parametrize("ipv6", [False, True])
def test_link_types(tmp_path, link, ipv6):
    payloads, stamps = livox_frames(3)
    frames = [(t, udp_frame(p, link=link, ipv6=ipv6)) for t, p in zip(stamps, payloads)]
    path = write(tmp_path, "l.pcap", pcap_file(frames, linktype=LINKTYPES[link]))
    _, got, _, _, _ = read_all(path)
    assert got == payloads


@pytest.mark.parametrize("linktype", [228, 229])
def test_bare_ipv4_and_ipv6_link_types(tmp_path, linktype):
    payloads, stamps = livox_frames(2)
    frames = [(t, udp_frame(p, link="raw", ipv6=linktype == 229)) for t, p in zip(stamps, payloads)]
    _, got, _, _, _ = read_all(write(tmp_path, "r.pcap", pcap_file(frames, linktype=linktype)))
    assert got == payloads


@pytest.mark.parametrize("vlan", [(5,), (100, 200)])
def test_vlan_tags(tmp_path, vlan):
    payloads, stamps = livox_frames(2)
    frames = [(t, udp_frame(p, vlan=vlan)) for t, p in zip(stamps, payloads)]
    _, got, _, _, _ = read_all(write(tmp_path, "v.pcap", pcap_file(frames)))
    assert got == payloads


def strict_raises_lenient_counts(path, message: str):
    """Strict reading stops with a FormatError matching `message`; lenient reading goes on.
    Returns (the lenient reader, the payloads it read)."""
    with pytest.raises(FormatError, match=message):
        read_all(path)
    reader, got, _, _, _ = read_all(path, strict=False)
    return reader, got


def mixed_traffic():
    """Livox datagrams among traffic that must be skipped, with the expected skip counts."""
    pts = make_packets(2, 3, seed=1).payloads()
    imu = imu_packets(1).payloads()
    arp = bytes.fromhex("ffffffffffff 020000000001 0806") + bytes(28)
    frames = [
        udp_frame(pts[0]),
        arp,
        udp_frame(pts[1], protocol=6),  # TCP
        udp_frame(imu[0], src=("10.222.1.12", 60003)),
        udp_frame(pts[2], fragment=True),
        udp_frame(b"\x12\x34" + bytes(40), dst=("10.222.1.1", 53)),  # DNS-like, other port
        udp_frame(b"hello", dst=("10.222.1.1", 56001)),  # not Livox, on the Livox port
        udp_frame(pts[2], ipv6=True, fragment=True),
        udp_frame(pts[2]),
    ]
    expected = [pts[0], imu[0], pts[2]]
    return frames, expected


def test_non_livox_traffic_is_skipped_and_counted(tmp_path):
    frames, expected = mixed_traffic()
    path = write(tmp_path, "mix.pcap", pcap_file([(T0 + i, f) for i, f in enumerate(frames)]))
    reader, got, _, _, _ = read_all(path)
    assert got == expected
    assert reader.skipped == {"non_ip": 1, "non_udp": 1, "fragment": 2, "non_livox": 2}
    # With the Livox port given, only port 56001 datagrams count; "hello" then is a bad packet.
    reader, got, _, _, _ = read_all(path, port=56001, strict=False)
    assert got == [*expected[:2], b"hello", expected[2]]
    assert reader.skipped == {"non_ip": 1, "non_udp": 1, "fragment": 2, "port": 1}
    chunks = list(reader.chunks())
    assert sum(b.bad.get("truncated", 0) for b in chunks) == 1
    with pytest.raises(PacketError, match="datagram of 5 bytes is shorter than the 18-byte"):
        list(PcapReader(path, port=56001).chunks())


def test_port_filter_other_port(tmp_path):
    frames, _ = mixed_traffic()
    path = write(tmp_path, "mix.pcap", pcap_file([(T0, f) for f in frames]))
    _, got, _, _, dports = read_all(path, port=53)
    assert len(got) == 1 and dports == [53]


def test_chunks_hold_about_a_block_of_datagrams(tmp_path):
    payloads, stamps = livox_frames(300)
    path = write(
        tmp_path, "c.pcap", pcap_file([(t, udp_frame(p)) for t, p in zip(stamps, payloads)])
    )
    chunks = list(PcapReader(path, block_size=64 * 1024).datagram_chunks())
    assert len(chunks) > 5
    assert [p for c in chunks for p in c.payloads()] == payloads
    c = chunks[1]
    # Offsets point into the block read from the file: base_offset + offset is the file offset.
    data = path.read_bytes()
    off = c.base_offset + int(c.offsets[0])
    assert data[off : off + int(c.lengths[0])] == c.payloads()[0]


def good_capture(n=5):
    payloads, stamps = livox_frames(n)
    return pcap_file([(t, udp_frame(p)) for t, p in zip(stamps, payloads)]), payloads


def test_truncated_pcap_mid_record(tmp_path):
    data, payloads = good_capture()
    rec = 16 + 42 + len(payloads[0])
    for cut in (24 + rec + 7, 24 + rec + 20, len(data) - 1):
        path = write(tmp_path, "t.pcap", data[:cut])
        with pytest.raises(
            FormatError, match=r"pcap file is truncated: the record at byte \d+"
        ) as e:
            read_all(path)
        assert e.value.offset <= cut
        reader, got, _, _, _ = read_all(path, strict=False)
        assert got == payloads[: len(got)] and len(got) >= 1
        assert reader.bad == {"truncated_tail": 1}


def test_truncated_and_bad_file_headers(tmp_path):
    data, _ = good_capture()
    with pytest.raises(FormatError, match="pcap file header is truncated or invalid"):
        PcapReader(write(tmp_path, "h.pcap", data[:20]))
    with pytest.raises(FormatError, match=r"expected a pcap magic .* got deadbeef"):
        PcapReader(write(tmp_path, "m.pcap", b"\xde\xad\xbe\xef" + data[4:]))
    with pytest.raises(FormatError, match="got an empty file"):
        PcapReader(write(tmp_path, "e.pcap", b""))
    bad_link = data[:20] + struct.pack("<I", 147) + data[24:]
    with pytest.raises(FormatError, match="pcap link type 147 is not supported"):
        PcapReader(write(tmp_path, "k.pcap", bad_link))


def test_header_only_capture_is_empty(tmp_path):
    data, _ = good_capture()
    reader, got, _, _, _ = read_all(write(tmp_path, "h.pcap", data[:24]))
    assert got == [] and reader.bad == {}


def test_snaplen_truncated_livox_datagram(tmp_path):
    payloads, stamps = livox_frames(3)
    frame = udp_frame(payloads[1])
    records = pcap_record(stamps[0], udp_frame(payloads[0]))
    records += pcap_record(stamps[1], frame, caplen=200, origlen=len(frame))
    records += pcap_record(stamps[2], udp_frame(payloads[2]))
    path = write(tmp_path, "s.pcap", pcap_file([]) + records)
    message = r"UDP datagram of \d+ bytes is cut at 200 captured bytes"
    reader, got = strict_raises_lenient_counts(path, message)
    assert got == [payloads[0], payloads[2]] and reader.bad == {"snaplen": 1}


def test_corrupt_record_header_stops_the_walk(tmp_path):
    data, payloads = good_capture(3)
    rec = 16 + 42 + len(payloads[0])
    bad = bytearray(data)
    struct.pack_into("<I", bad, 24 + rec + 8, 10**9)  # captured length of the 2nd record
    path = write(tmp_path, "r.pcap", bytes(bad))
    with pytest.raises(FormatError, match="captured length 1000000000, expected at most") as e:
        read_all(path)
    assert e.value.offset == 24 + rec
    reader, got, _, _, _ = read_all(path, strict=False)
    assert got == payloads[:1] and reader.bad == {"record": 1}


def test_caplen_above_origlen_is_a_bad_record(tmp_path):
    payloads, stamps = livox_frames(2)
    frame = udp_frame(payloads[0])
    records = pcap_record(stamps[0], frame, origlen=len(frame) - 1)
    records += pcap_record(stamps[1], udp_frame(payloads[1]))
    path = write(tmp_path, "o.pcap", pcap_file([]) + records)
    reader, got = strict_raises_lenient_counts(path, "captures 1404 bytes of a 1403-byte packet")
    assert got == payloads[1:2] and reader.bad == {"record": 1}


def test_a_tail_of_zero_padding_is_a_bad_record_not_short_frames(tmp_path):
    data, payloads = good_capture(3)
    path = write(tmp_path, "z.pcap", data + bytes(16 * 1000))  # a wiped or preallocated tail
    with pytest.raises(FormatError, match=r"record of a 0-byte packet \(zero padding\?\)") as e:
        read_all(path)
    assert e.value.offset == len(data)
    reader, got, _, _, _ = read_all(path, strict=False)
    assert got == payloads and reader.bad == {"record": 1000} and reader.skipped == {}


def test_a_capture_without_livox_datagrams_is_refused_when_strict(tmp_path):
    not_livox = b"\x04" + bytes(30)  # protocol version 4
    frames = [udp_frame(b"hello", dst=("10.222.1.1", 53)), udp_frame(not_livox)]
    path = write(tmp_path, "dns.pcap", pcap_file([(T0 + i, f) for i, f in enumerate(frames)]))
    with pytest.raises(FormatError, match=r"no Livox datagram among its frames \(skipped: "
                       r"non_livox 2\); --port N"):  # fmt: skip
        read_all(path)
    with pytest.raises(FormatError, match=r"no datagram to UDP port 56002 .*skipped: port 2"):
        read_all(path, port=56002)
    reader, got, _, _, _ = read_all(path, strict=False)
    assert got == [] and reader.skipped == {"non_livox": 2}
    _, got, _, _, _ = read_all(path, port=53)  # a port given: its datagrams, Livox or not
    assert got == [b"hello"]


def test_inconsistent_udp_length(tmp_path):
    payloads, stamps = livox_frames(2)
    frames = [
        (stamps[0], udp_frame(payloads[0], udp_length=5000)),
        (stamps[1], udp_frame(payloads[1])),
    ]
    path = write(tmp_path, "u.pcap", pcap_file(frames))
    reader, got = strict_raises_lenient_counts(path, "malformed frame: inconsistent UDP length")
    assert got == payloads[1:2] and reader.bad == {"malformed": 1}


def test_pcapng_bad_blocks(tmp_path):
    payloads, stamps = livox_frames(3)
    data = pcapng_file([(t, udp_frame(p)) for t, p in zip(stamps, payloads)])
    # The third block (first packet) starts after the SHB (28 bytes) and the IDB.
    shb = 28
    idb = struct.unpack_from("<I", data, shb + 4)[0]
    first = shb + idb
    bad = bytearray(data)
    struct.pack_into("<I", bad, first + 4, 13)
    with pytest.raises(FormatError, match="pcapng block length 13, expected a multiple of 4"):
        read_all(write(tmp_path, "b.pcapng", bytes(bad)))
    reader, got, _, _, _ = read_all(write(tmp_path, "b.pcapng", bytes(bad)), strict=False)
    assert got == [] and reader.bad == {"block": 1}
    with pytest.raises(FormatError, match="pcapng file is truncated"):
        read_all(write(tmp_path, "t.pcapng", data[:-10]))
    reader, got, _, _, _ = read_all(write(tmp_path, "t.pcapng", data[:-10]), strict=False)
    assert got == payloads[:2] and reader.bad == {"truncated_tail": 1}
    with pytest.raises(FormatError, match="pcapng file is truncated: the block at byte 0 needs 28"):
        PcapReader(write(tmp_path, "h.pcapng", data[:20]))
    with pytest.raises(FormatError, match="pcapng section header is truncated"):
        PcapReader(write(tmp_path, "h.pcapng", data[:10]))
    with pytest.raises(FormatError, match="no interface description block"):
        PcapReader(write(tmp_path, "h.pcapng", data[:28]))


@requires_real_capture
def test_real_capture_matches_dpkt():
    oracle = real_datagrams()
    reader, got, ts, sports, dports = read_all(__import__("tests.conftest").conftest.REAL_CAPTURE)
    assert len(got) == 1000 and got == [p for *_, p in oracle]
    assert ts == [t for t, *_ in oracle]
    assert set(dports) == {56001}
    assert sports.count(60001) == 926 and sports.count(60003) == 74
    assert {len(p) for p, s in zip(got, sports) if s == 60001} == {1362}
    assert {len(p) for p, s in zip(got, sports) if s == 60003} == {42}
    assert reader.skipped == {} and reader.bad == {}


def test_a_huge_snaplen_and_caplen_do_not_allocate(tmp_path):
    """A corrupt header claiming a 4 GiB snaplen and a 256 MiB record is refused without
    reading (read() allocates what it is asked for)."""
    import tracemalloc

    data, _ = good_capture(2)
    bad = bytearray(data)
    struct.pack_into("<I", bad, 16, 0xFFFFFFF0)  # snaplen
    struct.pack_into("<I", bad, 24 + 8, 0x0FFFFFF0)  # captured length of the first record
    path = write(tmp_path, "big.pcap", bytes(bad))
    tracemalloc.start()
    reader, got = strict_raises_lenient_counts(
        path, "captured length 268435440, expected at most 16777216"
    )
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert got == [] and reader.bad == {"record": 1}
    assert peak < 4 << 20
