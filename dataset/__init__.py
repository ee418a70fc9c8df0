"""LEAD's calibration, ground truth and datasets: from a rig capture (Tele-15 + camera + TLS
scans) to the dataset folder that `model/` trains on. No torch here.

Modules and subpackages:
    errors       the package's typed errors
    tls          terrestrial laser scans: one reader per file format (LAS/LAZ, E57, PLY, ...)
    kitti        KITTI raw data: layout, calibration, projected Velodyne, MEMS-like resampling
    store        the on-disk dataset (docs/dataset-format.md) and its reader (`DatasetReader`)
    card         the dataset card: counts, depth histograms, sample pictures
    calibration  `lead-calibrate`: stations registered, T_cam_lidar refined, calibration.yaml
    render       depth rendering: partial depth, the TLS ground truth, its masks and score
    build        `lead-build-dataset`: planning, tasks, executors and the build
"""

__all__ = ["build", "calibration", "card", "errors", "kitti", "render", "store", "tls"]
