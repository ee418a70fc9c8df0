"""The package's typed errors. Every failure on bad input is one of these, with a message that
says what was expected and what was found (and, for binary data, at which byte offset)."""

from __future__ import annotations


class LeadError(Exception):
    """Base of every error the toolkit raises on bad input or a failed operation."""


class RigError(LeadError):
    """A sensor, recording or rig-description problem."""


class PacketError(RigError):
    """A Livox datagram that does not follow the SDK-1 protocol.

    `offset` is the byte offset of the datagram (in its file, when read from one), or None.
    """

    def __init__(self, message: str, offset: int | None = None) -> None:
        super().__init__(message if offset is None else f"{message} (at byte {offset})")
        self.offset = offset


class FormatError(RigError):
    """A recording or data file (pcap, LVX, LAS, image, CSV, YAML) that is malformed."""

    def __init__(self, message: str, offset: int | None = None) -> None:
        super().__init__(message if offset is None else f"{message} (at byte {offset})")
        self.offset = offset


class ControlError(RigError):
    """A control-protocol frame that is malformed, or a sensor that did not answer as expected."""


class SyncError(RigError):
    """Time synchronisation failed: a bad NMEA sentence, or no data within the allowed offset."""


class CameraError(RigError):
    """Camera frames, intrinsics or calibration images that cannot be used."""
