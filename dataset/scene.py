"""Foxglove scenes (MCAP, `rig.foxglove`) of a calibration run and of dataset samples, to check
them by eye in 3D.

Calibration (`calibration_scene`), per station NAME, all stamped at the middle of its window:
    /NAME/lidar        foxglove.PointCloud        the accumulated Tele-15 points, frame NAME/lidar
                                                  (x y z, reflectivity)
    /NAME/tls          foxglove.PointCloud        the TLS scan, frame NAME/tls (x y z[, intensity])
    /NAME/image        foxglove.RawImage          the camera frame nearest the window's middle
    /NAME/overlay      foxglove.RawImage          the aligned scan projected into it (as qa/)
    /NAME/calibration  foxglove.CameraCalibration the camera, frame NAME/camera
    /tf                foxglove.FrameTransform    NAME/lidar -> NAME/tls (T_lidar_tls) and
                                                  NAME/lidar -> NAME/camera (T_cam_lidar^-1)
Dataset samples (`sample_scene`), per sample ID, in its camera frame ID/camera:
    /ID/image, /ID/calibration, /ID/partial and /ID/gt (foxglove.PointCloud of the depth maps'
    pixels lifted to 3D, with a depth field), stamped at the frame's time.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rig.camera import Intrinsics, pixel_rays
from rig.foxglove import SceneWriter


def calibration_scene(run, path: str | os.PathLike) -> dict[str, int]:
    """Write the MCAP of a `dataset.calibration.CalibrationRun`; returns messages per topic."""
    from dataset.calibration.calibrate import station_frames
    from dataset.calibration.qa import overlay

    cap = run.capture
    frames = cap.frames()
    T_lidar_cam = np.linalg.inv(run.T_cam_lidar)
    with SceneWriter(path) as scene:
        for st in run.stations:
            name, acc, a = st.name, st.accumulated, st.alignment
            t = (acc.window_ns[0] + acc.window_ns[1]) // 2
            scene.transform(t, f"{name}/lidar", f"{name}/tls", a.T_lidar_tls)
            scene.transform(t, f"{name}/lidar", f"{name}/camera", T_lidar_cam)
            scene.point_cloud(f"/{name}/lidar", t, f"{name}/lidar", acc.points,
                              {"reflectivity": acc.reflectivity.astype(np.float32)})  # fmt: skip
            tls = {} if st.scan.intensity is None else {"intensity": st.scan.intensity}
            scene.point_cloud(f"/{name}/tls", t, f"{name}/tls", st.scan.points, tls)
            image = frames.load(station_frames(cap, acc.window_ns, 1)[0])
            scene.image(f"/{name}/image", t, f"{name}/camera", _rgb8(image))
            drawn = overlay(image, run.intrinsics, run.T_cam_lidar @ a.T_lidar_tls, st.scan.points,
                            radius=run.config.qa.point_radius_px)  # fmt: skip
            scene.image(f"/{name}/overlay", t, f"{name}/camera", drawn)
            scene.camera_calibration(f"/{name}/calibration", t, f"{name}/camera", run.intrinsics)
        return dict(scene.counts)


def _rgb8(image: np.ndarray) -> np.ndarray:
    if image.dtype == np.uint16:
        return (image >> 8).astype(np.uint8)
    return image


def depth_points(depth: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """The pixels of a depth map ((H, W) z-depth metres, 0 = none) as camera-frame points:
    ((N, 3) float32 metres, (N,) float32 depth)."""
    valid = depth > 0
    rays = pixel_rays(intrinsics)[valid]
    z = depth[valid].astype(np.float64)
    return (rays * z[:, None]).astype(np.float32), z.astype(np.float32)


def sample_scene(
    ds: str | os.PathLike, sample_ids: Sequence[str], path: str | os.PathLike
) -> dict[str, int]:
    """Write the MCAP of dataset samples (by id); returns messages per topic."""
    from dataset.store import DatasetReader

    reader = DatasetReader(Path(ds))
    with SceneWriter(path) as scene:
        for k, sid in enumerate(sample_ids):
            s = reader.sample(reader.index_of(sid))
            t = s.record.source.timestamp_ns or k * 1_000_000_000
            frame = f"{sid}/camera"
            scene.image(f"/{sid}/image", t, frame, s.image)
            scene.camera_calibration(f"/{sid}/calibration", t, frame, s.intrinsics)
            for what, depth in (("partial", s.partial_depth), ("gt", s.gt)):
                if depth is not None:
                    xyz, z = depth_points(depth, s.intrinsics)
                    scene.point_cloud(f"/{sid}/{what}", t, frame, xyz, {"depth": z})
        return dict(scene.counts)
