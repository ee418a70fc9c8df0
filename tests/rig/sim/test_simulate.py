"""The simulated capture as a whole: layout, readers, schema, determinism, options, atomicity."""

from __future__ import annotations

import hashlib
import itertools
from dataclasses import replace

import laspy
import numpy as np
import pytest

from rig.capture import CaptureError, open_capture, parse_rig
from rig.errors import RigError
from rig.frames import FrameFolder
from rig.geometry import invert, rotation_angle_deg, translation_error_m
from rig.livox import TimestampType
from rig.nmea import parse_rmc
from rig.recording import open_recording, summarize
from rig.sim import get_preset, load_truth, simulate
from rig.sim.vz2000 import read_ply_xyz
from tests.rig.sim.conftest import MICRO


def _tree_digest(root) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_capture_layout(sim_capture, sim_truth):
    cap = open_capture(sim_capture)  # every path in rig.yaml exists
    assert cap.lidar_recording == sim_capture / "lidar" / "tele15.pcap"
    assert [s.name for s in cap.rig.stations] == [s.name for s in sim_truth.stations]
    for st in cap.rig.stations:
        assert cap.scan_path(st.name).stem == st.name
        assert (sim_capture / "tls" / f"{st.name}.ply").is_file()
    assert (sim_capture / "truth" / "truth.yaml").is_file()
    assert not list(sim_capture.parent.glob(".*partial*"))


def test_pcap_and_lvx_show_the_tele15(sim_capture):
    for name in ("tele15.pcap", "tele15.lvx"):
        with open_recording(sim_capture / "lidar" / name) as rec:
            s = summarize(rec)
        assert s["data_types"].keys() == {"2", "6"}
        assert s["point_rate_hz"] == pytest.approx(240_000, rel=0.01)  # zero slots included
        assert s["packet_spacing_ns"]["median"] == 399_360
        assert s["fov_deg"]["horizontal"] == pytest.approx(14.5, abs=0.2)
        # the extent of the returns: the sky at the top of the view may trim it a little
        assert s["fov_deg"]["vertical"] == pytest.approx(16.2, abs=0.35)
        assert s["status"]["word"] == "0x40006840"
        assert s["zero_points"] > 0 and s["points"] > 0.5 * s["point_slots"]
        assert set(s["tags"]) == {"0x10", "0x18"} and s["tags"]["0x18"] < 0.02 * s["points"]
        assert s["range_m"][0] >= 3.0 and s["range_m"][1] > 150.0
        assert s["imu_packets"] == pytest.approx(s["duration_s"] * 200, abs=3)
        assert s["bad_packets"]["count"] == 0 and s["skipped"]["count"] == 0
        assert abs(s["imu_first"]["acc_g"][2] - 1.0) < 0.02


def test_las_ply_and_frames_open(sim_capture, sim_truth):
    for st in sim_truth.stations:
        las = laspy.read(sim_capture / "tls" / f"{st.name}.las")
        assert las.header.version.minor == 4 and len(las.points) == st.tls_points
        xyz = np.stack([las.x, las.y, las.z], axis=1)
        assert (
            np.abs(xyz - read_ply_xyz(sim_capture / "tls" / f"{st.name}.ply")).max()
            <= 0.0005 + 1e-9
        )
        r = np.linalg.norm(xyz, axis=1)
        assert r.min() > 2.5 - 0.002 and r.max() > 500.0  # mm coordinates; reaches far structures
    cap = open_capture(sim_capture)
    frames = FrameFolder(cap.camera_frames)
    img = frames.load(0)
    assert img.shape == (cap.intrinsics.height, cap.intrinsics.width, 3)
    steps = np.diff(frames.timestamps_ns)
    assert np.median(steps) == pytest.approx(1e8, abs=5e5) and steps.std() > 1e4  # 10 Hz, jitter


def test_rig_yaml_validates_and_rejects_unknown_keys(sim_capture):
    text = (sim_capture / "rig.yaml").read_text()
    parse_rig(text)
    with pytest.raises(CaptureError, match=r"camera\.colour: unknown key"):
        parse_rig(text.replace("camera:\n", "camera:\n  colour: red\n"))


def test_truth_matches_rig_yaml(sim_capture, sim_truth):
    cap = open_capture(sim_capture)
    p = get_preset("tiny")
    for st in cap.rig.stations:
        t = sim_truth.station(st.name)
        T_true = np.array(t.T_lidar_tls)
        T_init = cap.T_lidar_tls_init(st.name)
        assert translation_error_m(T_init, T_true) == pytest.approx(p.init_error_m, abs=1e-9)
        assert rotation_angle_deg(T_init, T_true) == pytest.approx(p.init_error_deg, abs=1e-6)
        assert np.allclose(invert(np.array(t.T_world_lidar)) @ np.array(t.T_world_tls), T_true)
        lo, hi = st.window_ns
        assert t.static_window_ns[0] < lo < hi < t.static_window_ns[1]
        assert t.frames and all(
            f.station == st.name for f in sim_truth.frames if f.stem in t.frames
        )
        # T_lidar_tls is a few metres: the tripod stands beside the vehicle
        assert 1.5 < np.linalg.norm(T_true[:2, 3]) < 4.5
    T_rig = cap.T_cam_lidar
    T_true = np.array(sim_truth.T_cam_lidar)
    assert 0 < rotation_angle_deg(T_rig, T_true) < 0.5 and translation_error_m(T_rig, T_true) < 0.02
    assert cap.rig.camera.time_offset_ns == sim_truth.camera_time_offset_ns != 0
    for f in sim_truth.frames:
        assert f.timestamp_ns - f.lidar_time_ns == sim_truth.camera_time_offset_ns


def test_gnss_log_matches_the_timestamps(sim_capture, sim_truth):
    lines = (sim_capture / "gnss" / "nmea.log").read_text().splitlines()
    fixes = [parse_rmc(line) for line in lines]
    assert len(fixes) >= 4 and all(f.valid for f in fixes)
    utc = [f.utc.to_ns() for f in fixes]
    first = sim_truth.frames[0].lidar_time_ns
    assert all(abs(t - first) < 10e9 for t in utc)
    assert all(b - a == 1_000_000_000 for a, b in itertools.pairwise(utc))
    lat = np.array([f.lat_deg for f in fixes])
    assert np.ptp(lat) < 0.001  # a few metres of drive


def test_same_seed_same_bytes_other_seed_other_capture(tmp_path):
    simulate(tmp_path / "a", MICRO, 7)
    simulate(tmp_path / "b", MICRO, 7)
    simulate(tmp_path / "c", MICRO, 8)
    a, b, c = (_tree_digest(tmp_path / k) for k in "abc")
    assert a == b
    for name in ("rig.yaml", "lidar/tele15.pcap", "lidar/tele15.lvx", "tls/ScanPos001.las",
                 "camera/frame_000000.png", "truth/truth.yaml"):  # fmt: skip
        assert a[name] != c[name], name


def test_refuses_a_non_empty_folder_unless_forced(tmp_path):
    out = tmp_path / "cap"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(RigError, match="not empty"):
        simulate(out, MICRO, 0)
    assert (out / "keep.txt").exists()
    simulate(out, MICRO, 0, force=True)
    assert not (out / "keep.txt").exists() and (out / "rig.yaml").exists()


def test_an_interrupted_run_leaves_nothing(tmp_path):
    def stop(stage, done, total):
        if stage == "camera" and done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        simulate(tmp_path / "cap", MICRO, 0, progress=stop)
    assert list(tmp_path.iterdir()) == []


def test_options_bayer_gps_and_formats(tmp_path):
    short = replace(MICRO, dwell_s=0.3)
    simulate(tmp_path / "cap", short, 1, formats=("lvx",), bayer="RG", time_sync="gps")
    cap = open_capture(tmp_path / "cap")
    assert cap.rig.lidar.recording == "lidar/tele15.lvx" and cap.rig.lidar.alternates == []
    assert not (tmp_path / "cap" / "lidar" / "tele15.pcap").exists()
    assert cap.rig.camera.bayer == "RG"
    raw = FrameFolder(cap.camera_frames).frame(0).path
    import cv2

    assert cv2.imread(str(raw), cv2.IMREAD_UNCHANGED).ndim == 2
    assert FrameFolder(cap.camera_frames, bayer="RG").load(0).shape[2] == 3
    with open_recording(cap.lidar_recording) as rec:
        s = summarize(rec)
    assert s["timestamp_type"] == TimestampType.GPS
    assert s["status"]["time_sync_status"] == 2 and s["status"]["pps_status"] == 1
    truth = load_truth(tmp_path / "cap")
    # GPS stamps carry microseconds: the decoded times still line up with the truth's clock
    assert abs(s["first_stamp_ns"] - truth.stations[0].static_window_ns[0]) < 1_000_000


def test_bad_arguments(tmp_path):
    with pytest.raises(RigError, match="unknown simulation preset"):
        simulate(tmp_path / "x", "huge", 0)
    with pytest.raises(RigError, match="formats"):
        simulate(tmp_path / "x", MICRO, 0, formats=("las",))
    with pytest.raises(RigError, match="time_sync"):
        simulate(tmp_path / "x", MICRO, 0, time_sync="ntp")
    with pytest.raises(RigError, match="seed"):
        simulate(tmp_path / "x", MICRO, -1)
    assert not (tmp_path / "x").exists()


def test_leftovers_of_a_killed_run_are_removed(tmp_path):
    stale = tmp_path / ".cap.tmp-999999999"  # no such process
    stale.mkdir()
    (stale / "half.pcap").write_bytes(b"x")
    simulate(tmp_path / "cap", MICRO, 0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cap"]


def test_an_output_folder_that_cannot_be_made_is_refused_up_front(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(RigError, match=r"cannot create the folder, .*file is not a folder"):
        simulate(tmp_path / "file" / "sub" / "cap", MICRO, 0)
    with pytest.raises(RigError, match="root"):
        simulate("/", MICRO, 0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_an_interrupted_run_removes_the_parent_folders_it_made(tmp_path):
    def stop(stage, done, total):
        if stage == "lidar":
            raise KeyboardInterrupt

    (tmp_path / "kept").mkdir()
    with pytest.raises(KeyboardInterrupt):
        simulate(tmp_path / "kept" / "new" / "deeper" / "cap", MICRO, 0, progress=stop)
    assert [p.name for p in tmp_path.rglob("*")] == ["kept"]


def test_gps_stamps_are_not_nudged_by_a_ptp_servo():
    from rig.livox import decode_datagrams
    from rig.sim import build_world
    from rig.sim.tele15 import LidarSetup, Tele15Model, stream

    w = build_world(MICRO, 0)
    spacing = {}
    for ts in (TimestampType.PTP, TimestampType.GPS):
        setup = LidarSetup(
            Tele15Model(), w.T_vehicle_lidar, w.traj.t0_ns, w.traj.t0_ns + 400_000_000,
            w.traj.t0_ns - 10**11, int(ts), 0, chunk_packets=1000,
        )  # fmt: skip
        rows = next(stream(setup, w.caster, w.scene, w.traj, np.random.default_rng(5))).point_rows
        n, size = rows.shape
        batch = decode_datagrams(rows.reshape(-1), np.arange(n) * size, np.full(n, size))
        spacing[ts] = np.diff(batch.packets["timestamp_ns"])
    # PTP: now and then one servo step of 1480 ns; GPS (microsecond stamps): 399 or 400 us only
    assert set(np.unique(spacing[TimestampType.PTP]).tolist()) == {
        399_360 - 1480, 399_360, 399_360 + 1480,
    }  # fmt: skip
    assert set(np.unique(spacing[TimestampType.GPS]).tolist()) <= {399_000, 400_000}
