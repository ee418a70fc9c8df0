"""ROS 1 / ROS 2 bags and MCAP files, read and written without a ROS install (rosbags for the
bag containers, mcap for bare MCAP files, our own vectorised message codec).

Modules, each depending only on those above it:
    definitions  message type names, the known definitions (Livox CustomMsg, nmea_msgs), typestores
    codec        ROS 1 / CDR serialisation from field definitions, arrays as numpy in one step
    bagfile      open_bag: ROS 1 .bag, ROS 2 folder / .db3, bare .mcap behind one interface
    messages     CustomMsg / PointCloud2 / Imu / Image / CompressedImage / NavSatFix <-> arrays
    reader       BagReader: a bag's Livox topic as a recording (`rig.recording.open_recording`)
"""
