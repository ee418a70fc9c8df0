"""pcap and pcapng captures of Livox UDP traffic: a chunked reader and a writer.

Reading. The container header is opened with dpkt's readers (`dpkt.pcap.Reader` validates the
libpcap magic, byte order, resolution, snaplen and link type; `dpkt.pcapng.Reader` the section
header and first interface block); the records are then walked here, block by block, because the
readers' iterators give float seconds (losing nanoseconds), hide the original length and the record
offsets, and do not notice a file cut mid record. Link layers: Ethernet (with 802.1Q / 802.1ad
VLAN tags), Linux cooked SLL and SLL2, raw IP, BSD loopback. IPv4 and IPv6 UDP; everything else is
skipped and counted by kind. The UDP payloads of one block of the file (~1000 datagrams) come out
as one `DatagramChunk` whose offsets point into that block, ready for
`rig.livox.decode_datagrams`, so a decode error names the datagram's byte offset in the file.

Writing. `PcapWriter` builds Ethernet/IPv4/UDP frames (valid IPv4 header checksum; UDP checksum 0,
which RFC 768 allows over IPv4) around Livox payloads, vectorised for `write_many`.

The Livox SDK's host data port is 56001 (`LIVOX_DATA_PORT`); the Tele-15 sends points from source
port 60001 and IMU from 60003.
"""

from __future__ import annotations

import ipaddress
import os
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig.errors import FormatError, PacketError
from rig.files import OutputFile
from rig.livox import (
    PAYLOAD_SIZE_BY_TYPE,
    PacketBatch,
    byte_window,
    decode_datagrams,
    gather_rows,
)

LIVOX_DATA_PORT = 56001
LIVOX_POINT_SOURCE_PORT = 60001
LIVOX_IMU_SOURCE_PORT = 60003

LINKTYPE_NULL = 0
LINKTYPE_ETHERNET = 1
LINKTYPE_RAW = 101  # raw IPv4 or IPv6, version from the first nibble
LINKTYPE_LINUX_SLL = 113
LINKTYPE_IPV4 = 228
LINKTYPE_IPV6 = 229
LINKTYPE_LINUX_SLL2 = 276
_DLT_RAW_ALIASES = (12, 14)  # DLT_RAW on some BSDs / OpenBSD
SUPPORTED_LINKTYPES = (
    LINKTYPE_NULL,
    LINKTYPE_ETHERNET,
    LINKTYPE_RAW,
    LINKTYPE_LINUX_SLL,
    LINKTYPE_IPV4,
    LINKTYPE_IPV6,
    LINKTYPE_LINUX_SLL2,
    *_DLT_RAW_ALIASES,
)

_ETH_IPV4, _ETH_IPV6 = 0x0800, 0x86DD
_VLAN_TPIDS = (0x8100, 0x88A8, 0x9100)
_IPV6_EXTENSION = (0, 43, 44, 50, 51, 60, 135, 139, 140)  # hop-by-hop, routing, fragment, ...

BLOCK_SIZE = 1 << 20  # bytes of file per chunk: ~700 Tele-15 point datagrams
MAX_RECORD = 1 << 18  # a record claiming more captured bytes than this is corrupt...
MAX_SNAPLEN = 1 << 24  # ...unless the file's snaplen allows more, up to this
MAX_UDP_PAYLOAD = 65507

_PCAP_MAGIC = {
    b"\xd4\xc3\xb2\xa1": ("<", False),
    b"\xa1\xb2\xc3\xd4": (">", False),
    b"\x4d\x3c\xb2\xa1": ("<", True),
    b"\xa1\xb2\x3c\x4d": (">", True),
}
_PCAPNG_SHB = 0x0A0D0D0A


# --- writing -------------------------------------------------------------------------------------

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
        ">HHHHH", struct.pack(">BBHBB", 0x45, 0, _IP_DONT_FRAGMENT, _TTL, 17) + dst
    )
    return sum(words)


def _fold(total: np.ndarray) -> np.ndarray:
    total = (total & 0xFFFF) + (total >> 16)
    total = (total & 0xFFFF) + (total >> 16)
    return (~total) & 0xFFFF


class PcapWriter:
    """Write Livox payloads as Ethernet/IPv4/UDP frames into a libpcap file.

    path: output file, written under a temporary name and renamed on close (removed on error).
    nanosecond: nanosecond-resolution pcap (magic a1b23c4d); False writes microseconds.
    Capture times are integer ns since the Unix epoch. Use as a context manager.
    """

    def __init__(self, path: str | os.PathLike, *, nanosecond: bool = True) -> None:
        self.path = Path(path)
        self.nanosecond = nanosecond
        self.count = 0
        self._ident = 0
        self._out = OutputFile(self.path)
        magic = 0xA1B23C4D if nanosecond else 0xA1B2C3D4
        self._out.file.write(struct.pack("<IHHiIII", magic, 2, 4, 0, 0, MAX_RECORD, 1))

    def __enter__(self) -> PcapWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def close(self) -> None:
        """Finish the file: rename the temporary file to `path`."""
        self._out.commit()

    def abort(self) -> None:
        """Drop the temporary file; `path` is left untouched."""
        self._out.discard()

    def write(
        self,
        payload: bytes,
        timestamp_ns: int,
        src: tuple[str, int] = ("192.168.1.100", LIVOX_POINT_SOURCE_PORT),
        dst: tuple[str, int] = ("192.168.1.50", LIVOX_DATA_PORT),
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
        src: tuple[str, int] = ("192.168.1.100", LIVOX_POINT_SOURCE_PORT),
        dst: tuple[str, int] = ("192.168.1.50", LIVOX_DATA_PORT),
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
        src: tuple[str, int] = ("192.168.1.100", LIVOX_POINT_SOURCE_PORT),
        dst: tuple[str, int] = ("192.168.1.50", LIVOX_DATA_PORT),
        *,
        src_ips: np.ndarray | None = None,
        src_ports: np.ndarray | None = None,
    ) -> None:
        """Append the datagrams `buf[offsets[i] : offsets[i] + lengths[i]]` (vectorised core).

        src_ips ((n,) uint32 IPv4 addresses) and src_ports ((n,) ints), when given, replace `src`
        datagram by datagram (a converter keeping each LiDAR's address and port)."""
        raw = np.frombuffer(buf, np.uint8) if not isinstance(buf, np.ndarray) else buf.reshape(-1)
        raw = raw.view(np.uint8)
        offsets = np.asarray(offsets, np.int64).reshape(-1)
        lengths = np.asarray(lengths, np.int64).reshape(-1)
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
        if offsets.min() < 0 or int((offsets + lengths).max()) > raw.size:
            raise PacketError(f"datagram extends past the end of its {raw.size}-byte buffer")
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
        # Chunks keep the temporary frame buffer small on long captures.
        step = 8192
        for i in range(0, n, step):
            sl = slice(i, i + step)
            frames = self._frames(
                raw, offsets[sl], lengths[sl], stamps[sl], ips[sl], ports[sl], (dst_ip, dst_port)
            )
            self._out.file.write(frames)
        self.count += n

    def _frames(self, raw, offsets, lengths, stamps, src_ip, src_port, dst) -> np.ndarray:
        n = len(offsets)
        hdr = np.zeros(n, _FRAME_HEADER)
        hdr["ts_sec"] = stamps // 1_000_000_000
        frac = stamps % 1_000_000_000
        hdr["ts_frac"] = frac if self.nanosecond else frac // 1000
        hdr["caplen"] = hdr["origlen"] = lengths + _L2_L4_SIZE
        src_bytes = src_ip.astype(">u4").view(np.uint8).reshape(n, 4)
        hdr["eth_dst"] = np.frombuffer(_mac(dst[0]), np.uint8)
        hdr["eth_src"][:, :2] = (2, 0)
        hdr["eth_src"][:, 2:] = src_bytes
        hdr["eth_type"] = _ETH_IPV4
        hdr["ver_ihl"] = 0x45
        total = lengths + 28
        ident = (self._ident + np.arange(n, dtype=np.int64)) & 0xFFFF
        self._ident = int(self._ident + n) & 0xFFFF
        hdr["total_length"] = total
        hdr["ident"] = ident
        hdr["flags_frag"] = _IP_DONT_FRAGMENT
        hdr["ttl"] = _TTL
        hdr["protocol"] = 17
        src_words = (src_ip.astype(np.int64) >> 16) + (src_ip.astype(np.int64) & 0xFFFF)
        hdr["checksum"] = _fold(_ip_checksum_partial(dst[0]) + src_words + total + ident)
        hdr["src_ip"] = src_bytes
        hdr["dst_ip"] = np.frombuffer(dst[0], np.uint8)
        hdr["src_port"] = src_port
        hdr["dst_port"] = dst[1]
        hdr["udp_length"] = lengths + 8
        sizes = lengths + _FRAME_HEADER.itemsize
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        out = np.empty(int(sizes.sum()), np.uint8)
        if (lengths == lengths[0]).all():
            size = int(lengths[0])
            rows = out.reshape(n, _FRAME_HEADER.itemsize + size)
            rows[:, : _FRAME_HEADER.itemsize] = hdr.view(np.uint8).reshape(n, -1)
            if size:
                rows[:, _FRAME_HEADER.itemsize :] = gather_rows(raw, offsets, size)
            return out
        scatter_rows(out, starts, hdr.view(np.uint8).reshape(n, -1))
        for size in np.unique(lengths).tolist():
            sel = np.flatnonzero(lengths == size)
            if size:
                scatter_rows(
                    out, starts[sel] + _FRAME_HEADER.itemsize, gather_rows(raw, offsets[sel], size)
                )
        return out


def datagram_buffer(
    rows: np.ndarray | Sequence[bytes],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Datagrams as one flat uint8 buffer with offsets and lengths.

    rows: an (n, size) uint8 array (one datagram a row) or a sequence of bytes-like objects.
    """
    if isinstance(rows, np.ndarray):
        if rows.ndim != 2:
            raise PacketError(f"expected an (n, size) array of datagrams, got shape {rows.shape}")
        n, size = rows.shape
        flat = np.ascontiguousarray(rows).view(np.uint8).reshape(-1)
        return flat, np.arange(n, dtype=np.int64) * size, np.full(n, size, np.int64)
    parts = [bytes(r) for r in rows]
    lengths = np.fromiter((len(p) for p in parts), np.int64, len(parts))
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    return np.frombuffer(b"".join(parts), np.uint8), offsets, lengths


def scatter_rows(out: np.ndarray, starts: np.ndarray, rows: np.ndarray) -> None:
    """Write rows (n, width) uint8 into `out` at the given byte offsets."""
    if not len(starts):
        return
    width = rows.shape[1]
    byte_window(out, width)[starts] = (
        np.ascontiguousarray(rows).view(np.dtype((np.void, width))).reshape(-1)
    )


# --- reading -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DatagramChunk:
    """UDP payloads lying in one buffer (a block of the capture file).

    buf: (B,) uint8, the file bytes from `base_offset` on; offsets, lengths: (n,) int64 payload
    positions in `buf`; capture_ns: (n,) int64 capture time, ns since the Unix epoch;
    src_ip: (n,) uint32 IPv4 source address (0 for IPv6); src_port, dst_port: (n,) uint16.
    """

    buf: np.ndarray
    base_offset: int
    offsets: np.ndarray
    lengths: np.ndarray
    capture_ns: np.ndarray
    src_ip: np.ndarray
    src_port: np.ndarray
    dst_port: np.ndarray

    def __len__(self) -> int:
        return len(self.offsets)

    def payloads(self) -> list[bytes]:
        raw = self.buf
        return [bytes(raw[o : o + n]) for o, n in zip(self.offsets.tolist(), self.lengths.tolist())]


@dataclass(frozen=True)
class _Interface:
    linktype: int
    snaplen: int
    ts_mul: int  # capture ns = ts * ts_mul // ts_div + offset_ns
    ts_div: int
    offset_ns: int


class PcapReader:
    """Chunked reader of Livox datagrams in a pcap (either byte order, us or ns) or pcapng file.

    port: UDP destination port to keep; None keeps every datagram that looks like Livox (see
    `rig.recording.open_recording`). strict: raise FormatError (truncated file, bad record or
    block, a Livox datagram cut by the snaplen, inconsistent IP/UDP lengths) and PacketError (bad
    Livox packet), with the byte offset; otherwise count them in `bad` and go on (a truncated
    tail ends the pass cleanly). `skipped` counts non-Livox traffic by kind. Both dicts are reset
    at the start of each pass.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        port: int | None = None,
        strict: bool = True,
        point_interval_ns: int | None = None,
        block_size: int = BLOCK_SIZE,
    ) -> None:
        self.path = Path(path)
        self.port = port
        self.strict = strict
        self.point_interval_ns = point_interval_ns
        self.block_size = int(block_size)
        self.skipped: dict[str, int] = {}
        self.bad: dict[str, int] = {}
        self.file_size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            head = f.read(4)
            if head in _PCAP_MAGIC:
                self._open_pcap(f, head)
            elif len(head) == 4 and struct.unpack("<I", head)[0] == _PCAPNG_SHB:
                self._open_pcapng(f)
            else:
                raise FormatError(
                    f"expected a pcap magic (a1b2c3d4, a1b23c4d, either byte order) or a pcapng "
                    f"section header (0a0d0d0a), got {head.hex() or 'an empty file'}",
                    0,
                )

    # -- opening

    def _open_pcap(self, f, head: bytes) -> None:
        import dpkt

        self.format = "pcap"
        self.byte_order, self.nanosecond = _PCAP_MAGIC[head]
        f.seek(0)
        try:
            reader = dpkt.pcap.Reader(f)
        except (ValueError, dpkt.Error, struct.error) as err:
            raise FormatError(
                f"pcap file header is truncated or invalid: expected 24 bytes, the file has "
                f"{self.file_size} ({err})",
                0,
            ) from err
        self.linktype = int(reader.datalink())
        self.snaplen = int(reader.snaplen)
        major, minor = struct.unpack(self.byte_order + "HH", _read_at(self.path, 4, 4))
        self.version = f"{major}.{minor}"
        if self.linktype not in SUPPORTED_LINKTYPES:
            raise FormatError(
                f"pcap link type {self.linktype} is not supported, expected one of "
                f"{sorted(SUPPORTED_LINKTYPES)} (Ethernet, Linux SLL/SLL2, raw IP, loopback)",
                20,
            )
        self._data_start = 24

    def _open_pcapng(self, f) -> None:
        import dpkt

        self.format = "pcapng"
        self.nanosecond = False
        self._check_pcapng_head(f)
        f.seek(0)
        try:
            reader = dpkt.pcapng.Reader(f)
        except (ValueError, dpkt.Error, struct.error, IndexError) as err:
            raise FormatError(
                f"pcapng section header or first interface block is invalid: {err}", 0
            ) from err
        self.linktype = int(reader.datalink())
        self.snaplen = int(reader.snaplen)
        bom = _read_at(self.path, 8, 4)
        self.byte_order = "<" if bom == b"\x4d\x3c\x2b\x1a" else ">"
        major, minor = struct.unpack(self.byte_order + "HH", _read_at(self.path, 12, 4))
        self.version = f"{major}.{minor}"
        self._data_start = 0  # the block walk re-reads the section header and interfaces

    def _check_pcapng_head(self, f) -> None:
        """Validate the block lengths up to the first interface block: dpkt's reader passes them
        to read() unchecked, and a garbage length would allocate up to 4 GiB."""
        f.seek(0)
        head = f.read(12)
        if len(head) < 12:
            raise FormatError(
                f"pcapng section header is truncated: expected at least 12 bytes, got {len(head)}",
                0,
            )
        bom = head[8:12]
        if bom not in (b"\x4d\x3c\x2b\x1a", b"\x1a\x2b\x3c\x4d"):
            raise FormatError(
                f"pcapng section header byte-order magic is {bom.hex()}, expected 1a2b3c4d in "
                "either byte order",
                8,
            )
        bo = "<" if bom == b"\x4d\x3c\x2b\x1a" else ">"
        pos = 0
        while True:
            f.seek(pos)
            block = f.read(8)
            if len(block) < 8:
                raise FormatError("pcapng file has no interface description block", pos)
            btype, blen = struct.unpack(bo + "II", block)
            if blen < 12 or blen % 4 or blen > MAX_RECORD + 4096:
                raise FormatError(
                    f"pcapng block length {blen}, expected a multiple of 4 from 12 to "
                    f"{MAX_RECORD + 4096}",
                    pos + 4,
                )
            if pos + blen > self.file_size:
                raise FormatError(
                    f"pcapng file is truncated: the block at byte {pos} needs {blen} bytes, the "
                    f"file has {self.file_size - pos} left",
                    pos,
                )
            if btype == 1:
                return
            pos += blen

    # -- passes

    def chunks(self) -> Iterator[PacketBatch]:
        """Decoded Livox packets, one `PacketBatch` per block of the file, in file order."""
        for chunk in self.datagram_chunks():
            yield decode_datagrams(
                chunk.buf,
                chunk.offsets,
                chunk.lengths,
                strict=self.strict,
                base_offset=chunk.base_offset,
                point_interval_ns=self.point_interval_ns,
            )

    def datagram_chunks(self) -> Iterator[DatagramChunk]:
        """The Livox UDP payloads, one `DatagramChunk` per block of the file, in file order."""
        self.skipped, self.bad = {}, {}
        walk = self._walk_pcap if self.format == "pcap" else self._walk_pcapng
        for block in walk():
            chunk = self._datagrams(*block)
            if chunk is not None and len(chunk):
                yield chunk

    def _fail(self, reason: str, message: str, offset: int) -> None:
        """Raise in strict mode; count otherwise."""
        if self.strict:
            raise FormatError(message, offset)
        self.bad[reason] = self.bad.get(reason, 0) + 1

    def _skip(self, kind: str, n: int = 1) -> None:
        if n:
            self.skipped[kind] = self.skipped.get(kind, 0) + int(n)

    # -- record walks: each yields (buf, base_offset, records) per block, records being
    #    (frame_offset, caplen, origlen, capture_ns, linktype) lists

    def _walk_pcap(self):
        rec = struct.Struct(self.byte_order + "IIII")
        scale = 1 if self.nanosecond else 1000
        # The snaplen is the file's own claim: cap it, so a corrupt header cannot ask for GiBs.
        limit = min(max(self.snaplen, MAX_RECORD), MAX_SNAPLEN)
        with _Window(self.path, self._data_start, self.block_size) as win:
            if not win.advance(0, 16):
                return
            while True:
                data, base = win.data, win.base
                n, i = len(data), 0
                frames, caplens, origlens, secs, fracs = [], [], [], [], []
                stop = False
                while i + 16 <= n:
                    sec, frac, caplen, origlen = rec.unpack_from(data, i)
                    if caplen > limit or frac >= 1_000_000_000 // scale:
                        what = (
                            f"captured length {caplen}, expected at most {limit}"
                            if caplen > limit
                            else f"sub-second field {frac}, expected below {1_000_000_000 // scale}"
                        )
                        # A corrupt record header leaves no way to find the next record.
                        self._fail("record", f"pcap record header is corrupt: {what}", base + i)
                        stop = True
                        break
                    if i + 16 + caplen > n:
                        break
                    if caplen > origlen:
                        self._fail(
                            "record",
                            f"pcap record captures {caplen} bytes of a {origlen}-byte packet",
                            base + i,
                        )
                        i += 16 + caplen
                        continue
                    frames.append(i + 16)
                    caplens.append(caplen)
                    origlens.append(origlen)
                    secs.append(sec)
                    fracs.append(frac)
                    i += 16 + caplen
                stamps = (
                    np.array(secs, np.int64) * 1_000_000_000 + np.array(fracs, np.int64) * scale
                )
                yield data, base, (frames, caplens, origlens, stamps, None)
                if stop:
                    return
                need = 16 if i + 16 > n else 16 + rec.unpack_from(data, i)[2]
                if not win.advance(i, need):
                    if i < n:
                        self._truncated(base + i, n - i, need)
                    return

    def _truncated(self, offset: int, have: int, need: int) -> None:
        message = (
            f"{self.format} file is truncated: the record at byte {offset} needs {need} bytes, "
            f"the file has {have} left"
        )
        if self.strict:
            raise FormatError(message, offset)
        self.bad["truncated_tail"] = self.bad.get("truncated_tail", 0) + 1

    def _walk_pcapng(self):
        interfaces: list[_Interface] = []
        bo = self.byte_order
        with _Window(self.path, 0, self.block_size) as win:
            if not win.advance(0, 28):
                return
            yield from self._walk_pcapng_blocks(win, interfaces, bo)

    def _walk_pcapng_blocks(self, win, interfaces, bo):
        while True:
            data, base = win.data, win.base
            n, i = len(data), 0
            frames, caplens, origlens, stamps, links = [], [], [], [], []
            stop = False
            while i + 12 <= n:
                btype = struct.unpack_from(bo + "I", data, i)[0]
                if btype == _PCAPNG_SHB:
                    if i + 12 > n:
                        break
                    bom = data[i + 8 : i + 12]
                    if bom not in (b"\x4d\x3c\x2b\x1a", b"\x1a\x2b\x3c\x4d"):
                        self._fail(
                            "block",
                            f"pcapng section header byte-order magic is {bom.hex()}, expected "
                            "1a2b3c4d in either byte order",
                            base + i,
                        )
                        stop = True
                        break
                    bo = "<" if bom == b"\x4d\x3c\x2b\x1a" else ">"
                    interfaces = []
                blen = struct.unpack_from(bo + "I", data, i + 4)[0]
                if blen < 12 or blen % 4 or blen > MAX_RECORD + 4096:
                    self._fail(
                        "block",
                        f"pcapng block length {blen}, expected a multiple of 4 from 12 to "
                        f"{MAX_RECORD + 4096}",
                        base + i,
                    )
                    stop = True
                    break
                if i + blen > n:
                    break
                trailer = struct.unpack_from(bo + "I", data, i + blen - 4)[0]
                if trailer != blen:
                    self._fail(
                        "block",
                        f"pcapng block of length {blen} ends with length {trailer}",
                        base + i,
                    )
                    stop = True
                    break
                if btype == 1:  # interface description
                    interfaces.append(self._interface(data[i : i + blen], bo, base + i))
                elif btype in (6, 3, 2):  # enhanced, simple, obsolete packet
                    parsed = self._packet_block(btype, data, i, blen, bo, interfaces, base)
                    if parsed is not None:
                        fo, caplen, origlen, stamp, link = parsed
                        frames.append(fo)
                        caplens.append(caplen)
                        origlens.append(origlen)
                        stamps.append(stamp)
                        links.append(link)
                i += blen
            yield data, base, (frames, caplens, origlens, np.array(stamps, np.int64), links)
            if stop:
                return
            need = 12
            if i + 8 <= n:
                # Capped: a garbage length must not make us read the whole file at once.
                need = min(max(12, struct.unpack_from(bo + "I", data, i + 4)[0]), MAX_RECORD + 4096)
            if not win.advance(i, need):
                if i < n:
                    self._truncated(base + i, n - i, need)
                return

    def _interface(self, block: bytes, bo: str, offset: int) -> _Interface:
        import dpkt

        cls = (
            dpkt.pcapng.InterfaceDescriptionBlockLE
            if bo == "<"
            else dpkt.pcapng.InterfaceDescriptionBlock
        )
        try:
            idb = cls(block)
        except (ValueError, dpkt.Error, struct.error, IndexError) as err:
            self._fail("block", f"pcapng interface description block is invalid: {err}", offset)
            return _Interface(-1, 0, 1000, 1, 0)
        mul, div, offset_ns = 1000, 1, 0  # default resolution: microseconds
        for opt in getattr(idb, "opts", []):
            if opt.code == 9 and len(opt.data) >= 1:  # if_tsresol
                v = opt.data[0]
                if v & 0x80:
                    mul, div = 1_000_000_000, 1 << (v & 0x7F)
                else:
                    exp = v & 0x7F
                    mul, div = (10 ** (9 - exp), 1) if exp <= 9 else (1, 10 ** (exp - 9))
            elif opt.code == 14 and len(opt.data) >= 8:  # if_tsoffset, seconds
                offset_ns = struct.unpack(bo + "q", opt.data[:8])[0] * 1_000_000_000
        return _Interface(int(idb.linktype), int(idb.snaplen), mul, div, offset_ns)

    def _packet_block(self, btype, data, i, blen, bo, interfaces, base):
        if btype == 6:
            if blen < 32:
                self._fail(
                    "block", f"pcapng packet block of {blen} bytes, expected >= 32", base + i
                )
                return None
            iface, hi, lo, caplen, origlen = struct.unpack_from(bo + "IIIII", data, i + 8)
            fo = i + 28
        elif btype == 3:
            if blen < 16:
                self._fail(
                    "block", f"pcapng simple block of {blen} bytes, expected >= 16", base + i
                )
                return None
            iface, hi, lo = 0, 0, 0
            origlen = struct.unpack_from(bo + "I", data, i + 8)[0]
            caplen = min(origlen, blen - 16)
            fo = i + 12
        else:
            if blen < 32:
                self._fail(
                    "block", f"pcapng packet block of {blen} bytes, expected >= 32", base + i
                )
                return None
            iface = struct.unpack_from(bo + "H", data, i + 8)[0]
            hi, lo, caplen, origlen = struct.unpack_from(bo + "IIII", data, i + 12)
            fo = i + 28
        if fo + caplen > i + blen - 4:
            self._fail(
                "block",
                f"pcapng packet block of {blen} bytes cannot hold {caplen} captured bytes",
                base + i,
            )
            return None
        if iface >= len(interfaces):
            self._fail(
                "block",
                f"pcapng packet on interface {iface}, expected one of the {len(interfaces)} "
                "described before it",
                base + i,
            )
            return None
        if caplen > origlen:
            self._fail(
                "record",
                f"pcapng block captures {caplen} bytes of a {origlen}-byte packet",
                base + i,
            )
            return None
        itf = interfaces[iface]
        ts = (hi << 32) | lo
        stamp = ts * itf.ts_mul // itf.ts_div + itf.offset_ns
        if not 0 <= stamp < (1 << 63):
            self._fail("record", f"pcapng timestamp {ts} is out of range", base + i)
            return None
        return fo, caplen, origlen, stamp, itf.linktype

    # -- link, network and transport layers, vectorised over a block

    def _datagrams(self, data, base, records) -> DatagramChunk | None:
        frames, caplens, origlens, stamps, links = records
        if not frames:
            return None
        a = np.frombuffer(data, np.uint8)
        fo = np.array(frames, np.int64)
        cl = np.array(caplens, np.int64)
        ol = np.array(origlens, np.int64)
        known = np.ones(len(fo), bool)  # frames of a supported link type
        if links is None:
            l3, family, ok = _link_layer(a, fo, cl, self.linktype)
        else:
            lk = np.array(links, np.int64)
            l3 = np.zeros(len(fo), np.int64)
            family = np.zeros(len(fo), np.int64)
            ok = np.zeros(len(fo), bool)
            for link in np.unique(lk).tolist():
                sel = np.flatnonzero(lk == link)
                if link not in SUPPORTED_LINKTYPES:
                    self._skip("link_type", len(sel))
                    known[sel] = False
                    continue
                l3[sel], family[sel], ok[sel] = _link_layer(a, fo[sel], cl[sel], link)
        return self._network(a, base, fo, cl, ol, stamps, l3, family, ok, known)

    def _network(self, a, base, fo, cl, ol, stamps, l3, family, ok, known) -> DatagramChunk | None:
        end = fo + cl  # end of the captured bytes of each frame
        cut = cl < ol
        self._skip("short_frame", int((known & ~ok & ~cut).sum()))
        self._skip("snaplen_frame", int((known & ~ok & cut).sum()))
        v4 = ok & (family == _ETH_IPV4)
        v6 = ok & (family == _ETH_IPV6)
        self._skip("non_ip", int((ok & ~v4 & ~v6).sum()))
        n = len(fo)
        udp = np.zeros(n, np.int64)  # offset of the UDP header
        ip_end = np.zeros(n, np.int64)  # end of the IP packet per its length field
        is_udp = np.zeros(n, bool)

        idx = np.flatnonzero(v4 & (end - l3 >= 20))
        self._count_short(v4, idx, cut)
        if len(idx):
            o = l3[idx]
            vihl = a[o].astype(np.int64)
            ihl = (vihl & 15) * 4
            total = _be16(a, o + 2)
            frag = _be16(a, o + 6)
            proto = a[o + 9]
            good = (vihl >> 4 == 4) & (ihl >= 20) & (total >= ihl)
            self._malformed(idx[~good], base + fo[idx[~good]], "IPv4 header")
            idx, o, ihl, total, frag, proto = (v[good] for v in (idx, o, ihl, total, frag, proto))
            fragment = (frag & 0x3FFF) != 0
            self._skip("fragment", int(fragment.sum()))
            self._skip("non_udp", int((~fragment & (proto != 17)).sum()))
            keep = ~fragment & (proto == 17)
            idx = idx[keep]
            udp[idx] = o[keep] + ihl[keep]
            ip_end[idx] = o[keep] + total[keep]
            is_udp[idx] = True

        idx = np.flatnonzero(v6 & (end - l3 >= 40))
        self._count_short(v6, idx, cut)
        if len(idx):
            o = l3[idx]
            good = (a[o] >> 4) == 6
            self._malformed(idx[~good], base + fo[idx[~good]], "IPv6 header")
            idx, o = idx[good], o[good]
            nh = a[o + 6]
            ext = np.isin(nh, _IPV6_EXTENSION)
            self._skip("fragment", int((nh == 44).sum()))
            self._skip("ipv6_ext", int((ext & (nh != 44)).sum()))
            self._skip("non_udp", int((~ext & (nh != 17)).sum()))
            keep = nh == 17
            idx = idx[keep]
            udp[idx] = o[keep] + 40
            ip_end[idx] = o[keep] + 40 + _be16(a, o[keep] + 4)
            is_udp[idx] = True

        idx = np.flatnonzero(is_udp)
        short = end[idx] - udp[idx] < 8
        if short.any():
            self._count_short(np.ones(len(idx), bool), np.flatnonzero(~short), cut[idx])
        idx = idx[~short]
        if not len(idx):
            return None
        u = udp[idx]
        sport, dport, ulen = _be16(a, u), _be16(a, u + 2), _be16(a, u + 4)
        if self.port is not None:
            mine = dport == self.port
            self._skip("port", int((~mine).sum()))
            idx, u, sport, dport, ulen = (v[mine] for v in (idx, u, sport, dport, ulen))
        # The IP length bounds the UDP datagram; frames shorter than 60 bytes carry padding.
        good = (ulen >= 8) & (u + ulen <= ip_end[idx])
        self._malformed(idx[~good], base + fo[idx[~good]], "UDP length")
        idx, u, sport, dport, ulen = (v[good] for v in (idx, u, sport, dport, ulen))
        payload, length = u + 8, ulen - 8
        captured = payload + length <= end[idx]
        if not captured.all():
            lost = idx[~captured]
            for k in lost[cut[lost]].tolist():
                self._fail(
                    "snaplen",
                    f"UDP datagram of {int(length[np.flatnonzero(idx == k)[0]])} bytes is cut "
                    f"at {int(cl[k])} captured bytes of a {int(ol[k])}-byte frame (snaplen)",
                    base + int(fo[k]),
                )
            self._malformed(lost[~cut[lost]], base + fo[lost[~cut[lost]]], "UDP length")
            idx, payload, length, sport, dport = (
                v[captured] for v in (idx, payload, length, sport, dport)
            )
        if self.port is None:
            # Auto mode: a Livox datagram has protocol version 5 and a known data type.
            ptr = np.minimum(payload, len(a) - 10)
            looks = (length >= 18) & (a[ptr] == 5) & (PAYLOAD_SIZE_BY_TYPE[a[ptr + 9]] > 0)
            self._skip("non_livox", int((~looks).sum()))
            idx, payload, length, sport, dport = (
                v[looks] for v in (idx, payload, length, sport, dport)
            )
        src_ip = np.zeros(len(idx), np.uint32)
        is4 = family[idx] == _ETH_IPV4
        if is4.any():
            o = l3[idx[is4]] + 12
            src_ip[is4] = (
                a[o].astype(np.uint32) << 24
                | a[o + 1].astype(np.uint32) << 16
                | a[o + 2].astype(np.uint32) << 8
                | a[o + 3].astype(np.uint32)
            )
        return DatagramChunk(
            a,
            base,
            payload,
            length,
            stamps[idx],
            src_ip,
            sport.astype(np.uint16),
            dport.astype(np.uint16),
        )

    def _count_short(self, mask: np.ndarray, kept: np.ndarray, cut: np.ndarray) -> None:
        """Frames of `mask` too short for their header and not in `kept`."""
        short = mask.copy()
        short[kept] = False
        self._skip("snaplen_frame", int((short & cut).sum()))
        self._skip("short_frame", int((short & ~cut).sum()))

    def _malformed(self, idx: np.ndarray, offsets: np.ndarray, what: str) -> None:
        if not len(idx):
            return
        if self.strict:
            raise FormatError(f"malformed frame: inconsistent {what}", int(offsets[0]))
        self.bad["malformed"] = self.bad.get("malformed", 0) + len(idx)


class _Window:
    """A sliding window over a file: `data` holds the bytes from file offset `base` on."""

    def __init__(self, path: Path, start: int, block_size: int) -> None:
        self.f = open(path, "rb", buffering=0)  # noqa: SIM115 - closed in __exit__
        self.size = os.fstat(self.f.fileno()).st_size
        self.f.seek(start)
        self.base, self.data, self.block_size = start, b"", block_size

    def advance(self, consumed: int, need: int) -> bool:
        """Drop `consumed` bytes and read on, at least `need` bytes past them when the file has
        them. False when the file has nothing more. Never asks read() for more than the file
        holds (read() allocates what it is asked for)."""
        self.data = self.data[consumed:]
        self.base += consumed
        left = self.size - self.base - len(self.data)
        if left <= 0:
            return False
        more = self.f.read(min(max(self.block_size, need - len(self.data)), left))
        if not more:
            return False
        self.data += more
        return True

    def __enter__(self) -> _Window:
        return self

    def __exit__(self, *exc) -> None:
        self.f.close()


def _read_at(path: Path, offset: int, size: int) -> bytes:
    with open(path, "rb") as f:
        f.seek(offset)
        return f.read(size)


def _be16(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    return (a[idx].astype(np.int64) << 8) | a[idx + 1]


def _link_layer(
    a: np.ndarray, fo: np.ndarray, cl: np.ndarray, linktype: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame: offset of the network header, its EtherType (0x0800 / 0x86DD / other), and
    whether the captured bytes hold the link header."""
    n = len(fo)
    l3 = np.zeros(n, np.int64)
    family = np.zeros(n, np.int64)
    if linktype == LINKTYPE_ETHERNET:
        ok = cl >= 14
        idx = np.flatnonzero(ok)
        et = _be16(a, fo[idx] + 12)
        off = fo[idx] + 14
        for _ in range(2):  # 802.1Q and 802.1ad (QinQ) tags
            tagged = np.isin(et, _VLAN_TPIDS)
            room = off + 4 <= fo[idx] + cl[idx]
            if not tagged.any():
                break
            short = tagged & ~room
            ok[idx[short]] = False
            t = np.flatnonzero(tagged & room)
            et[t] = _be16(a, off[t] + 2)
            off[t] += 4
        l3[idx], family[idx] = off, et
    elif linktype == LINKTYPE_LINUX_SLL:
        ok = cl >= 16
        idx = np.flatnonzero(ok)
        l3[idx], family[idx] = fo[idx] + 16, _be16(a, fo[idx] + 14)
    elif linktype == LINKTYPE_LINUX_SLL2:
        ok = cl >= 20
        idx = np.flatnonzero(ok)
        l3[idx], family[idx] = fo[idx] + 20, _be16(a, fo[idx])
    elif linktype in (LINKTYPE_RAW, *_DLT_RAW_ALIASES):
        ok = cl >= 1
        idx = np.flatnonzero(ok)
        version = a[fo[idx]] >> 4
        l3[idx] = fo[idx]
        family[idx] = np.where(version == 4, _ETH_IPV4, np.where(version == 6, _ETH_IPV6, 0))
    elif linktype == LINKTYPE_IPV4:
        ok = np.ones(n, bool)
        l3[:], family[:] = fo, _ETH_IPV4
    elif linktype == LINKTYPE_IPV6:
        ok = np.ones(n, bool)
        l3[:], family[:] = fo, _ETH_IPV6
    elif linktype == LINKTYPE_NULL:
        ok = cl >= 4
        idx = np.flatnonzero(ok)
        af = (
            a[fo[idx]].astype(np.int64)
            | a[fo[idx] + 1].astype(np.int64) << 8
            | a[fo[idx] + 2].astype(np.int64) << 16
            | a[fo[idx] + 3].astype(np.int64) << 24
        )
        swapped = (
            ((af & 0xFF) << 24) | ((af >> 8 & 0xFF) << 16) | ((af >> 16 & 0xFF) << 8) | (af >> 24)
        )
        af = np.where(af > 0xFFFF, swapped, af)
        l3[idx] = fo[idx] + 4
        family[idx] = np.where(
            af == 2, _ETH_IPV4, np.where(np.isin(af, (10, 24, 28, 30)), _ETH_IPV6, 0)
        )
    else:
        ok = np.zeros(n, bool)
    return l3, family, ok
