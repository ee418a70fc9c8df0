"""The link, IP and UDP layers of captured frames, vectorised over a block of a capture file.

`udp_datagrams` takes the frames of one block (their offsets, captured and original lengths,
capture times and link types) and finds the UDP payloads that are Livox datagrams. Link layers:
Ethernet (with 802.1Q / 802.1ad VLAN tags), Linux cooked SLL and SLL2, raw IP, BSD loopback.
IPv4 and IPv6 UDP; everything else is skipped and counted by kind in `TrafficCounts`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rig.errors import FormatError
from rig.livox import PAYLOAD_SIZE_BY_TYPE, PROTOCOL_VERSION
from rig.recording.pcap_format import (
    DLT_RAW_ALIASES,
    ETHERTYPE_IPV4,
    ETHERTYPE_IPV6,
    IP_PROTOCOL_UDP,
    LINKTYPE_ETHERNET,
    LINKTYPE_IPV4,
    LINKTYPE_IPV6,
    LINKTYPE_LINUX_SLL,
    LINKTYPE_LINUX_SLL2,
    LINKTYPE_NULL,
    LINKTYPE_RAW,
    SUPPORTED_LINKTYPES,
)

_VLAN_TPIDS = (0x8100, 0x88A8, 0x9100)
_IPV6_EXTENSION = (0, 43, 44, 50, 51, 60, 135, 139, 140)  # hop-by-hop, routing, fragment, ...
_IPV6_FRAGMENT = 44


@dataclass(frozen=True)
class DatagramChunk:
    """UDP payloads lying in one buffer (a block of the capture file)."""

    buf: np.ndarray  # (B,) uint8, the file bytes from `base_offset` on
    base_offset: int
    offsets: np.ndarray  # (n,) int64, where each payload starts in `buf`
    lengths: np.ndarray  # (n,) int64
    capture_ns: np.ndarray  # (n,) int64 capture time, ns since the Unix epoch
    src_ip: np.ndarray  # (n,) uint32 IPv4 source address (0 for IPv6)
    src_port: np.ndarray  # (n,) uint16
    dst_port: np.ndarray  # (n,) uint16

    def __len__(self) -> int:
        return len(self.offsets)

    def payloads(self) -> list[bytes]:
        raw = self.buf
        return [bytes(raw[o : o + n]) for o, n in zip(self.offsets.tolist(), self.lengths.tolist())]


@dataclass(frozen=True)
class CapturedFrames:
    """The frames of one block of a capture: offset in the block, captured and original length,
    capture time (ns since the Unix epoch), all (n,) int64; linktype: (n,) int64 per frame
    (pcapng), or None when the file has one (pcap)."""

    offsets: np.ndarray
    caplen: np.ndarray
    origlen: np.ndarray
    capture_ns: np.ndarray
    linktype: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.offsets)


class TrafficCounts:
    """What a pass over a capture left out: traffic that is not Livox data by kind (`skipped`),
    and malformed data by reason (`bad`). strict: malformed data raises FormatError with its byte
    offset in the file instead of being counted."""

    def __init__(self, strict: bool) -> None:
        self.strict = strict
        self.skipped: dict[str, int] = {}
        self.bad: dict[str, int] = {}

    def skip(self, kind: str, n: int = 1) -> None:
        if n:
            self.skipped[kind] = self.skipped.get(kind, 0) + int(n)

    def fail(self, reason: str, message: str, offset: int) -> None:
        """Raise in strict mode; count otherwise."""
        if self.strict:
            raise FormatError(message, offset)
        self.bad[reason] = self.bad.get(reason, 0) + 1

    def malformed(self, offsets: np.ndarray, what: str) -> None:
        """Frames at these file offsets whose `what` is inconsistent."""
        if not len(offsets):
            return
        if self.strict:
            raise FormatError(f"malformed frame: inconsistent {what}", int(offsets[0]))
        self.bad["malformed"] = self.bad.get("malformed", 0) + len(offsets)

    def short(self, mask: np.ndarray, kept: np.ndarray, cut: np.ndarray) -> None:
        """Frames of `mask` too short for their header and not in `kept`: cut by the snaplen
        (`cut`) or short on the wire."""
        short = mask.copy()
        short[kept] = False
        self.skip("snaplen_frame", int((short & cut).sum()))
        self.skip("short_frame", int((short & ~cut).sum()))


def udp_datagrams(
    data: bytes,
    base: int,
    frames: CapturedFrames,
    linktype: int,
    port: int | None,
    counts: TrafficCounts,
) -> DatagramChunk | None:
    """The Livox UDP payloads of the frames of a block (`data`, at file offset `base`).

    linktype: the file's link type, for frames without their own. port: UDP destination port to
    keep; None keeps every datagram that looks like Livox (protocol version 5, a known data type).
    """
    if not len(frames):
        return None
    a = np.frombuffer(data, np.uint8)
    fo, cl = frames.offsets, frames.caplen
    known = np.ones(len(fo), bool)  # frames of a supported link type
    if frames.linktype is None:
        l3, family, ok = _link_layer(a, fo, cl, linktype)
    else:
        lk = frames.linktype
        l3 = np.zeros(len(fo), np.int64)
        family = np.zeros(len(fo), np.int64)
        ok = np.zeros(len(fo), bool)
        for link in np.unique(lk).tolist():
            sel = np.flatnonzero(lk == link)
            if link not in SUPPORTED_LINKTYPES:
                counts.skip("link_type", len(sel))
                known[sel] = False
                continue
            l3[sel], family[sel], ok[sel] = _link_layer(a, fo[sel], cl[sel], link)
    return _udp(a, base, frames, l3, family, ok, known, port, counts)


def _udp(
    a: np.ndarray,
    base: int,
    frames: CapturedFrames,
    l3: np.ndarray,
    family: np.ndarray,
    ok: np.ndarray,
    known: np.ndarray,
    port: int | None,
    counts: TrafficCounts,
) -> DatagramChunk | None:
    fo, cl, ol = frames.offsets, frames.caplen, frames.origlen
    end = fo + cl  # end of the captured bytes of each frame
    cut = cl < ol
    counts.skip("short_frame", int((known & ~ok & ~cut).sum()))
    counts.skip("snaplen_frame", int((known & ~ok & cut).sum()))
    v4 = ok & (family == ETHERTYPE_IPV4)
    v6 = ok & (family == ETHERTYPE_IPV6)
    counts.skip("non_ip", int((ok & ~v4 & ~v6).sum()))
    n = len(fo)
    udp = np.zeros(n, np.int64)  # offset of the UDP header
    ip_end = np.zeros(n, np.int64)  # end of the IP packet per its length field
    is_udp = np.zeros(n, bool)

    idx = np.flatnonzero(v4 & (end - l3 >= 20))
    counts.short(v4, idx, cut)
    if len(idx):
        o = l3[idx]
        vihl = a[o].astype(np.int64)
        ihl = (vihl & 15) * 4
        total = _be16(a, o + 2)
        frag = _be16(a, o + 6)
        proto = a[o + 9]
        good = (vihl >> 4 == 4) & (ihl >= 20) & (total >= ihl)
        counts.malformed(base + fo[idx[~good]], "IPv4 header")
        idx, o, ihl, total, frag, proto = (v[good] for v in (idx, o, ihl, total, frag, proto))
        fragment = (frag & 0x3FFF) != 0
        counts.skip("fragment", int(fragment.sum()))
        counts.skip("non_udp", int((~fragment & (proto != IP_PROTOCOL_UDP)).sum()))
        keep = ~fragment & (proto == IP_PROTOCOL_UDP)
        idx = idx[keep]
        udp[idx] = o[keep] + ihl[keep]
        ip_end[idx] = o[keep] + total[keep]
        is_udp[idx] = True

    idx = np.flatnonzero(v6 & (end - l3 >= 40))
    counts.short(v6, idx, cut)
    if len(idx):
        o = l3[idx]
        good = (a[o] >> 4) == 6
        counts.malformed(base + fo[idx[~good]], "IPv6 header")
        idx, o = idx[good], o[good]
        nh = a[o + 6]
        ext = np.isin(nh, _IPV6_EXTENSION)
        counts.skip("fragment", int((nh == _IPV6_FRAGMENT).sum()))
        counts.skip("ipv6_ext", int((ext & (nh != _IPV6_FRAGMENT)).sum()))
        counts.skip("non_udp", int((~ext & (nh != IP_PROTOCOL_UDP)).sum()))
        keep = nh == IP_PROTOCOL_UDP
        idx = idx[keep]
        udp[idx] = o[keep] + 40
        ip_end[idx] = o[keep] + 40 + _be16(a, o[keep] + 4)
        is_udp[idx] = True

    idx = np.flatnonzero(is_udp)
    short = end[idx] - udp[idx] < 8
    if short.any():
        counts.short(np.ones(len(idx), bool), np.flatnonzero(~short), cut[idx])
    idx = idx[~short]
    if not len(idx):
        return None
    u = udp[idx]
    sport, dport, ulen = _be16(a, u), _be16(a, u + 2), _be16(a, u + 4)
    if port is not None:
        mine = dport == port
        counts.skip("port", int((~mine).sum()))
        idx, u, sport, dport, ulen = (v[mine] for v in (idx, u, sport, dport, ulen))
    # The IP length bounds the UDP datagram; frames shorter than 60 bytes carry padding.
    good = (ulen >= 8) & (u + ulen <= ip_end[idx])
    counts.malformed(base + fo[idx[~good]], "UDP length")
    idx, u, sport, dport, ulen = (v[good] for v in (idx, u, sport, dport, ulen))
    payload, length = u + 8, ulen - 8
    captured = payload + length <= end[idx]
    if not captured.all():
        lost = idx[~captured]
        for k in lost[cut[lost]].tolist():
            counts.fail(
                "snaplen",
                f"UDP datagram of {int(length[np.flatnonzero(idx == k)[0]])} bytes is cut "
                f"at {int(cl[k])} captured bytes of a {int(ol[k])}-byte frame (snaplen)",
                base + int(fo[k]),
            )
        counts.malformed(base + fo[lost[~cut[lost]]], "UDP length")
        idx, payload, length, sport, dport = (
            v[captured] for v in (idx, payload, length, sport, dport)
        )
    if port is None:
        # Auto mode: a Livox datagram has protocol version 5 and a known data type.
        ptr = np.minimum(payload, len(a) - 10)
        looks = (
            (length >= 18) & (a[ptr] == PROTOCOL_VERSION) & (PAYLOAD_SIZE_BY_TYPE[a[ptr + 9]] > 0)
        )
        counts.skip("non_livox", int((~looks).sum()))
        idx, payload, length, sport, dport = (
            v[looks] for v in (idx, payload, length, sport, dport)
        )
    return DatagramChunk(
        a,
        base,
        payload,
        length,
        frames.capture_ns[idx],
        _ipv4_sources(a, l3[idx], family[idx]),
        sport.astype(np.uint16),
        dport.astype(np.uint16),
    )


def _ipv4_sources(a: np.ndarray, l3: np.ndarray, family: np.ndarray) -> np.ndarray:
    """(n,) uint32 source address of each IPv4 packet starting at `l3`; 0 for IPv6."""
    src_ip = np.zeros(len(l3), np.uint32)
    is4 = family == ETHERTYPE_IPV4
    if is4.any():
        o = l3[is4] + 12
        src_ip[is4] = (
            a[o].astype(np.uint32) << 24
            | a[o + 1].astype(np.uint32) << 16
            | a[o + 2].astype(np.uint32) << 8
            | a[o + 3].astype(np.uint32)
        )
    return src_ip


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
    elif linktype in (LINKTYPE_RAW, *DLT_RAW_ALIASES):
        ok = cl >= 1
        idx = np.flatnonzero(ok)
        version = a[fo[idx]] >> 4
        l3[idx] = fo[idx]
        family[idx] = np.where(
            version == 4, ETHERTYPE_IPV4, np.where(version == 6, ETHERTYPE_IPV6, 0)
        )
    elif linktype == LINKTYPE_IPV4:
        ok = np.ones(n, bool)
        l3[:], family[:] = fo, ETHERTYPE_IPV4
    elif linktype == LINKTYPE_IPV6:
        ok = np.ones(n, bool)
        l3[:], family[:] = fo, ETHERTYPE_IPV6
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
            af == 2, ETHERTYPE_IPV4, np.where(np.isin(af, (10, 24, 28, 30)), ETHERTYPE_IPV6, 0)
        )
    else:
        ok = np.zeros(n, bool)
    return l3, family, ok
