"""Tests of dataset.kitti on a small KITTI raw tree built here: calibration parsing, the Velodyne
projection against an independent per-point reference, the layout, split files and the paper's
four resampling modes."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from dataset import kitti as kt
from dataset.kitti import KittiError

DATE = "2011_09_26"
DRIVE = "2011_09_26_drive_0001_sync"
WIDTH, HEIGHT = 160, 48
F, CX, CY = 100.0, 79.5, 23.5

# Real-format calibration values (numbers in KITTI's style; the camera shrunk to 160 x 48).
R_VELO = np.array([[7.533745e-03, -9.999714e-01, -6.166020e-04],
                   [1.480249e-02, 7.280733e-04, -9.998902e-01],
                   [9.998621e-01, 7.523790e-03, 1.480755e-02]])  # fmt: skip
T_VELO = np.array([-4.069766e-03, -7.631618e-02, -2.717806e-01])
R_RECT = np.array([[9.999239e-01, 9.837760e-03, -7.445048e-03],
                   [-9.869795e-03, 9.999421e-01, -4.278459e-03],
                   [7.402527e-03, 4.351614e-03, 9.999631e-01]])  # fmt: skip


def P_rect(cam: str) -> np.ndarray:
    tx = {"00": 0.0, "01": -0.54 * F, "02": 0.06 * F, "03": -0.47 * F}[cam]
    return np.array([[F, 0, CX, tx], [0, F, CY, 0.0], [0, 0, 1, 0.0027]])


def _fmt(values) -> str:
    return " ".join(f"{v:.6e}" for v in np.ravel(values))


def write_calibration(date_dir) -> None:
    date_dir.mkdir(parents=True, exist_ok=True)
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for cam in ("00", "01", "02", "03"):
        lines += [
            f"S_{cam}: 1.392000e+03 5.120000e+02",
            f"K_{cam}: {_fmt([[F, 0, CX], [0, F, CY], [0, 0, 1]])}",
            f"D_{cam}: -3.728755e-01 2.037299e-01 2.219027e-03 1.383707e-03 -7.233722e-02",
            f"R_{cam}: {_fmt(np.eye(3))}",
            f"T_{cam}: 2.573699e-16 -1.059758e-16 1.614870e-16",
            f"S_rect_{cam}: {WIDTH:.6e} {HEIGHT:.6e}",
            f"R_rect_{cam}: {_fmt(R_RECT if cam == '00' else np.eye(3))}",
            f"P_rect_{cam}: {_fmt(P_rect(cam))}",
        ]
    (date_dir / "calib_cam_to_cam.txt").write_text("\n".join(lines) + "\n")
    (date_dir / "calib_velo_to_cam.txt").write_text(
        "calib_time: 15-Mar-2012 11:37:16\n"
        f"R: {_fmt(R_VELO)}\nT: {_fmt(T_VELO)}\n"
        "delta_f: 0.000000e+00 0.000000e+00\ndelta_c: 0.000000e+00 0.000000e+00\n"
    )


def velodyne_scan(seed: int, n: int = 4000) -> np.ndarray:
    """(n, 4) float32 points all around the car (x forward), some behind it, reflectance."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(-math.pi, math.pi, n)
    el = rng.uniform(-0.3, 0.1, n)
    r = rng.uniform(3.0, 90.0, n)
    xyz = np.column_stack(
        [r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)]
    )
    return np.column_stack([xyz, rng.uniform(0, 1, n)]).astype(np.float32)


def make_kitti_tree(root, n_frames: int = 6, gt_frames=(1, 2, 3), seed: int = 0, cams=("02",)):
    """A raw tree: one date, one drive, `n_frames` frames with images and Velodyne scans, the
    improved ground truth (here: a dense synthetic map) for `gt_frames`, and an Eigen-style
    split file for test and for train. Returns (root, split files)."""
    write_calibration(root / DATE)
    drive = root / DATE / DRIVE
    rng = np.random.default_rng(seed)
    for cam in cams:
        (drive / f"image_{cam}" / "data").mkdir(parents=True, exist_ok=True)
    (drive / "velodyne_points" / "data").mkdir(parents=True, exist_ok=True)
    gt_dir = drive / "proj_depth" / "groundtruth" / "image_02"
    gt_dir.mkdir(parents=True, exist_ok=True)
    for i in range(n_frames):
        stem = f"{i:010d}"
        for cam in cams:
            img = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
            cv2.imwrite(str(drive / f"image_{cam}" / "data" / f"{stem}.png"), img)
        velodyne_scan(seed * 1000 + i).tofile(drive / "velodyne_points" / "data" / f"{stem}.bin")
        if i in gt_frames:
            gt = rng.uniform(2.0, 80.0, (HEIGHT, WIDTH))
            gt[rng.random((HEIGHT, WIDTH)) < 0.6] = 0
            cv2.imwrite(str(gt_dir / f"{stem}.png"), np.round(gt * 256).astype(np.uint16))
    test = root / "test_files.txt"
    test.write_text(f"{DATE}/{DRIVE} 2 l\n{DATE}/{DRIVE} 0000000004 l\n")
    train = root / "train_files.txt"
    train.write_text("".join(f"{DATE}/{DRIVE} {i} l\n" for i in (0, 1, 3, 5)))
    return root, {"train": train, "test": test}


def reference_projection(points: np.ndarray) -> np.ndarray:
    """The devkit projection computed point by point from the numbers written to the files."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_VELO, T_VELO
    R4 = np.eye(4)
    R4[:3, :3] = R_RECT
    P = P_rect("02") @ R4 @ T
    depth = np.zeros((HEIGHT, WIDTH), np.float32)
    for x, y, z, _ in points.astype(np.float64):
        if x < 0:
            continue
        u, v, w = P @ np.array([x, y, z, 1.0])
        if w <= 0:
            continue
        col, row = round(u / w) - 1, round(v / w) - 1
        if 0 <= col < WIDTH and 0 <= row < HEIGHT and (depth[row, col] == 0 or w < depth[row, col]):
            depth[row, col] = np.float32(w)
    return depth


def test_calibration_parsing(tmp_path):
    write_calibration(tmp_path / DATE)
    calib = kt.KittiCalibration.from_folder(tmp_path / DATE)
    np.testing.assert_allclose(calib.P_rect["02"], P_rect("02"), rtol=1e-6)
    np.testing.assert_allclose(calib.R_rect_00, R_RECT, rtol=1e-6)
    np.testing.assert_allclose(calib.T_cam0_velo[:3, :3], R_VELO, rtol=1e-6)
    np.testing.assert_allclose(calib.T_cam0_velo[:3, 3], T_VELO, rtol=1e-6)
    assert calib.image_size["02"] == (WIDTH, HEIGHT)
    np.testing.assert_allclose(calib.K("02"), P_rect("02")[:, :3], rtol=1e-6)
    raw = kt.read_calib_file(tmp_path / DATE / "calib_cam_to_cam.txt")
    assert "calib_time" not in raw and raw["corner_dist"][0] == pytest.approx(0.0995)


def test_calibration_failures(tmp_path):
    write_calibration(tmp_path / DATE)
    path = tmp_path / DATE / "calib_velo_to_cam.txt"
    path.write_text(path.read_text().replace(f"T: {_fmt(T_VELO)}", "T: 1 2"))
    with pytest.raises(KittiError, match="T has 2 values, expected 3"):
        kt.KittiCalibration.from_folder(tmp_path / DATE)
    path.write_text("no colon here\n")
    with pytest.raises(KittiError, match="line 1: expected 'key: values'"):
        kt.read_calib_file(path)
    with pytest.raises(KittiError, match="no such calibration file"):
        kt.KittiCalibration.from_folder(tmp_path / "nowhere")


def test_velodyne_projection_matches_an_independent_reference(tmp_path):
    write_calibration(tmp_path / DATE)
    calib = kt.KittiCalibration.from_folder(tmp_path / DATE)
    pts = velodyne_scan(3)
    pts.tofile(tmp_path / "scan.bin")
    scan = kt.read_velodyne(tmp_path / "scan.bin")
    np.testing.assert_array_equal(scan, pts)
    got = kt.project_velodyne(scan, calib.projection("02"), WIDTH, HEIGHT)
    want = reference_projection(pts)
    assert (want > 0).sum() > 100  # a meaningful number of points land in the image
    assert (got > 0).sum() == (want > 0).sum()
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_read_velodyne_refuses_truncated_files(tmp_path):
    (tmp_path / "bad.bin").write_bytes(b"\x00" * 18)
    with pytest.raises(KittiError, match="18 bytes is not a whole number of 16-byte points"):
        kt.read_velodyne(tmp_path / "bad.bin")


def test_layout_and_split_files(tmp_path):
    root, splits = make_kitti_tree(tmp_path)
    assert kt.find_drives(root) == [(DATE, DRIVE)]
    frames = kt.drive_frames(root, DATE, DRIVE)
    assert [f.frame for f in frames] == [f"{i:010d}" for i in range(6)]
    assert frames[0].prev_image is None and frames[0].next_image == frames[1].image
    assert frames[-1].next_image is None
    assert [f.groundtruth is not None for f in frames] == [False, True, True, True, False, False]
    assert all(f.velodyne is not None for f in frames)
    assert frames[2].date_dir == root / DATE
    assert frames[2].drive_dir == root / DATE / DRIVE
    pairs = kt.frames_by_split(root, splits)
    assert [(s, f.frame) for s, f in pairs] == [
        ("train", "0000000000"), ("train", "0000000001"), ("train", "0000000003"),
        ("train", "0000000005"), ("test", "0000000002"), ("test", "0000000004"),
    ]  # fmt: skip
    assert len(kt.frames_by_split(root)) == 6  # no split files: every frame, as train
    bad = tmp_path / "bad.txt"
    bad.write_text(f"{DATE}/{DRIVE} 99 l\n")
    with pytest.raises(KittiError, match="has no frame 99"):
        kt.frames_by_split(root, {"test": bad})
    bad.write_text("just-a-word\n")
    with pytest.raises(KittiError, match="line 1: expected"):
        kt.read_split_file(bad)
    assert kt.read_split_file(splits["test"]) == [(DATE, DRIVE, 2, "02"), (DATE, DRIVE, 4, "02")]


def test_crop_size_follows_the_tele15_fov():
    K = np.array([[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])  # KITTI 09_26
    w, h = kt.crop_size(K, 1242, 375)
    assert w == round(2 * 721.5377 * math.tan(math.radians(7.25)))  # 184 px of 1242
    assert h == round(2 * 721.5377 * math.tan(math.radians(8.1)))  # 205 px of 375
    # The ratio to the image is the ratio of the tangents of the half fields of view.
    hfov_cam = 2 * math.atan(1242 / (2 * 721.5377))
    assert w / 1242 == pytest.approx(
        math.tan(math.radians(7.25)) / math.tan(hfov_cam / 2), abs=1e-3
    )
    assert kt.crop_size(K, 1242, 375, (120.0, 100.0)) == (1242, 375)  # clipped to the image


def test_the_four_resampling_windows():
    W, H, size = 1242, 375, (184, 205)
    assert kt.crop_window("center", W, H, size) == (529, 85, 713, 290)
    assert kt.crop_window("sparse", W, H, size) == (529, 85, 713, 290)
    assert kt.crop_window("bottom", W, H, size) == (529, 170, 713, 375)
    boxes = {kt.crop_window("random", W, H, size, rng=kt.sample_rng(0, f"s{i}")) for i in range(50)}
    assert len(boxes) > 40  # it does move
    for x0, y0, x1, y1 in boxes:
        assert (x1 - x0, y1 - y0) == size
        # within half the free margin of the centre on each axis (random_shift = 0.5)
        assert abs(x0 - 529) <= 0.5 * 529 + 1 and abs(y0 - 85) <= 0.5 * 85 + 1
    again = kt.crop_window("random", W, H, size, rng=kt.sample_rng(0, "s3"))
    assert again == kt.crop_window("random", W, H, size, rng=kt.sample_rng(0, "s3"))
    edge = kt.crop_window("random", W, H, size, rng=kt.sample_rng(1, "x"), random_shift=1.0)
    assert edge[0] >= 0 and edge[2] <= W and edge[1] >= 0 and edge[3] <= H
    with pytest.raises(KittiError, match="unknown resampling mode"):
        kt.crop_window("left", W, H, size)
    with pytest.raises(KittiError, match="needs an rng"):
        kt.crop_window("random", W, H, size)


def test_resample_keeps_the_window_and_the_sparse_grid():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 80, (40, 60)).astype(np.float32)
    window = (10, 5, 30, 25)
    center = kt.resample(gt, "center", window)
    assert np.array_equal(center[5:25, 10:30], gt[5:25, 10:30])
    center[5:25, 10:30] = 0
    assert not center.any()
    sparse = kt.resample(gt, "sparse", window, stride=4)
    rows, cols = np.nonzero(sparse)
    assert set(rows) == set(range(5, 25, 4)) and set(cols) == set(range(10, 30, 4))
    np.testing.assert_array_equal(sparse[rows, cols], gt[rows, cols])
    assert (sparse > 0).sum() == 5 * 5
    with pytest.raises(KittiError, match="stride"):
        kt.resample(gt, "sparse", window, stride=0)


# --- OXTS travel -------------------------------------------------------------------------------

T0_NS = 1_317_042_145_000_000_000  # 2011-09-26 13:02:25 read as UTC


def _stamp(ns: int) -> str:
    """ns since the epoch -> KITTI's 'YYYY-MM-DD HH:MM:SS.fffffffff'."""
    return str(np.datetime64(int(ns), "ns")).replace("T", " ")


def write_oxts(drive, times_ns, velocities, cam="02", cam_times_ns=None) -> None:
    """oxts/data/<k>.txt packets (30 numbers each; the velocity (vf, vl, vu) in fields 8-10, the
    rest plausible filler) with oxts/timestamps.txt, and image_<cam>/timestamps.txt
    (default: the packets' times, as in KITTI's synced release)."""
    (drive / "oxts" / "data").mkdir(parents=True, exist_ok=True)
    for k, vel in enumerate(velocities):
        row = [49.01, 8.43, 116.4, 0.03, -0.01, 1.2, 3.0, 4.0, *vel] + [0.01] * 19
        (drive / "oxts" / "data" / f"{k:010d}.txt").write_text(" ".join(f"{v:.6f}" for v in row))
    (drive / "oxts" / "timestamps.txt").write_text("".join(f"{_stamp(t)}\n" for t in times_ns))
    cam_times = times_ns if cam_times_ns is None else cam_times_ns
    (drive / f"image_{cam}").mkdir(parents=True, exist_ok=True)
    (drive / f"image_{cam}" / "timestamps.txt").write_text(
        "".join(f"{_stamp(t)}\n" for t in cam_times)
    )


def test_read_timestamps_keeps_nanoseconds_and_refuses_garbage(tmp_path):
    p = tmp_path / "timestamps.txt"
    p.write_text("2011-09-26 13:02:25.964389445\n2011-09-26 13:02:26.074389445\n\n")
    t = kt.read_timestamps(p)
    assert t.dtype == np.int64 and t[1] - t[0] == 110_000_000
    assert t[0] == T0_NS + 964_389_445
    p.write_text("2011-09-26 13:02:25.9\nnot a time\n")
    with pytest.raises(KittiError, match="expected 'YYYY-MM-DD"):
        kt.read_timestamps(p)
    with pytest.raises(KittiError, match="no such timestamps file"):
        kt.read_timestamps(tmp_path / "missing.txt")


def test_read_oxts_speed_is_the_velocity_norm_and_refuses_bad_packets(tmp_path):
    drive = tmp_path / "d"
    write_oxts(drive, [T0_NS], [(3.0, 0.4, -1.2)])
    p = drive / "oxts" / "data" / "0000000000.txt"
    assert kt.read_oxts_speed(p) == pytest.approx(math.sqrt(9 + 0.16 + 1.44))
    text = p.read_text()
    p.write_text(text.rsplit(" ", 1)[0])  # 29 numbers
    with pytest.raises(KittiError, match="expected 30 numbers, found 29"):
        kt.read_oxts_speed(p)
    fields = text.split()
    p.write_text(" ".join([*fields[:3], "x", *fields[4:]]))
    with pytest.raises(KittiError, match=r"expected 30 numbers, found '49\.01"):
        kt.read_oxts_speed(p)
    p.write_text(" ".join([*fields[:8], "nan", *fields[9:]]))  # vf
    with pytest.raises(KittiError, match="not finite"):
        kt.read_oxts_speed(p)
    with pytest.raises(KittiError, match="no such OXTS packet"):
        kt.read_oxts_speed(drive / "oxts" / "data" / "0000000009.txt")


def test_drive_travel_integrates_the_speed_between_camera_frames(tmp_path):
    root, _ = make_kitti_tree(tmp_path, n_frames=6)
    drive = root / DATE / DRIVE
    assert kt.drive_travel(drive) == {}  # no oxts folder: unknown, not an error
    # Synced release: one packet a frame, 0.1 s apart; speed ramps 10 -> 15 m/s (a = 10 m/s^2),
    # all forward except a sideways and vertical part in packet 2.
    times = [T0_NS + k * 100_000_000 for k in range(6)]
    vel = [(10.0 + k, 0.0, 0.0) for k in range(6)]
    vel[2] = (12.0 * 0.6, 12.0 * 0.8, 0.0)  # the same 12 m/s, not all forward
    write_oxts(drive, times, vel)
    travel = kt.drive_travel(drive)
    assert list(travel) == [f"{i:010d}" for i in range(6)]
    # Linear speed between packets: each step is the trapezoid 0.1 * (v_k + v_k+1) / 2.
    steps = [0.1 * (10.0 + k + 10.0 + k + 1) / 2 for k in range(5)]
    assert math.isnan(travel["0000000000"][0]) and math.isnan(travel["0000000005"][1])
    for i in range(1, 6):
        assert travel[f"{i:010d}"][0] == pytest.approx(steps[i - 1])
    for i in range(5):
        assert travel[f"{i:010d}"][1] == pytest.approx(steps[i])
    # The camera timed 50 ms after the packets: the last frame lies beyond the last packet.
    write_oxts(drive, times, vel, cam_times_ns=[t + 50_000_000 for t in times])
    late = kt.drive_travel(drive)
    assert late["0000000001"][0] == pytest.approx(0.1 * 11.0)  # 10.5 -> 11.5 m/s
    assert math.isnan(late["0000000004"][1]) and math.isnan(late["0000000005"][0])
    # A camera frame with no timestamp line is unknown on both of its sides.
    write_oxts(drive, times, vel, cam_times_ns=times[:4])
    short = kt.drive_travel(drive)
    assert math.isnan(short["0000000003"][1]) and math.isnan(short["0000000004"][0])
    assert short["0000000003"][0] == pytest.approx(steps[2])
    (drive / "image_02" / "timestamps.txt").unlink()
    assert kt.drive_travel(drive) == {}


def test_drive_travel_reads_the_unsynced_100_hz_packets(tmp_path):
    root, _ = make_kitti_tree(tmp_path, n_frames=3)
    drive = root / DATE / DRIVE
    # 100 Hz packets at a constant 8 m/s; the camera's 10 Hz frames fall between packets.
    times = [T0_NS + k * 10_000_000 for k in range(31)]
    cam = [T0_NS + 3_000_000 + k * 100_000_000 for k in range(3)]
    write_oxts(drive, times, [(8.0, 0.0, 0.0)] * 31, cam_times_ns=cam)
    travel = kt.drive_travel(drive)
    assert travel["0000000001"] == pytest.approx((0.8, 0.8))
    # A gap of more than 3 s between packets is not bridged.
    times[20:] = [t + 4_000_000_000 for t in times[20:]]
    write_oxts(drive, times, [(8.0, 0.0, 0.0)] * 31, cam_times_ns=cam)
    gap = kt.drive_travel(drive)
    assert gap["0000000001"][0] == pytest.approx(0.8) and math.isnan(gap["0000000001"][1])
    (drive / "oxts" / "data" / "0000000005.txt").write_text("1 2 3")
    with pytest.raises(KittiError, match=r"0000000005\.txt: expected 30 numbers, found 3"):
        kt.drive_travel(drive)
