"""Recorded Livox files (pcap, pcapng, LVX 1.0 / 1.1) and bags (ROS 1, ROS 2, MCAP: `rig.ros`):
reading, writing, inspecting, converting.

`open_recording(path)` opens a file with the reader its first bytes call for and returns a
`Recording`, whose passes yield decoded packets (`chunks`), packet frames (`frames`) or fixed time
windows of samples (`sweeps`).

Modules, each depending only on those above it:
    batches      PacketFrame, RecordingStats, slicing and joining batches, the frame cut
    sweeps       Sweep and the SweepCutter that cuts time windows from a stream of batches
    datagrams    datagrams in one flat buffer; DatagramFile, the base of the file writers
    pcap_format  pcap / pcapng container constants, link types, the Livox UDP ports
    network      link, IP and UDP layers of captured frames (vectorised) -> DatagramChunk
    pcap_reader  PcapReader: pcap and pcapng captures, a block at a time
    pcap_writer  PcapWriter: Livox datagrams as Ethernet/IPv4/UDP frames in a libpcap file
    lvx_format   the LVX 1.0 / 1.1 layout and LvxDevice
    lvx_reader   LvxReader: streaming frames and packages; decode_v10 for v1.0 packages
    lvx_writer   LvxWriter: datagrams into LVX 1.1 frames
    reader       Recording (the passes) over the RecordingReader protocol
    registry     READERS (format -> recogniser and opener; bags: rig.ros.BagReader), open_recording
    summary      summarize: the lead-inspect summary, one batch at a time
    export       write_ply / write_las / write_csv of the real returns, streaming
    convert      convert_recording: pcap <-> LVX bit for bit, any recording to a bag, a point export
"""

from rig.recording.batches import DEFAULT_FRAME_NS, PacketFrame, RecordingStats, frame_starts
from rig.recording.convert import ConvertResult, DatagramRun, convert_recording, datagram_runs
from rig.recording.datagrams import DatagramFile, datagram_buffer
from rig.recording.export import (
    CSV_COLUMNS,
    EXPORTERS,
    PLY_VERTEX,
    read_ply,
    write_csv,
    write_las,
    write_ply,
)
from rig.recording.lvx_format import DEVICE_TYPE_TELE15, DEVICE_TYPES, LvxDevice
from rig.recording.lvx_reader import LvxFrame, LvxPackage, LvxReader, PackageBlock, decode_v10
from rig.recording.lvx_writer import MAX_FRAME_PACKAGES, LvxWriter
from rig.recording.network import DatagramChunk
from rig.recording.pcap_format import (
    LIVOX_DATA_PORT,
    LIVOX_IMU_SOURCE_PORT,
    LIVOX_POINT_SOURCE_PORT,
    SUPPORTED_LINKTYPES,
)
from rig.recording.pcap_reader import PcapReader
from rig.recording.pcap_writer import PcapWriter
from rig.recording.reader import Recording, RecordingReader
from rig.recording.registry import READERS, RecordingFormat, detect_format, open_recording
from rig.recording.summary import Summary, summarize, tag_counts
from rig.recording.sweeps import CLOCK_RESET_NS, Sweep, SweepCutter

__all__ = [
    "CLOCK_RESET_NS",
    "CSV_COLUMNS",
    "DEFAULT_FRAME_NS",
    "DEVICE_TYPES",
    "DEVICE_TYPE_TELE15",
    "EXPORTERS",
    "LIVOX_DATA_PORT",
    "LIVOX_IMU_SOURCE_PORT",
    "LIVOX_POINT_SOURCE_PORT",
    "MAX_FRAME_PACKAGES",
    "PLY_VERTEX",
    "READERS",
    "SUPPORTED_LINKTYPES",
    "ConvertResult",
    "DatagramChunk",
    "DatagramFile",
    "DatagramRun",
    "LvxDevice",
    "LvxFrame",
    "LvxPackage",
    "LvxReader",
    "LvxWriter",
    "PackageBlock",
    "PacketFrame",
    "PcapReader",
    "PcapWriter",
    "Recording",
    "RecordingFormat",
    "RecordingReader",
    "RecordingStats",
    "Summary",
    "Sweep",
    "SweepCutter",
    "convert_recording",
    "datagram_buffer",
    "datagram_runs",
    "decode_v10",
    "detect_format",
    "frame_starts",
    "open_recording",
    "read_ply",
    "summarize",
    "tag_counts",
    "write_csv",
    "write_las",
    "write_ply",
]
