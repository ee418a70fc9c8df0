"""The Foxglove scenes of dataset.scene, read back with the mcap reader: `lead-calibrate --mcap`
on the simulated capture's calibration, and `lead-export` of its dataset samples."""

from __future__ import annotations

import numpy as np

import cli
from dataset.build import BuildConfig, build_dataset
from dataset.calibration.outputs import calibration_document
from dataset.scene import calibration_scene, depth_points
from dataset.store import DatasetReader
from rig.geometry import rotation_angle_deg
from tests.rig.test_foxglove import cloud_array, read_scene


def _T(tf) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    r = tf.rotation
    T[:3, :3] = Rotation.from_quat([r.x, r.y, r.z, r.w]).as_matrix()
    T[:3, 3] = [tf.translation.x, tf.translation.y, tf.translation.z]
    return T


def test_calibration_scene(run, tmp_path):
    counts = calibration_scene(run, tmp_path / "cal.mcap")
    got = read_scene(tmp_path / "cal.mcap")
    assert {t: len(v) for t, v in got.items()} == counts
    tfs = {(m.parent_frame_id, m.child_frame_id): m for _, m in got["/tf"]}
    for st in run.stations:
        n = st.name
        ((name, lidar),) = got[f"/{n}/lidar"]
        assert name == "foxglove.PointCloud" and lidar.frame_id == f"{n}/lidar"
        pts = cloud_array(lidar)
        assert len(pts) == len(st.accumulated.points)
        assert np.allclose(pts["x"], st.accumulated.points[:, 0], atol=1e-4)
        ((_, tls),) = got[f"/{n}/tls"]
        assert len(cloud_array(tls)) == len(st.scan.points) and tls.frame_id == f"{n}/tls"
        assert (
            rotation_angle_deg(_T(tfs[(f"{n}/lidar", f"{n}/tls")]), st.alignment.T_lidar_tls) < 1e-6
        )
        T_lidar_cam = _T(tfs[(f"{n}/lidar", f"{n}/camera")])
        assert np.allclose(np.linalg.inv(T_lidar_cam), run.T_cam_lidar, atol=1e-9)
        for topic in ("image", "overlay"):
            ((schema, img),) = got[f"/{n}/{topic}"]
            assert schema == "foxglove.RawImage" and img.frame_id == f"{n}/camera"
            assert (img.width, img.height) == (run.intrinsics.width, run.intrinsics.height)
        ((_, cal),) = got[f"/{n}/calibration"]
        assert list(cal.K) == run.intrinsics.K.reshape(-1).tolist()


def test_sample_scene_through_lead_export(run, capture, tmp_path, capsys):
    ds = tmp_path / "ds"
    calib = calibration_document(run, "test")
    build_dataset(ds, captures=[capture], cfg=BuildConfig(), calibrations={str(capture): calib})
    reader = DatasetReader(ds, "test")
    sample = reader.sample(0)
    out = tmp_path / "s.mcap"
    assert cli.export_main([str(ds), str(out), "--sample", sample.id]) == 0
    got = read_scene(out)
    sid = sample.id
    assert set(got) == {f"/{sid}/{t}" for t in ("image", "calibration", "partial", "gt")}
    ((_, gt),) = got[f"/{sid}/gt"]
    arr = cloud_array(gt)
    xyz, z = depth_points(sample.gt, sample.intrinsics)
    assert len(arr) == int((sample.gt > 0).sum()) and np.array_equal(arr["depth"], z)
    assert np.array_equal(arr["z"], xyz[:, 2]) and gt.frame_id == f"{sid}/camera"
    ((_, img),) = got[f"/{sid}/image"]
    assert img.data == np.ascontiguousarray(sample.image).tobytes()
    assert cli.export_main([str(ds), str(tmp_path / "x.mcap"), "--sample", "nope"]) == 2
    assert "no sample 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()
