"""`open_recording`: a recorded Livox file (pcap, pcapng, LVX) opened with the reader its first
bytes call for.

`READERS` is an explicit registry: format name -> how to recognise the format from the file's
first 16 bytes and how to open it. The suffix is not trusted.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from rig.errors import FormatError
from rig.recording.lvx_format import SIGNATURE
from rig.recording.lvx_reader import LvxReader
from rig.recording.pcap_format import PCAP_MAGIC, PCAPNG_SECTION_HEADER
from rig.recording.pcap_reader import PcapReader
from rig.recording.reader import Recording, RecordingReader

# (path, port, strict, point_interval_ns) -> the format's reader
Opener = Callable[[Path, int | None, bool, int | None], RecordingReader]


@dataclass(frozen=True)
class RecordingFormat:
    """One registry entry: how to recognise a format from the file's first 16 bytes, and open it."""

    name: str
    matches: Callable[[bytes], bool]
    open: Opener


def _open_pcap(
    path: Path, port: int | None, strict: bool, point_interval_ns: int | None
) -> PcapReader:
    return PcapReader(path, port=port, strict=strict, point_interval_ns=point_interval_ns)


def _open_lvx(
    path: Path, port: int | None, strict: bool, point_interval_ns: int | None
) -> LvxReader:
    return LvxReader(path, strict=strict, point_interval_ns=point_interval_ns)


def _is_pcap(head: bytes) -> bool:
    return head[:4] in PCAP_MAGIC


def _is_pcapng(head: bytes) -> bool:
    return head[:4] == PCAPNG_SECTION_HEADER.to_bytes(4, "little")


def _is_lvx(head: bytes) -> bool:
    return head[:10] == SIGNATURE


READERS: dict[str, RecordingFormat] = {
    "pcap": RecordingFormat("pcap", _is_pcap, _open_pcap),
    "pcapng": RecordingFormat("pcapng", _is_pcapng, _open_pcap),
    "lvx": RecordingFormat("lvx", _is_lvx, _open_lvx),
}


def detect_format(path: str | os.PathLike) -> str:
    """The registry name of the file's format, from its magic bytes (the suffix is not trusted)."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(16)
    for name, fmt in READERS.items():
        if fmt.matches(head):
            return name
    raise FormatError(
        f"expected a pcap, pcapng or LVX file, got {path.name!r} starting with "
        f"{head[:10].hex(' ') or 'nothing (empty file)'}",
        0,
    )


def open_recording(
    path: str | os.PathLike,
    *,
    port: int | None = None,
    strict: bool = True,
    point_interval_ns: int | None = None,
) -> Recording:
    """Open a pcap, pcapng or LVX (v1.0, v1.1) recording of Livox SDK-1 packets.

    port: pcap only, the UDP destination port of the Livox data (the SDK's data port is 56001);
    None keeps every UDP datagram that looks like a Livox packet (protocol version 5, a known
    data type), and counts the rest as skipped. With a port, every datagram to it must be valid.
    strict: raise FormatError / PacketError (with the byte offset) on the first malformed record
    or packet; otherwise skip and count them in `Recording.stats` and carry on.
    point_interval_ns: time between samples; None takes the data type's default.
    """
    path = Path(path)
    reader = READERS[detect_format(path)].open(path, port, strict, point_interval_ns)
    return Recording(path, reader)
