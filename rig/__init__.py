"""The sensor side of the LEAD toolkit: a Livox Tele-15 + camera + Riegl VZ-2000 rig, no torch.

Modules and subpackages (`import rig` loads none of them):
    errors       the typed errors every failure on bad input raises (LeadError, RigError, ...)
    files        the one atomic writer: OutputFile, atomic_write, OutputFolder
    settings     the one settings loader: strict YAML into pydantic models, one error format
    timebase     the one time base: GPS/LAS time, the leap table, Livox type-3 stamps
    geometry     rigid transforms (SE(3)) and the frame conventions of the toolkit
    livox        Livox SDK-1 UDP packets: data types, decoding, encoding, LidarPoints
    camera       the camera model: intrinsics, projection, unprojection, undistortion
    frames       image files, Bayer mosaics and folders of timestamped frames
    charuco      camera intrinsic calibration from ChArUco board views
    capture      a capture folder and its rig.yaml: what was measured and where it lies
    association  camera frames matched with the LiDAR points around their stamps
    nmea         NMEA RMC fixes, speed tracks and the distance driven
    recording    recorded Livox files (pcap, pcapng, LVX): read, write, inspect, convert
    ros          ROS 1 / ROS 2 bags and MCAP without ROS: Livox points, IMU, images, GNSS
    foxglove     MCAP views of a calibration or a dataset sample in Foxglove's schemas
    live         a live sensor: control protocol, UDP receiver, GNSS time sync, recording
    sim          the rig simulator: a procedural street as a capture with its ground truth
"""

__all__ = [
    "association",
    "camera",
    "capture",
    "charuco",
    "errors",
    "files",
    "foxglove",
    "frames",
    "geometry",
    "live",
    "livox",
    "nmea",
    "recording",
    "ros",
    "settings",
    "sim",
    "timebase",
]
