"""Message types: the definitions a bag carries, the known ones it may lack, and the names of the
types the toolkit reads and writes.

A ROS 1 bag and an MCAP file carry every type's definition; a ROS 2 bag before Iron carries only
the type names. `type_store(...)` builds one rosbags typestore per bag from the definitions it
carries, completed from the known ones (the ROS 1 Noetic or ROS 2 Humble standard messages plus
the Livox driver and nmea_msgs types written out below); a type found in neither is refused with
its name. Type names are kept in rosbags' normalised form, `package/msg/Name`.
"""

from __future__ import annotations

from collections.abc import Iterable

from rig.errors import FormatError

# The Livox drivers' point cloud message (livox_ros_driver for ROS 1, livox_ros_driver2 for both,
# livox_interfaces for livox_ros2_driver):
# the same fields in both, the header written the way each ROS version spells it.
CUSTOM_POINT_MSG = """\
uint32 offset_time      # offset time relative to the base time
float32 x               # X axis, unit:m
float32 y               # Y axis, unit:m
float32 z               # Z axis, unit:m
uint8 reflectivity      # reflectivity, 0~255
uint8 tag               # livox tag
uint8 line              # laser number in lidar
"""
_CUSTOM_MSG = """\
{header} header           # ROS standard message header
uint64 timebase           # The time of first point
uint32 point_num          # Total number of pointclouds
uint8  lidar_id           # Lidar device id number
uint8[3]  rsvd            # Reserved use
{package}/CustomPoint[] points    # Pointcloud data
"""
NMEA_SENTENCE_MSG = """\
# A message representing a single NMEA0183 sentence.
{header} header
# This should only contain ASCII characters in order to be a valid NMEA0183 sentence.
string sentence
"""

LIVOX_PACKAGES = ("livox_ros_driver", "livox_ros_driver2", "livox_interfaces")
CUSTOM_MSG_TYPES = tuple(f"{p}/msg/CustomMsg" for p in LIVOX_PACKAGES)
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
NMEA_SENTENCE = "nmea_msgs/msg/Sentence"

POINT_TYPES = (*CUSTOM_MSG_TYPES, POINTCLOUD2)
IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)
GNSS_TYPES = (NAVSATFIX, NMEA_SENTENCE)


def normalise(msgtype: str) -> str:
    """`package/Name` (ROS 1, MCAP ros1msg schemas) -> `package/msg/Name`; others unchanged."""
    parts = msgtype.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return msgtype.strip()


def ros1_name(msgtype: str) -> str:
    """`package/msg/Name` -> `package/Name`, the spelling of ROS 1 bags."""
    parts = msgtype.split("/")
    return f"{parts[0]}/{parts[-1]}" if len(parts) == 3 else msgtype


def known_types(ros1: bool) -> dict:
    """The Livox and nmea_msgs field definitions, for ROS 1 or ROS 2 (rosbags' Typesdict)."""
    from rosbags.typesys import get_types_from_msg

    header = "Header" if ros1 else "std_msgs/Header"
    out: dict = {}
    for package in LIVOX_PACKAGES:
        out.update(get_types_from_msg(CUSTOM_POINT_MSG, f"{package}/msg/CustomPoint"))
        text = _CUSTOM_MSG.format(header=header, package=package)
        out.update(get_types_from_msg(text, f"{package}/msg/CustomMsg"))
    out.update(get_types_from_msg(NMEA_SENTENCE_MSG.format(header=header), NMEA_SENTENCE))
    return out


def _fallback(ros1: bool):
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    store.register(known_types(ros1))
    return store


def parse_definition(text: str, msgtype: str, idl: bool = False) -> dict:
    """The field definitions of `msgtype` and its dependencies from a definition text (.msg, with
    the `MSG:` sections of its dependencies, or IDL); FormatError naming the type otherwise."""
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    try:
        if not idl:
            return dict(get_types_from_msg(text, msgtype))
        sep = "=" * 80 + "\n"
        out: dict = {}
        parts = text.split(sep)[1:] if text.startswith(sep + "IDL: ") else [text]
        for part in parts:
            body = part.split("\n", 1)[1] if part.startswith("IDL: ") else part
            out.update(get_types_from_idl(body))
        return out
    except Exception as err:  # rosbags' parsers raise several kinds on a bad text
        raise FormatError(f"the definition of {msgtype} cannot be parsed: {err}") from None


def type_store(carried: dict, wanted: Iterable[str], ros1: bool):
    """A rosbags typestore of the definitions a bag carries (`carried`, a Typesdict), completed
    for the `wanted` types and their dependencies from the known definitions. FormatError for a
    wanted type, or a dependency, that neither has."""
    from rosbags.typesys import Stores, get_typestore

    fallback = _fallback(ros1)
    types = dict(carried)
    todo = list(wanted)
    while todo:
        name = todo.pop()
        if name not in types:
            if name not in fallback.fielddefs:
                raise FormatError(
                    f"unknown message type {name}: the bag carries no definition of it and it is "
                    "not a standard ROS, Livox driver or nmea_msgs type"
                )
            types[name] = fallback.fielddefs[name]
        todo.extend(_dependencies(types[name]))
    store = get_typestore(Stores.EMPTY)
    try:
        store.register(types)
    except Exception as err:
        raise FormatError(f"the bag's message definitions are inconsistent: {err}") from None
    return store


def _dependencies(fielddef) -> list[str]:
    """The message types a field definition refers to."""
    out = []
    for _, (node, desc) in fielddef[1]:
        while node in (3, 4):  # ARRAY, SEQUENCE: (element (node, desc), length)
            node, desc = desc[0]
        if node == 2:  # NAME
            out.append(desc)
    return out
