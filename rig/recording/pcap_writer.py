"""Writing Livox datagrams into a libpcap file, as the Ethernet/IPv4/UDP frames a capture holds.

`PcapWriter` builds the frames around the payloads (valid IPv4 header checksum; UDP checksum 0,
which RFC 768 allows over IPv4), vectorised: a block of datagrams costs a few numpy calls.
"""

from __future__ import annotations

import ipaddress
import os
import struct
from collections.abc import Sequence

import numpy as np

from rig.errors import FormatError, PacketError
from rig.recording.datagrams import (
    DatagramFile,
    check_inside,
    datagram_arrays,
    datagram_buffer,
    prefixed_datagrams,
)
from rig.recording.pcap_format import (
    ETHERTYPE_IPV4,
    IP_PROTOCOL_UDP,
    LIVOX_DATA_PORT,
    LIVOX_POINT_SOURCE_PORT,
    MAX_RECORD,
    MAX_UDP_PAYLOAD,
)

DEFAULT_LIDAR = ("192.168.1.100", LIVOX_POINT_SOURCE_PORT)
DEFAULT_HOST = ("192.168.1.50", LIVOX_DATA_PORT)

# A pcap record header followed by the Ethernet, IPv4 and UDP headers of one frame.
_FRAME_HEADER = np.dtype(
    [
        ("ts_sec", "<u4"),
        ("ts_frac", "<u4"),
        ("caplen", "<u4"),
        ("origlen", "<u4"),
        ("eth_dst", "u1", (6,)),
        ("eth_src", "u1", (6,)),
        ("eth_type", ">u2"),
        ("ver_ihl", "u1"),
        ("tos", "u1"),
        ("total_length", ">u2"),
        ("ident", ">u2"),
        ("flags_frag", ">u2"),
        ("ttl", "u1"),
        ("protocol", "u1"),
        ("checksum", ">u2"),
        ("src_ip", "u1", (4,)),
        ("dst_ip", "u1", (4,)),
        ("src_port", ">u2"),
        ("dst_port", ">u2"),
        ("udp_length", ">u2"),
        ("udp_checksum", ">u2"),
    ]
)
_RECORD_HEADER_SIZE = 16
_L2_L4_SIZE = 42  # Ethernet 14 + IPv4 20 + UDP 8
assert _FRAME_HEADER.itemsize == _RECORD_HEADER_SIZE + _L2_L4_SIZE
_IP_DONT_FRAGMENT = 0x4000
_TTL = 64
_CHUNK = 8192  # datagrams framed at a time: keeps the temporary frame buffer small


def _endpoint(addr: tuple[str, int]) -> tuple[bytes, int]:
    ip, port = addr
    try:
        packed = ipaddress.IPv4Address(ip).packed
    except ValueError as err:
        raise FormatError(f"expected an IPv4 address, got {ip!r}") from err
    if not 0 <= int(port) <= 0xFFFF:
        raise FormatError(f"expected a UDP port 0 to 65535, got {port}")
    return packed, int(port)


def _mac(ip: bytes) -> bytes:
    """A locally administered MAC address derived from the IPv4 address (02:00:a.b.c.d)."""
    return b"\x02\x00" + ip


def _ip_checksum_partial(dst: bytes) -> int:
    """Sum of the IPv4 header words that do not change per datagram: version/IHL/TOS,
    flags/fragment, TTL/protocol, destination address (checksum field 0)."""
    words = struct.unpack(
        ">HHHHH", struct.pack(">BBHBB", 0x45, 0, _IP_DONT_FRAGMENT, _TTL, IP_PROTOCOL_UDP) + dst
    )
    return sum(words)


def _fold(total: np.ndarray) -> np.ndarray:
    total = (total & 0xFFFF) + (total >> 16)
    total = (total & 0xFFFF) + (total >> 16)
    return (~total) & 0xFFFF


class PcapWriter(DatagramFile):
    """Write Livox payloads as Ethernet/IPv4/UDP frames into a libpcap file.

    path: output file, written under a temporary name and renamed on close (removed on error).
    nanosecond: nanosecond-resolution pcap (magic a1b23c4d); False writes microseconds.
    Capture times are integer ns since the Unix epoch. Use as a context manager.
    """

    def __init__(self, path: str | os.PathLike, *, nanosecond: bool = True) -> None:
        super().__init__(path)
        self.nanosecond = nanosecond
        self._ident = 0
        magic = 0xA1B23C4D if nanosecond else 0xA1B2C3D4
        self._write(struct.pack("<IHHiIII", magic, 2, 4, 0, 0, MAX_RECORD, 1))

    def write(
        self,
        payload: bytes,
        timestamp_ns: int,
        src: tuple[str, int] = DEFAULT_LIDAR,
        dst: tuple[str, int] = DEFAULT_HOST,
    ) -> None:
        """Append one UDP datagram captured at `timestamp_ns` (ns since the Unix epoch)."""
        payload = bytes(payload)
        self.write_datagrams(
            payload, np.array([0]), np.array([len(payload)]), np.array([timestamp_ns]), src, dst
        )

    def write_many(
        self,
        rows: np.ndarray | Sequence[bytes],
        timestamps_ns: np.ndarray,
        src: tuple[str, int] = DEFAULT_LIDAR,
        dst: tuple[str, int] = DEFAULT_HOST,
    ) -> None:
        """Append many datagrams: rows is an (n, size) uint8 array (e.g. from
        `rig.livox.encode_packets`) or a sequence of bytes; timestamps_ns: (n,) int64."""
        buf, offsets, lengths = datagram_buffer(rows)
        self.write_datagrams(buf, offsets, lengths, timestamps_ns, src, dst)

    def write_datagrams(
        self,
        buf: bytes | np.ndarray,
        offsets: np.ndarray,
        lengths: np.ndarray,
        timestamps_ns: np.ndarray,
        src: tuple[str, int] = DEFAULT_LIDAR,
        dst: tuple[str, int] = DEFAULT_HOST,
        *,
        src_ips: np.ndarray | None = None,
        src_ports: np.ndarray | None = None,
    ) -> None:
        """Append the datagrams `buf[offsets[i] : offsets[i] + lengths[i]]` (vectorised core).

        src_ips ((n,) uint32 IPv4 addresses) and src_ports ((n,) ints), when given, replace `src`
        datagram by datagram (a converter keeping each LiDAR's address and port)."""
        raw, offsets, lengths = datagram_arrays(buf, offsets, lengths)
        stamps = np.asarray(timestamps_ns, np.int64).reshape(-1)
        n = len(offsets)
        if len(lengths) != n or len(stamps) != n:
            raise FormatError(
                f"expected one timestamp and length per datagram, got {n} datagrams, "
                f"{len(lengths)} lengths and {len(stamps)} timestamps"
            )
        if not n:
            return
        if lengths.min() < 0 or lengths.max() > MAX_UDP_PAYLOAD:
            raise PacketError(
                f"UDP payloads must be 0 to {MAX_UDP_PAYLOAD} bytes, got {int(lengths.max())}"
            )
        check_inside(raw, offsets, lengths)
        if stamps.min() < 0 or stamps.max() >= (1 << 32) * 1_000_000_000:
            raise FormatError(
                "pcap capture times must be 0 to 2^32 s after the Unix epoch, got "
                f"{int(stamps.min())} to {int(stamps.max())} ns"
            )
        src_ip, src_port = _endpoint(src)
        dst_ip, dst_port = _endpoint(dst)
        ips = np.broadcast_to(
            np.asarray(int.from_bytes(src_ip, "big") if src_ips is None else src_ips, np.uint32),
            (n,),
        )
        ports = np.broadcast_to(np.asarray(src_port if src_ports is None else src_ports), (n,))
        if ports.min() < 0 or ports.max() > 0xFFFF:
            raise FormatError(f"expected UDP ports 0 to 65535, got {int(ports.max())}")
        for i in range(0, n, _CHUNK):
            sl = slice(i, i + _CHUNK)
            headers = self._headers(lengths[sl], stamps[sl], ips[sl], ports[sl], dst_ip, dst_port)
            self._write(prefixed_datagrams(headers, raw, offsets[sl], lengths[sl]))
        self.count += n

    def _headers(
        self,
        lengths: np.ndarray,
        stamps: np.ndarray,
        src_ip: np.ndarray,
        src_port: np.ndarray,
        dst_ip: bytes,
        dst_port: int,
    ) -> np.ndarray:
        """(n, 58) uint8: the pcap record header and Ethernet/IPv4/UDP headers of each frame."""
        n = len(lengths)
        hdr = np.zeros(n, _FRAME_HEADER)
        hdr["ts_sec"] = stamps // 1_000_000_000
        frac = stamps % 1_000_000_000
        hdr["ts_frac"] = frac if self.nanosecond else frac // 1000
        hdr["caplen"] = hdr["origlen"] = lengths + _L2_L4_SIZE
        src_bytes = src_ip.astype(">u4").view(np.uint8).reshape(n, 4)
        hdr["eth_dst"] = np.frombuffer(_mac(dst_ip), np.uint8)
        hdr["eth_src"][:, :2] = (2, 0)
        hdr["eth_src"][:, 2:] = src_bytes
        hdr["eth_type"] = ETHERTYPE_IPV4
        hdr["ver_ihl"] = 0x45
        total = lengths + 28
        ident = (self._ident + np.arange(n, dtype=np.int64)) & 0xFFFF
        self._ident = int(self._ident + n) & 0xFFFF
        hdr["total_length"] = total
        hdr["ident"] = ident
        hdr["flags_frag"] = _IP_DONT_FRAGMENT
        hdr["ttl"] = _TTL
        hdr["protocol"] = IP_PROTOCOL_UDP
        src_words = (src_ip.astype(np.int64) >> 16) + (src_ip.astype(np.int64) & 0xFFFF)
        hdr["checksum"] = _fold(_ip_checksum_partial(dst_ip) + src_words + total + ident)
        hdr["src_ip"] = src_bytes
        hdr["dst_ip"] = np.frombuffer(dst_ip, np.uint8)
        hdr["src_port"] = src_port
        hdr["dst_port"] = dst_port
        hdr["udp_length"] = lengths + 8
        return hdr.view(np.uint8).reshape(n, -1)
