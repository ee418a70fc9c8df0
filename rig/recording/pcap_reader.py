"""Reading Livox datagrams from pcap and pcapng captures, a block of the file at a time.

The container header is opened with dpkt's readers (`dpkt.pcap.Reader` validates the libpcap
magic, byte order, resolution, snaplen and link type; `dpkt.pcapng.Reader` the section header and
first interface block); the records are then walked here, block by block, because the readers'
iterators give float seconds (losing nanoseconds), hide the original length and the record
offsets, and do not notice a file cut mid record. The UDP payloads of one block of the file (~1000
datagrams) come out as one `DatagramChunk` (`rig.recording.network`) whose offsets point into that
block, ready for `rig.livox.decode_datagrams`, so a decode error names the datagram's byte offset
in the file.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Self

import numpy as np

from rig.errors import FormatError
from rig.livox import PacketBatch, decode_datagrams
from rig.recording.network import CapturedFrames, DatagramChunk, TrafficCounts, udp_datagrams
from rig.recording.pcap_format import (
    MAX_RECORD,
    MAX_SNAPLEN,
    PCAP_MAGIC,
    PCAPNG_BYTE_ORDER,
    PCAPNG_SECTION_HEADER,
    SUPPORTED_LINKTYPES,
)

BLOCK_SIZE = 1 << 20  # bytes of file per chunk: ~700 Tele-15 point datagrams
_MAX_BLOCK = MAX_RECORD + 4096  # the longest pcapng block accepted


@dataclass(frozen=True)
class _Interface:
    linktype: int
    snaplen: int
    ts_mul: int  # capture ns = ts * ts_mul // ts_div + offset_ns
    ts_div: int
    offset_ns: int


@dataclass(frozen=True)
class _Block:
    """What a record walk yields per block of the file: the bytes, their file offset, the frames."""

    data: bytes
    base: int
    frames: CapturedFrames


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
        self.counts = TrafficCounts(strict)
        self.file_size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            head = f.read(4)
            if head in PCAP_MAGIC:
                self._open_pcap(f, head)
            elif len(head) == 4 and struct.unpack("<I", head)[0] == PCAPNG_SECTION_HEADER:
                self._open_pcapng(f)
            else:
                raise FormatError(
                    f"expected a pcap magic (a1b2c3d4, a1b23c4d, either byte order) or a pcapng "
                    f"section header (0a0d0d0a), got {head.hex() or 'an empty file'}",
                    0,
                )

    @property
    def skipped(self) -> dict[str, int]:
        """Traffic of the latest pass that is not Livox data, by kind."""
        return self.counts.skipped

    @property
    def bad(self) -> dict[str, int]:
        """Malformed records and frames of the latest pass (lenient mode), by reason."""
        return self.counts.bad

    # -- opening

    def _open_pcap(self, f: BinaryIO, head: bytes) -> None:
        import dpkt

        self.format = "pcap"
        self.byte_order, self.nanosecond = PCAP_MAGIC[head]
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

    def _open_pcapng(self, f: BinaryIO) -> None:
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
        self.byte_order = PCAPNG_BYTE_ORDER.get(_read_at(self.path, 8, 4), ">")
        major, minor = struct.unpack(self.byte_order + "HH", _read_at(self.path, 12, 4))
        self.version = f"{major}.{minor}"
        self._data_start = 0  # the block walk re-reads the section header and interfaces

    def _check_pcapng_head(self, f: BinaryIO) -> None:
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
        if bom not in PCAPNG_BYTE_ORDER:
            raise FormatError(
                f"pcapng section header byte-order magic is {bom.hex()}, expected 1a2b3c4d in "
                "either byte order",
                8,
            )
        bo = PCAPNG_BYTE_ORDER[bom]
        pos = 0
        while True:
            f.seek(pos)
            block = f.read(8)
            if len(block) < 8:
                raise FormatError("pcapng file has no interface description block", pos)
            btype, blen = struct.unpack(bo + "II", block)
            if blen < 12 or blen % 4 or blen > _MAX_BLOCK:
                raise FormatError(
                    f"pcapng block length {blen}, expected a multiple of 4 from 12 to {_MAX_BLOCK}",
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
        self.counts = TrafficCounts(self.strict)
        walk = self._walk_pcap if self.format == "pcap" else self._walk_pcapng
        found = False
        for block in walk():
            chunk = udp_datagrams(
                block.data, block.base, block.frames, self.linktype, self.port, self.counts
            )
            if chunk is not None and len(chunk):
                found = True
                yield chunk
        if self.strict and not found and self.counts.skipped:
            # Traffic, but none of it Livox: the wrong file or the wrong port, not a recording.
            what = ", ".join(f"{k} {v:,}" for k, v in sorted(self.counts.skipped.items()))
            if self.port is None:
                wanted, hint = "no Livox datagram", "; --port N reads one UDP port's datagrams"
            else:
                wanted, hint = f"no datagram to UDP port {self.port}", ""
            raise FormatError(f"{self.path}: {wanted} among its frames (skipped: {what}){hint}")

    def _truncated(self, offset: int, have: int, need: int) -> None:
        message = (
            f"{self.format} file is truncated: the record at byte {offset} needs {need} bytes, "
            f"the file has {have} left"
        )
        self.counts.fail("truncated_tail", message, offset)

    # -- record walks: one `_Block` per block of the file

    def _walk_pcap(self) -> Iterator[_Block]:
        rec = struct.Struct(self.byte_order + "IIII")
        scale = 1 if self.nanosecond else 1000
        # The snaplen is the file's own claim: cap it, so a corrupt header cannot ask for GiBs.
        limit = min(max(self.snaplen, MAX_RECORD), MAX_SNAPLEN)
        fail = self.counts.fail
        with _Window(self.path, self._data_start, self.block_size) as win:
            if not win.advance(0, 16):
                return
            while True:
                data, base = win.data, win.base
                n, i = len(data), 0
                frames = _FrameList()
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
                        fail("record", f"pcap record header is corrupt: {what}", base + i)
                        stop = True
                        break
                    if i + 16 + caplen > n:
                        break
                    if origlen == 0:  # no link layer is 0 bytes long: zero padding, a wiped tail
                        fail("record", "pcap record of a 0-byte packet (zero padding?)", base + i)
                        i += 16 + caplen
                        continue
                    if caplen > origlen:
                        fail(
                            "record",
                            f"pcap record captures {caplen} bytes of a {origlen}-byte packet",
                            base + i,
                        )
                        i += 16 + caplen
                        continue
                    frames.add(i + 16, caplen, origlen, sec * 1_000_000_000 + frac * scale)
                    i += 16 + caplen
                yield _Block(data, base, frames.frames())
                if stop:
                    return
                need = 16 if i + 16 > n else 16 + rec.unpack_from(data, i)[2]
                if not win.advance(i, need):
                    if i < n:
                        self._truncated(base + i, n - i, need)
                    return

    def _walk_pcapng(self) -> Iterator[_Block]:
        interfaces: list[_Interface] = []
        bo = self.byte_order
        fail = self.counts.fail
        with _Window(self.path, 0, self.block_size) as win:
            if not win.advance(0, 28):
                return
            while True:
                data, base = win.data, win.base
                n, i = len(data), 0
                frames = _FrameList(with_links=True)
                stop = False
                while i + 12 <= n:
                    btype = struct.unpack_from(bo + "I", data, i)[0]
                    if btype == PCAPNG_SECTION_HEADER:
                        bom = data[i + 8 : i + 12]
                        if bom not in PCAPNG_BYTE_ORDER:
                            fail(
                                "block",
                                f"pcapng section header byte-order magic is {bom.hex()}, "
                                "expected 1a2b3c4d in either byte order",
                                base + i,
                            )
                            stop = True
                            break
                        bo = PCAPNG_BYTE_ORDER[bom]
                        interfaces = []
                    blen = struct.unpack_from(bo + "I", data, i + 4)[0]
                    if blen < 12 or blen % 4 or blen > _MAX_BLOCK:
                        fail(
                            "block",
                            f"pcapng block length {blen}, expected a multiple of 4 from 12 to "
                            f"{_MAX_BLOCK}",
                            base + i,
                        )
                        stop = True
                        break
                    if i + blen > n:
                        break
                    trailer = struct.unpack_from(bo + "I", data, i + blen - 4)[0]
                    if trailer != blen:
                        fail(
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
                            frames.add(*parsed)
                    i += blen
                yield _Block(data, base, frames.frames())
                if stop:
                    return
                need = 12
                if i + 8 <= n:
                    # Capped: a garbage length must not make us read the whole file at once.
                    need = min(max(12, struct.unpack_from(bo + "I", data, i + 4)[0]), _MAX_BLOCK)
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
            self.counts.fail(
                "block", f"pcapng interface description block is invalid: {err}", offset
            )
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

    def _packet_block(
        self,
        btype: int,
        data: bytes,
        i: int,
        blen: int,
        bo: str,
        interfaces: list[_Interface],
        base: int,
    ) -> tuple[int, int, int, int, int] | None:
        """(frame offset, caplen, origlen, capture ns, link type) of a packet block, or None."""
        fail = self.counts.fail
        if btype == 6:
            if blen < 32:
                fail("block", f"pcapng packet block of {blen} bytes, expected >= 32", base + i)
                return None
            iface, hi, lo, caplen, origlen = struct.unpack_from(bo + "IIIII", data, i + 8)
            fo = i + 28
        elif btype == 3:
            if blen < 16:
                fail("block", f"pcapng simple block of {blen} bytes, expected >= 16", base + i)
                return None
            iface, hi, lo = 0, 0, 0
            origlen = struct.unpack_from(bo + "I", data, i + 8)[0]
            caplen = min(origlen, blen - 16)
            fo = i + 12
        else:
            if blen < 32:
                fail("block", f"pcapng packet block of {blen} bytes, expected >= 32", base + i)
                return None
            iface = struct.unpack_from(bo + "H", data, i + 8)[0]
            hi, lo, caplen, origlen = struct.unpack_from(bo + "IIII", data, i + 12)
            fo = i + 28
        if fo + caplen > i + blen - 4:
            fail(
                "block",
                f"pcapng packet block of {blen} bytes cannot hold {caplen} captured bytes",
                base + i,
            )
            return None
        if iface >= len(interfaces):
            fail(
                "block",
                f"pcapng packet on interface {iface}, expected one of the {len(interfaces)} "
                "described before it",
                base + i,
            )
            return None
        if caplen > origlen:
            fail(
                "record",
                f"pcapng block captures {caplen} bytes of a {origlen}-byte packet",
                base + i,
            )
            return None
        itf = interfaces[iface]
        ts = (hi << 32) | lo
        stamp = ts * itf.ts_mul // itf.ts_div + itf.offset_ns
        if not 0 <= stamp < (1 << 63):
            fail("record", f"pcapng timestamp {ts} is out of range", base + i)
            return None
        return fo, caplen, origlen, stamp, itf.linktype


class _FrameList:
    """The frames a record walk finds in one block, gathered for `CapturedFrames`."""

    def __init__(self, with_links: bool = False) -> None:
        self.offsets: list[int] = []
        self.caplen: list[int] = []
        self.origlen: list[int] = []
        self.capture_ns: list[int] = []
        self.links: list[int] | None = [] if with_links else None

    def add(self, offset: int, caplen: int, origlen: int, capture_ns: int, link: int = 0) -> None:
        self.offsets.append(offset)
        self.caplen.append(caplen)
        self.origlen.append(origlen)
        self.capture_ns.append(capture_ns)
        if self.links is not None:
            self.links.append(link)

    def frames(self) -> CapturedFrames:
        return CapturedFrames(
            np.array(self.offsets, np.int64),
            np.array(self.caplen, np.int64),
            np.array(self.origlen, np.int64),
            np.array(self.capture_ns, np.int64),
            None if self.links is None else np.array(self.links, np.int64),
        )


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

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.f.close()


def _read_at(path: Path, offset: int, size: int) -> bytes:
    with open(path, "rb") as f:
        f.seek(offset)
        return f.read(size)
