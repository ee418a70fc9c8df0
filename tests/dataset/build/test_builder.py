"""The build: KITTI import, idempotent reruns and counted failures, one and two processes
alike, kill and resume, Ray, and a build from a simulated capture scored against its truth."""

from __future__ import annotations

import contextlib
import itertools
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from dataset import store
from dataset.build import KittiConfig, build_dataset, plan_kitti
from dataset.kitti import MODES, KittiError, crop_size, read_velodyne
from rig.capture import CaptureError
from tests.dataset.build.helpers import (
    build_cfg,
    grandchildren,
    kill_when_manifest_has,
    tree_hashes,
    truth_calibration,
    wait_until_gone,
)
from tests.dataset.test_kitti import (
    DATE,
    DRIVE,
    HEIGHT,
    WIDTH,
    P_rect,
    make_kitti_tree,
    reference_projection,
    write_oxts,
)

ROOT = Path(__file__).resolve().parents[3]


def test_kitti_build_counts_modes_and_ground_truth(tmp_path):
    root, splits = make_kitti_tree(tmp_path / "kitti")
    cfg = build_cfg(
        kitti=KittiConfig(modes=MODES, split_files={k: str(v) for k, v in splits.items()})
    )
    s = build_dataset(tmp_path / "ds", kitti=root, cfg=cfg)
    assert (s.planned, s.built, s.failed, s.skipped) == (24, 24, 0, 0)
    assert s.splits == {"train": 16, "val": 0, "test": 8}
    reader = store.DatasetReader(tmp_path / "ds")
    assert sorted({r.resampling for r in reader.records}) == sorted(MODES)
    by_id = {r.id: r for r in reader.records}
    size = crop_size(P_rect("02")[:, :3], WIDTH, HEIGHT)
    for r in reader.records:
        s_ = reader.sample(reader.index_of(r.id))
        frame = int(r.source.frame)
        assert r.quality["gt_kind"] == ("improved" if frame in (1, 2, 3) else "velodyne")
        x0, y0, x1, y1 = (int(v) for v in r.quality["window"].split(","))
        assert (x1 - x0, y1 - y0) == size
        inside = np.zeros_like(s_.gt, dtype=bool)
        inside[y0:y1, x0:x1] = True
        assert not s_.partial_depth[~inside].any()  # nothing outside the window
        kept = s_.partial_depth > 0
        np.testing.assert_array_equal(s_.partial_depth[kept], s_.gt[kept])  # resampled, not made up
        if r.resampling in ("center", "random", "bottom"):
            np.testing.assert_array_equal(s_.partial_depth[inside], s_.gt[inside])
        if r.resampling == "bottom":
            assert y1 == HEIGHT
        np.testing.assert_allclose(s_.K, P_rect("02")[:, :3], rtol=1e-6)
        assert (s_.prev_image is None) == (frame == 0)
    # Frames without improved ground truth carry the projected Velodyne scan, as computed
    # independently point by point.
    r0 = by_id[f"{DRIVE}_0000000000_02_center"]
    velo = read_velodyne(root / DATE / DRIVE / "velodyne_points" / "data" / "0000000000.bin")
    gt0 = store.read_depth(tmp_path / "ds" / r0.gt)
    want = reference_projection(velo)
    assert (gt0 > 0).sum() == (want > 0).sum() == r0.quality["gt_pixels"]
    np.testing.assert_allclose(gt0, want, rtol=1e-6)
    assert store.read_split(tmp_path / "ds", "test")[0].startswith(f"{DRIVE}_0000000002_02")
    assert (tmp_path / "ds" / "card.md").is_file()


def test_kitti_build_records_the_oxts_travel(tmp_path):
    cfg = build_cfg(kitti=KittiConfig(modes=("center",)))
    root, _ = make_kitti_tree(tmp_path / "kitti", n_frames=4)
    s = build_dataset(tmp_path / "blind", kitti=root, cfg=cfg)
    assert all(r.travel_m is None for r in store.DatasetReader(tmp_path / "blind").records)
    assert any("1 of 1 drive cameras have no OXTS" in n for n in s.notes)
    drive = root / DATE / DRIVE
    t0 = 1_317_042_145_000_000_000
    write_oxts(drive, [t0 + k * 100_000_000 for k in range(4)], [(10.0, 0.0, 0.0)] * 4)
    s = build_dataset(tmp_path / "ds", kitti=root, cfg=cfg)
    assert not s.notes
    travel = {r.source.frame: r.travel_m for r in store.DatasetReader(tmp_path / "ds").records}
    assert travel == {
        "0000000000": (None, pytest.approx(1.0)),
        "0000000001": (pytest.approx(1.0), pytest.approx(1.0)),
        "0000000002": (pytest.approx(1.0), pytest.approx(1.0)),
        "0000000003": (pytest.approx(1.0), None),
    }
    # A corrupt packet costs the drive its distances, not the build.
    (drive / "oxts" / "data" / "0000000002.txt").write_text("garbage")
    s = build_dataset(tmp_path / "bad", kitti=root, cfg=cfg)
    assert s.built == 4 and any("0000000002.txt: expected 30 numbers" in n for n in s.notes)
    assert all(r.travel_m is None for r in store.DatasetReader(tmp_path / "bad").records)


def test_rerun_is_idempotent_and_bad_inputs_are_counted(tmp_path):
    root, _ = make_kitti_tree(tmp_path / "kitti")
    # A frame with no improved ground truth and a truncated Velodyne scan cannot be built.
    bad = root / DATE / DRIVE / "velodyne_points" / "data" / "0000000004.bin"
    bad.write_bytes(bad.read_bytes()[:-5])
    ds = tmp_path / "ds"
    s1 = build_dataset(ds, kitti=root, cfg=build_cfg())
    assert (s1.planned, s1.built, s1.failed) == (24, 20, 4)
    assert all("16-byte points" in err for _, err in s1.failures)
    assert {sid.split("_02_")[0][-10:] for sid, _ in s1.failures} == {"0000000004"}
    first = tree_hashes(ds)
    s2 = build_dataset(ds, kitti=root, cfg=build_cfg())
    assert (s2.built, s2.skipped, s2.failed) == (0, 20, 4)
    assert tree_hashes(ds) == first  # nothing rewritten differently


def test_a_neighbour_that_cannot_be_written_fails_its_samples_and_a_rerun_mends_them(tmp_path):
    """A write that fails (a full disk; here a folder in the way) is the sample's failure, not
    a neighbour read as unreadable: the rerun builds what a clean build would, byte for byte."""
    root, _ = make_kitti_tree(tmp_path / "kitti", n_frames=4)
    build_dataset(tmp_path / "clean", kitti=root, cfg=build_cfg())
    ds = store.init_dataset(tmp_path / "ds")
    blocked = ds / "images" / "kitti" / DRIVE / "image_02" / "0000000001.png"
    blocked.mkdir(parents=True)
    s = build_dataset(ds, kitti=root, cfg=build_cfg())
    # frame 1 in each of the four modes, and frames 0 and 2, its neighbours
    assert (s.built, s.failed) == (4, 12)
    assert all("OutputError: cannot write" in err for _, err in s.failures)
    assert all(r.quality["neighbours_dropped"] == 0 for r in store.read_manifest(ds))
    blocked.rmdir()
    s = build_dataset(ds, kitti=root, cfg=build_cfg())
    assert (s.built, s.skipped, s.failed) == (12, 4, 0)
    assert tree_hashes(ds) == tree_hashes(tmp_path / "clean")


def test_a_refused_build_writes_nothing(tmp_path):
    (tmp_path / "cap").mkdir()
    with pytest.raises(CaptureError, match="no such file"):
        build_dataset(tmp_path / "ds", captures=[tmp_path / "cap"], cfg=build_cfg())
    (tmp_path / "empty").mkdir()
    with pytest.raises(KittiError):
        build_dataset(tmp_path / "empty", kitti=tmp_path / "cap", cfg=build_cfg())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cap", "empty"]
    assert list((tmp_path / "empty").iterdir()) == []


def test_one_empty_camera_frame_is_one_failed_sample(tiny_capture, tmp_path):
    cap = tmp_path / "cap"
    cap.mkdir()
    shutil.copy(tiny_capture / "rig.yaml", cap)
    shutil.copytree(tiny_capture / "camera", cap / "camera")
    for name in ("lidar", "tls", "gnss"):
        (cap / name).symlink_to(tiny_capture / name)
    (cap / "camera" / "frame_000010.png").write_bytes(b"")  # a camera driver's failed write
    s = build_dataset(tmp_path / "ds", captures=[cap], cfg=build_cfg())
    assert s.failures == (
        ("cap_frame_000010", f"CameraError: {cap}/camera/frame_000010.png: an empty file, not an image"),
    )  # fmt: skip
    assert s.built == s.planned - 1
    by_id = {r.id: r for r in store.read_manifest(tmp_path / "ds")}
    assert by_id["cap_frame_000009"].next_image is None
    assert by_id["cap_frame_000011"].quality["neighbours_dropped"] == 1


def test_two_processes_build_the_same_dataset(tmp_path):
    root, _ = make_kitti_tree(tmp_path / "kitti", n_frames=4)
    build_dataset(tmp_path / "one", kitti=root, cfg=build_cfg(workers=1))
    s = build_dataset(tmp_path / "two", kitti=root, cfg=build_cfg(workers=2))
    assert s.built == 16
    assert tree_hashes(tmp_path / "one") == tree_hashes(tmp_path / "two")


def test_kill_and_resume_gives_the_same_dataset_as_a_clean_build(tmp_path):
    root, _ = make_kitti_tree(tmp_path / "kitti", n_frames=30)
    total = plan_kitti(root, build_cfg(fsync=True)).total
    clean = tmp_path / "clean"
    build_dataset(clean, kitti=root, cfg=build_cfg(fsync=True))
    killed = tmp_path / "killed"
    code = (
        "import sys; from dataset.build import BuildConfig, KittiConfig, build_dataset;"
        "from dataset.kitti import MODES;"
        "build_dataset(sys.argv[1], kitti=sys.argv[2], cfg=BuildConfig(kitti=KittiConfig(modes=MODES)))"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(killed), str(root)], cwd=ROOT)
    manifest = killed / store.MANIFEST_FILE
    kill_when_manifest_has(proc, manifest, total // 4, timeout_s=300)
    partial_lines = manifest.read_bytes().count(b"\n")
    assert total // 4 <= partial_lines < total, "the build was not killed midway"
    # Whatever the kill left: every complete manifest line's files exist.
    recs = store.read_manifest(killed)
    assert store.complete_records(killed, recs) == recs
    s = build_dataset(killed, kitti=root, cfg=build_cfg(fsync=True))
    assert s.skipped == len(recs) and s.built == total - len(recs) and s.failed == 0
    assert (killed / store.MANIFEST_FILE).read_bytes() == (clean / store.MANIFEST_FILE).read_bytes()
    assert tree_hashes(killed) == tree_hashes(clean)


def test_a_worker_killed_midway_fails_its_samples_and_the_build_goes_on(tmp_path):
    """As the OOM killer would: the samples in flight in the pool fail (a rerun builds them),
    the build finishes on a new pool."""
    root, _ = make_kitti_tree(tmp_path / "kitti", n_frames=30)
    build_dataset(tmp_path / "clean", kitti=root, cfg=build_cfg())
    ds = tmp_path / "ds"
    killed: list[int] = []

    def kill_a_worker() -> None:
        manifest = ds / store.MANIFEST_FILE
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not killed:
            workers = grandchildren(os.getpid())
            if workers and manifest.is_file() and manifest.read_bytes().count(b"\n") >= 5:
                os.kill(workers[0], signal.SIGKILL)
                killed.append(workers[0])
            time.sleep(0.005)

    killer = threading.Thread(target=kill_a_worker)
    killer.start()
    s = build_dataset(ds, kitti=root, cfg=build_cfg(workers=2))
    killer.join()
    assert killed, "no worker was killed"
    assert 0 < s.failed < s.planned and s.built + s.failed == s.planned
    assert all("worker process died" in err for _, err in s.failures)
    s = build_dataset(ds, kitti=root, cfg=build_cfg(workers=2))
    assert s.failed == 0 and s.built > 0
    assert tree_hashes(ds) == tree_hashes(tmp_path / "clean")


@pytest.mark.slow
def test_ray_executor_runs_the_same_tasks(tmp_path):
    pytest.importorskip("ray", reason="ray is not installed")
    root, _ = make_kitti_tree(tmp_path / "kitti", n_frames=3)
    build_dataset(tmp_path / "local", kitti=root, cfg=build_cfg(kitti=KittiConfig()))
    s = build_dataset(
        tmp_path / "ray", kitti=root, cfg=build_cfg(kitti=KittiConfig(), workers=2, executor="ray")
    )
    assert s.built == 3 and s.failed == 0
    assert tree_hashes(tmp_path / "local") == tree_hashes(tmp_path / "ray")


@pytest.mark.slow
def test_simulated_capture_builds_train_and_test_samples(tiny_capture, tmp_path):
    from dataset.render import score_ground_truth

    calib, truth = truth_calibration(tiny_capture)
    ds = tmp_path / "ds"
    s = build_dataset(ds, captures=[str(tiny_capture)], cfg=build_cfg(kitti=KittiConfig(), undistort=False),
                      calibrations={str(tiny_capture): calib})  # fmt: skip
    station_frames = {f for st in truth.stations for f in st.frames}
    n_frames = len(list((tiny_capture / "camera").glob("*.png")))
    assert s.failed == 0
    assert s.splits["test"] == len(station_frames)
    assert s.splits["train"] + s.splits["test"] <= n_frames  # frames of the stations' windows
    reader = store.DatasetReader(ds)
    train = [r for r in reader.records if r.split == "train"]
    assert all(r.gt is None and r.quality["lidar_ok"] for r in train)
    assert {r.source.frame for r in train}.isdisjoint(station_frames)
    sample = reader.sample(reader.index_of(train[len(train) // 2].id))
    assert sample.prev_image is not None and sample.next_image is not None
    # The metres driven to each neighbour (the GNSS log's speed over ground) against the
    # simulator's true path between the two frames' times.
    traj = np.genfromtxt(tiny_capture / "truth" / "trajectory.csv", delimiter=",", skip_header=1)
    from rig.capture import load_rig

    offset = load_rig(tiny_capture / "rig.yaml").camera.time_offset_ns  # camera -> LiDAR clock
    stamps = {
        row.split(",")[0].removesuffix(".png"): int(row.split(",")[1]) - offset
        for row in (tiny_capture / "camera" / "timestamps.csv").read_text().splitlines()[1:]
    }

    def path_m(a: str, b: str) -> float:
        t = np.linspace(stamps[a], stamps[b], 11)
        xyz = np.stack([np.interp(t, traj[:, 0], traj[:, k]) for k in (1, 2, 3)], axis=1)
        return float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum())

    got, want = [], []
    for r in train:
        for side, rel in zip(r.travel_m or (None, None), (r.prev_image, r.next_image)):
            if side is not None:
                got.append(side)
                want.append(path_m(r.source.frame, Path(rel).stem))
    assert len(got) > 0.8 * 2 * len(train)  # the ends of the drive lie outside the 1 Hz fixes
    # Speed is linear between the 1 Hz fixes, and this drive is mostly the simulator's 2 m/s^2
    # ramps: over a frame's 0.1 s that is off by up to 5 cm (1 cm typically).
    err = np.abs(np.array(got) - np.array(want))
    assert np.median(err) < 0.015 and err.max() < 0.06, (np.median(err), err.max())
    assert max(want) > 0.2  # the vehicle drives
    assert (sample.partial_depth > 0).mean() > 0.02  # the Tele-15 window in a 41 x 31 deg frame
    gts, truths, partial_err = [], [], []
    for r in (r for r in reader.records if r.split == "test"):
        truth_depth = np.load(tiny_capture / "truth" / "depth" / f"{r.source.frame}.npy")
        gts.append(store.read_depth(ds / r.gt))
        truths.append(truth_depth)
        part = store.read_depth(ds / r.partial_depth)
        both = (part > 0) & (truth_depth > 0)
        partial_err.append(np.abs(part[both] - truth_depth[both]) / truth_depth[both])
    # The Tele-15 points land where the camera sees them (the vehicle stands still here); a
    # point's depth differs from its pixel centre's by up to half a pixel of the depth gradient
    # (2 % per pixel on the road at this resolution).
    partial_err = np.concatenate(partial_err)
    assert np.median(partial_err) < 0.02 and np.mean(partial_err < 0.05) > 0.9
    score = score_ground_truth(np.concatenate(gts), np.concatenate(truths))
    rel = np.abs(np.concatenate(gts) - np.concatenate(truths)) / np.maximum(
        np.concatenate(truths), 1e-6
    )
    valid = np.concatenate(gts) > 0
    # The tiny preset's scanner steps 0.4 degrees (about two camera pixels) and cars drive
    # through its scan: where the ground truth is given it is right for the vast majority of
    # pixels (median error), leaks stay at a few per cent at this resolution, and coverage is
    # far below the 70 % target (bench/bench_build.py prints the figures of larger presets).
    assert np.median(rel[valid]) < 0.001, score
    assert score.mean_rel_error < 0.01, score
    assert score.leak_fraction < 0.03, score
    assert score.coverage > 0.3, score
    # The steps of one sample's ground truth (what bench/bench_build.py scores) end in the very
    # map the build stored, each step only removing depths.
    from dataset.build import ground_truth_stages, plan_capture

    cfg = build_cfg(kitti=KittiConfig(), undistort=False)
    task = next(t for t in plan_capture(tiny_capture, cfg, calib).tasks() if t.station)
    stages = ground_truth_stages(task, cfg)
    record = next(r for r in reader.records if r.id == task.sample_id)
    np.testing.assert_array_equal(stages["motion"], store.read_depth(ds / record.gt))
    np.testing.assert_array_equal(stages["partial"], store.read_depth(ds / record.partial_depth))
    steps = [stages[k] for k in ("rendered", "seen_through", "dynamic", "motion")]
    for before, after in itertools.pairwise(steps):
        assert np.all((after == before) | (after == 0))
    assert record.quality["tls_point_times"] is True  # LAS gps_time read: the point times
    assert record.quality["gt_moved_pixels"] >= 0


def test_station_frames_built_by_two_workers_match_one_and_leave_no_cache(tiny_capture, tmp_path):
    calib, _ = truth_calibration(tiny_capture)
    cfg = build_cfg(kitti=KittiConfig())
    calibs = {str(tiny_capture): calib}
    one, two = tmp_path / "one", tmp_path / "two"
    build_dataset(one, captures=[str(tiny_capture)], cfg=cfg, calibrations=calibs)
    s = build_dataset(two, captures=[str(tiny_capture)], cfg=cfg.model_copy(update={"workers": 2}),
                      calibrations=calibs)  # fmt: skip
    assert s.failed == 0 and s.splits["test"] > 0
    assert tree_hashes(one) == tree_hashes(two)
    assert not (two / ".cache").exists()  # the station views live only while the build runs


def test_a_killed_two_worker_capture_build_resumes_to_the_clean_dataset(tiny_capture, tmp_path):
    # The station cache, the gate and the batches in flight when the build dies.
    calib, _ = truth_calibration(tiny_capture)
    cfg = build_cfg(kitti=KittiConfig(), fsync=True)
    calibs = {str(tiny_capture): calib}
    clean = tmp_path / "clean"
    total = build_dataset(clean, captures=[str(tiny_capture)], cfg=cfg, calibrations=calibs).built
    killed = tmp_path / "killed"
    code = (
        "import sys\n"
        f"sys.path.insert(0, {str(ROOT)!r})\n"
        "from dataset.build import BuildConfig, build_dataset\n"
        "from tests.dataset.build.helpers import truth_calibration\n"
        "if __name__ == '__main__':\n"
        "    calib, _ = truth_calibration(__import__('pathlib').Path(sys.argv[2]))\n"
        "    build_dataset(sys.argv[1], captures=[sys.argv[2]], cfg=BuildConfig(workers=2),\n"
        "                  calibrations={sys.argv[2]: calib})\n"
    )
    script = tmp_path / "build.py"
    script.write_text(code)
    proc = subprocess.Popen([sys.executable, str(script), str(killed), str(tiny_capture)], cwd=ROOT,
                            start_new_session=True)  # fmt: skip
    manifest = killed / store.MANIFEST_FILE
    # Only the parent, as the OOM killer or `kill -9 PID` would: its workers, the fork server
    # and the resource tracker must end by themselves.
    kill_when_manifest_has(proc, manifest, total // 3, timeout_s=300)
    try:
        assert wait_until_gone(proc.pid, timeout_s=30) == [], "processes outlived the build"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    lines = manifest.read_bytes().count(b"\n")
    assert total // 3 <= lines < total, "the build was not killed midway"
    recs = store.read_manifest(killed)
    assert store.complete_records(killed, recs) == recs
    s = build_dataset(killed, captures=[str(tiny_capture)], cfg=cfg, calibrations=calibs)
    assert s.skipped == len(recs) and s.built == total - len(recs) and s.failed == 0
    assert tree_hashes(killed) == tree_hashes(clean)
