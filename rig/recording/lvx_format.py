"""The LVX v1.0 / v1.1 file layout (Livox Viewer 0.x, SDK-1 recorder) and its device infos.

Layout (packed, little endian; /work/shared/reference/livox.md section 2.1):
public header 24 B ("livox_tech" + NULs, u8 version[4], u32 magic 0xAC0EA767); private header
(v1.1: u32 frame_duration ms, u8 device_count; v1.0: u8 device_count); device_count device infos
(v1.1: 59 B, v1.0: 58 B, no extrinsic_enable); then frames. A frame is a header (v1.1: u64
current_offset, next_offset, frame_index = 24 B; v1.0 adds u64 packet_count = 32 B, offsets
absolute) followed by packages: u8 device_index + the Livox UDP datagram (v1.1: any data type,
size from its data type; v1.0: always 19 + 100 x (f32 x, y, z metres, u8 reflectivity) = 1319 B).
LVX2 (version 2.x, Livox Viewer 2, Mid-360 / HAP) is another format, refused by the reader.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from rig.errors import FormatError
from rig.livox import DEVICE_TYPE_TELE15, HEADER_SIZE

SIGNATURE = b"livox_tech"
MAGIC = 0xAC0EA767
PUBLIC_HEADER = struct.Struct("<16s4BI")
DEVICE_V11 = struct.Struct("<16s16sBBB6f")
DEVICE_V10 = struct.Struct("<16s16sBB6f")
FRAME_V11 = struct.Struct("<QQQ")
FRAME_V10 = struct.Struct("<QQQQ")
PACKAGE_V10_SIZE = 1 + HEADER_SIZE + 100 * 13
DEFAULT_FRAME_DURATION_MS = 50
MAX_FRAME_BYTES = 64 << 20  # a larger frame is corrupt (the SDK's own reader allows 2 MiB)

DEVICE_TYPES = {0: "Hub", 1: "Mid-40", 2: "Tele-15", 3: "Horizon", 6: "Mid-70", 7: "Avia"}


@dataclass(frozen=True)
class LvxDevice:
    """One device info entry of an LVX file; roll .. z are the LiDAR's extrinsics, used when
    `extrinsic_enable`."""

    broadcast_code: str = ""  # the LiDAR's serial + suffix, <= 15 ASCII characters
    hub_code: str = ""  # the Hub's, "" without a hub
    device_index: int = 0  # the index packages refer to, 0 .. device_count - 1
    device_type: int = DEVICE_TYPE_TELE15  # 1 Mid-40, 2 Tele-15, 3 Horizon, 6 Mid-70, 7 Avia, 0 Hub
    extrinsic_enable: bool = False
    roll: float = 0.0  # degrees
    pitch: float = 0.0
    yaw: float = 0.0
    x: float = 0.0  # metres
    y: float = 0.0
    z: float = 0.0

    def __post_init__(self) -> None:
        for name in ("broadcast_code", "hub_code"):
            code = getattr(self, name)
            if len(code) > 15 or not code.isascii() or "\0" in code:
                raise FormatError(f"LVX {name} must be at most 15 ASCII characters, got {code!r}")
        for name in ("device_index", "device_type"):
            if not 0 <= int(getattr(self, name)) <= 255:
                raise FormatError(f"LVX {name} must be 0 to 255, got {getattr(self, name)}")

    def pack(self) -> bytes:
        """The 59-byte v1.1 device info."""
        return DEVICE_V11.pack(
            self.broadcast_code.encode("ascii"),
            self.hub_code.encode("ascii"),
            int(self.device_index),
            int(self.device_type),
            int(bool(self.extrinsic_enable)),
            self.roll,
            self.pitch,
            self.yaw,
            self.x,
            self.y,
            self.z,
        )


def code_text(raw: bytes) -> str:
    """A broadcast or hub code field (NUL padded, 16 bytes) as text."""
    return raw.split(b"\0", 1)[0].decode("ascii", "replace")[:15]
