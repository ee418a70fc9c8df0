"""A live Livox Tele-15 (SDK-1) on the network: control, data, GNSS time, recording, a fake.

Modules, each depending only on those above it:
    protocol     the control protocol on the wire: frames, CRCs, command bodies, frame builders
    control      discover a LiDAR; LidarControl, the host side of its control channel
    receiver     UdpReceiver: point and IMU datagrams from a UDP socket, batched on a thread
    gnss         GnssTimeSync: NMEA RMC from a serial port -> set-UTC commands
    record       record(out, options): the whole recording session, Ctrl-C included
    fake_sensor  FakeTele15: a loopback Tele-15 speaking the real protocol, for tests and demos
"""

from rig.live.control import DiscoveredLidar, LidarControl, discover, local_address_towards
from rig.live.fake_sensor import FakeStats, FakeTele15, ReplayPackets
from rig.live.gnss import GnssTimeSync, SyncCounts, open_serial, rmc_set_utc_request
from rig.live.protocol import (
    BROADCAST_PORT,
    HOST_CMD_PORT,
    HOST_DATA_PORT,
    LIDAR_CMD_PORT,
    BroadcastInfo,
    CmdType,
    ControlFrame,
    HandshakeRequest,
    HeartbeatAck,
    SetUtcRequest,
    WorkState,
    decode_frame,
)
from rig.live.receiver import DatagramBatch, ReceiverStats, StreamCounts, UdpReceiver
from rig.live.record import (
    RecordMonitor,
    RecordOptions,
    RecordResult,
    RecordStatus,
    check_output,
    record,
)

__all__ = [
    "BROADCAST_PORT",
    "HOST_CMD_PORT",
    "HOST_DATA_PORT",
    "LIDAR_CMD_PORT",
    "BroadcastInfo",
    "CmdType",
    "ControlFrame",
    "DatagramBatch",
    "DiscoveredLidar",
    "FakeStats",
    "FakeTele15",
    "GnssTimeSync",
    "HandshakeRequest",
    "HeartbeatAck",
    "LidarControl",
    "ReceiverStats",
    "RecordMonitor",
    "RecordOptions",
    "RecordResult",
    "RecordStatus",
    "ReplayPackets",
    "SetUtcRequest",
    "StreamCounts",
    "SyncCounts",
    "UdpReceiver",
    "WorkState",
    "check_output",
    "decode_frame",
    "discover",
    "local_address_towards",
    "open_serial",
    "record",
    "rmc_set_utc_request",
]
