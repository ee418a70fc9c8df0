"""The pcap / pcapng container and network numbers that the pcap reader and writer share.

The Livox SDK's host data port is 56001 (`LIVOX_DATA_PORT`); the Tele-15 sends points from source
port 60001 and IMU from 60003.
"""

from __future__ import annotations

LIVOX_DATA_PORT = 56001
LIVOX_POINT_SOURCE_PORT = 60001
LIVOX_IMU_SOURCE_PORT = 60003

# The libpcap file magic (first 4 bytes as stored) -> (struct byte order, nanosecond stamps).
PCAP_MAGIC: dict[bytes, tuple[str, bool]] = {
    b"\xd4\xc3\xb2\xa1": ("<", False),
    b"\xa1\xb2\xc3\xd4": (">", False),
    b"\x4d\x3c\xb2\xa1": ("<", True),
    b"\xa1\xb2\x3c\x4d": (">", True),
}
PCAPNG_SECTION_HEADER = 0x0A0D0D0A  # block type of the pcapng section header (a palindrome)
PCAPNG_BYTE_ORDER = {b"\x4d\x3c\x2b\x1a": "<", b"\x1a\x2b\x3c\x4d": ">"}  # as stored -> order

MAX_RECORD = 1 << 18  # a record claiming more captured bytes than this is corrupt...
MAX_SNAPLEN = 1 << 24  # ...unless the file's snaplen allows more, up to this
MAX_UDP_PAYLOAD = 65507

LINKTYPE_NULL = 0
LINKTYPE_ETHERNET = 1
LINKTYPE_RAW = 101  # raw IPv4 or IPv6, version from the first nibble
LINKTYPE_LINUX_SLL = 113
LINKTYPE_IPV4 = 228
LINKTYPE_IPV6 = 229
LINKTYPE_LINUX_SLL2 = 276
DLT_RAW_ALIASES = (12, 14)  # DLT_RAW on some BSDs / OpenBSD
SUPPORTED_LINKTYPES = (
    LINKTYPE_NULL,
    LINKTYPE_ETHERNET,
    LINKTYPE_RAW,
    LINKTYPE_LINUX_SLL,
    LINKTYPE_IPV4,
    LINKTYPE_IPV6,
    LINKTYPE_LINUX_SLL2,
    *DLT_RAW_ALIASES,
)

ETHERTYPE_IPV4, ETHERTYPE_IPV6 = 0x0800, 0x86DD
IP_PROTOCOL_UDP = 17
