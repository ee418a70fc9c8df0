"""Tests of dataset.build: KITTI import, resumability (kill and resume), idempotence, failure
reporting, executors, and a build from a simulated capture."""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from dataset import store
from dataset.build import BuildConfig, KittiConfig, build_dataset, plan_kitti
from dataset.kitti import MODES, crop_size, read_velodyne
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

ROOT = Path(__file__).resolve().parents[2]
ALL_MODES = KittiConfig(modes=MODES)


def _cfg(**kw) -> BuildConfig:
    kw.setdefault("kitti", ALL_MODES)
    kw.setdefault("fsync", False)
    return BuildConfig(**kw)


def _tree_hashes(ds: Path) -> dict[str, str]:
    return {
        str(p.relative_to(ds)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(ds.rglob("*"))
        if p.is_file()
    }


def test_kitti_build_counts_modes_and_ground_truth(tmp_path):
    root, splits = make_kitti_tree(tmp_path / "kitti")
    cfg = _cfg(kitti=KittiConfig(modes=MODES, split_files={k: str(v) for k, v in splits.items()}))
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
    cfg = _cfg(kitti=KittiConfig(modes=("center",)))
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
    s1 = build_dataset(ds, kitti=root, cfg=_cfg())
    assert (s1.planned, s1.built, s1.failed) == (24, 20, 4)
    assert all("16-byte points" in err for _, err in s1.failures)
    assert {sid.split("_02_")[0][-10:] for sid, _ in s1.failures} == {"0000000004"}
    first = _tree_hashes(ds)
    s2 = build_dataset(ds, kitti=root, cfg=_cfg())
    assert (s2.built, s2.skipped, s2.failed) == (0, 20, 4)
    assert _tree_hashes(ds) == first  # nothing rewritten differently


def test_two_processes_build_the_same_dataset(tmp_path):
    root, _ = make_kitti_tree(tmp_path / "kitti", n_frames=4)
    build_dataset(tmp_path / "one", kitti=root, cfg=_cfg(workers=1))
    s = build_dataset(tmp_path / "two", kitti=root, cfg=_cfg(workers=2))
    assert s.built == 16
    assert _tree_hashes(tmp_path / "one") == _tree_hashes(tmp_path / "two")


def _kill_when_manifest_has(proc, manifest: Path, lines: int, timeout_s: float,
                            group: bool = False) -> None:  # fmt: skip
    """SIGKILL the build `proc` (its process group with `group`) once its manifest holds
    `lines` lines, or when it ends or `timeout_s` passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if manifest.is_file() and manifest.read_bytes().count(b"\n") >= lines:
            break
        time.sleep(0.002)
    with contextlib.suppress(ProcessLookupError):
        if group:
            os.killpg(proc.pid, signal.SIGKILL)
        else:
            os.kill(proc.pid, signal.SIGKILL)
    proc.wait()


def test_kill_and_resume_gives_the_same_dataset_as_a_clean_build(tmp_path):
    root, _ = make_kitti_tree(tmp_path / "kitti", n_frames=30)
    total = plan_kitti(root, _cfg(fsync=True)).total
    clean = tmp_path / "clean"
    build_dataset(clean, kitti=root, cfg=_cfg(fsync=True))
    killed = tmp_path / "killed"
    code = (
        "import sys; from dataset.build import BuildConfig, KittiConfig, build_dataset;"
        "from dataset.kitti import MODES;"
        "build_dataset(sys.argv[1], kitti=sys.argv[2], cfg=BuildConfig(kitti=KittiConfig(modes=MODES)))"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(killed), str(root)], cwd=ROOT)
    manifest = killed / store.MANIFEST_FILE
    _kill_when_manifest_has(proc, manifest, total // 4, timeout_s=300)
    partial_lines = manifest.read_bytes().count(b"\n")
    assert total // 4 <= partial_lines < total, "the build was not killed midway"
    # Whatever the kill left: every complete manifest line's files exist.
    recs = store.read_manifest(killed)
    assert store.complete_records(killed, recs) == recs
    s = build_dataset(killed, kitti=root, cfg=_cfg(fsync=True))
    assert s.skipped == len(recs) and s.built == total - len(recs) and s.failed == 0
    assert (killed / store.MANIFEST_FILE).read_bytes() == (clean / store.MANIFEST_FILE).read_bytes()
    assert _tree_hashes(killed) == _tree_hashes(clean)


def test_config_is_strict():
    with pytest.raises(ValidationError, match="extra"):
        BuildConfig.model_validate({"workers": 2, "wokers": 3})
    with pytest.raises(ValidationError, match="extra"):
        BuildConfig.model_validate({"ground_truth": {"splat_scal": 2.0}})
    with pytest.raises(ValidationError, match="odd"):
        BuildConfig.model_validate({"partial": {"visibility_kernel": 4}})
    with pytest.raises(ValidationError):
        BuildConfig.model_validate({"kitti": {"modes": ["left"]}})


@pytest.mark.slow
def test_ray_executor_runs_the_same_tasks(tmp_path):
    pytest.importorskip("ray", reason="ray is not installed")
    root, _ = make_kitti_tree(tmp_path / "kitti", n_frames=3)
    build_dataset(tmp_path / "local", kitti=root, cfg=_cfg(kitti=KittiConfig()))
    s = build_dataset(
        tmp_path / "ray", kitti=root, cfg=_cfg(kitti=KittiConfig(), workers=2, executor="ray")
    )
    assert s.built == 3 and s.failed == 0
    assert _tree_hashes(tmp_path / "local") == _tree_hashes(tmp_path / "ray")


# --- a simulated capture -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_capture(tmp_path_factory):
    """A `tiny` simulated capture of a seed the renderer was not tuned on."""
    sim = pytest.importorskip("rig.sim", reason="the simulator is not available")
    out = tmp_path_factory.mktemp("sim") / "cap"
    sim.simulate(out, "tiny", 5)
    return out


def _truth_calibration(capture: Path):
    """The simulator's exact poses as a calibration: only what the builder reads (the camera,
    the stations' verdicts and transforms), as a calibration kept elsewhere would give it."""
    from dataset.calibration.calibration_file import CalibrationFile, StationEntry
    from rig.capture import IntrinsicsSpec, open_capture
    from rig.sim import load_truth

    truth = load_truth(capture)
    stations = {
        s.name: StationEntry.model_construct(
            verdict="accepted", reason="exact", T_lidar_tls=s.T_lidar_tls
        )
        for s in truth.stations
    }
    intrinsics = IntrinsicsSpec.from_intrinsics(open_capture(capture).intrinsics)
    calib = CalibrationFile.model_construct(
        intrinsics=intrinsics, T_cam_lidar=truth.T_cam_lidar, stations=stations
    )
    return calib, truth


@pytest.mark.slow
def test_simulated_capture_builds_train_and_test_samples(tiny_capture, tmp_path):
    from dataset.render import score_ground_truth

    calib, truth = _truth_calibration(tiny_capture)
    ds = tmp_path / "ds"
    s = build_dataset(ds, captures=[str(tiny_capture)], cfg=_cfg(kitti=KittiConfig(), undistort=False),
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

    cfg = _cfg(kitti=KittiConfig(), undistort=False)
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


@pytest.mark.slow
def test_stations_without_an_accepted_calibration_give_no_test_samples(tiny_capture):
    from dataset.build import plan_capture
    from dataset.calibration.calibration_file import StationEntry

    plan = plan_capture(tiny_capture, BuildConfig())
    assert any("no calibration.yaml" in n for n in plan.notes)
    assert plan.ids and not any("ScanPos" in i for i in plan.ids)
    calib, truth = _truth_calibration(tiny_capture)
    first, second = (s.name for s in truth.stations)
    stations = dict(calib.stations)
    stations[first] = StationEntry.model_construct(verdict="rejected", reason="fitness 0.2")
    calib = calib.model_copy(update={"stations": stations})
    plan = plan_capture(tiny_capture, BuildConfig(), calib)
    assert any(f"{first} rejected by calibration (fitness 0.2)" in n for n in plan.notes)
    tests = [i for i in plan.ids if "ScanPos" in i]
    assert tests and all(second in i for i in tests)


# --- scan point times ----------------------------------------------------------------------------


def test_las_gps_time_converts_to_unix_ns_across_leap_seconds():
    from rig.timebase import adjusted_gps_to_unix_ns

    # GPS seconds = Unix seconds - 315964800 + (GPS - UTC); LAS adjusted = GPS seconds - 1e9.
    unix = np.array([1_483_228_799, 1_483_228_800, 1_721_135_363, 1_300_000_000])
    leap = np.array([17, 18, 18, 15])
    adjusted = (unix - 315_964_800 + leap).astype(np.float64) - 1e9 + 0.25
    np.testing.assert_array_equal(
        adjusted_gps_to_unix_ns(adjusted), unix * 1_000_000_000 + 250_000_000
    )


def test_scan_times_of_a_las_file_are_read_back_on_the_unix_clock(tmp_path):
    import datetime as dt

    from dataset.build import _scan_times
    from rig.sim.vz2000 import TlsScan, write_las, write_ply
    from rig.timebase import unix_ns_to_adjusted_gps

    rng = np.random.default_rng(0)
    t_ns = np.sort(rng.integers(1_721_135_363_000_000_000, 1_721_135_366_000_000_000, 500))
    t_ns -= t_ns % 1000  # the simulator writes microseconds
    scan = TlsScan(
        rng.uniform(-50, 50, (500, 3)),
        np.zeros(500, np.float32),
        np.zeros(500, np.float32),
        unix_ns_to_adjusted_gps(t_ns),
    )
    write_las(tmp_path / "s.las", scan, dt.date(2024, 7, 16))
    write_ply(tmp_path / "s.ply", scan)
    got = _scan_times(str(tmp_path / "s.las"), 500)
    # float64 GPS seconds of 2024 hold microseconds to within a few hundred nanoseconds
    assert got is not None and np.max(np.abs(got - t_ns)) < 1000
    assert _scan_times(str(tmp_path / "s.las"), 499) is None  # not the points read
    assert _scan_times(str(tmp_path / "s.ply"), 500) is None  # no standard time column


# --- station views: computed once per station, shared by the workers ----------------------------


def test_station_frames_built_by_two_workers_match_one_and_leave_no_cache(tiny_capture, tmp_path):
    calib, _ = _truth_calibration(tiny_capture)
    cfg = _cfg(kitti=KittiConfig())
    calibs = {str(tiny_capture): calib}
    one, two = tmp_path / "one", tmp_path / "two"
    build_dataset(one, captures=[str(tiny_capture)], cfg=cfg, calibrations=calibs)
    s = build_dataset(two, captures=[str(tiny_capture)], cfg=cfg.model_copy(update={"workers": 2}),
                      calibrations=calibs)  # fmt: skip
    assert s.failed == 0 and s.splits["test"] > 0
    assert _tree_hashes(one) == _tree_hashes(two)
    assert not (two / ".cache").exists()  # the station views live only while the build runs


def test_each_station_view_is_computed_once_and_read_by_the_other_frames(tiny_capture, tmp_path,
                                                                        monkeypatch):  # fmt: skip
    from dataset import build

    calib, _ = _truth_calibration(tiny_capture)
    computed = []
    real = build._compute_view
    monkeypatch.setattr(build, "_compute_view", lambda t, g: computed.append(t.station.name)
                        or real(t, g))  # fmt: skip
    build._cached_view.cache_clear()
    s = build_dataset(tmp_path / "ds", captures=[str(tiny_capture)], cfg=_cfg(kitti=KittiConfig()),
                      calibrations={str(tiny_capture): calib})  # fmt: skip
    stations = {r.source.station for r in store.read_manifest(tmp_path / "ds") if r.gt}
    assert s.splits["test"] > len(stations) >= 2
    assert sorted(computed) == sorted(stations)  # once per station, by its first frame
    info = build._cached_view.cache_info()
    assert info.misses == len(stations) and info.hits == s.splits["test"] - 2 * len(stations)


def test_a_torn_station_view_in_the_cache_is_made_again_and_rewritten(tiny_capture, tmp_path):
    from dataset.build import StationView, _compute_view, _view_key, plan_capture, station_view

    calib, _ = _truth_calibration(tiny_capture)
    cfg = _cfg(kitti=KittiConfig())
    task = next(t for t in plan_capture(tiny_capture, cfg, calib).tasks() if t.station)
    path = tmp_path / f"{_view_key(task, cfg.ground_truth)}.npz"
    path.write_bytes(b"PK\x03\x04 not a whole npz file")  # what a crash of the disk could leave
    view = station_view(task, cfg.ground_truth, tmp_path)
    truth = _compute_view(task, cfg.ground_truth)
    back = StationView.from_file(path)  # rewritten whole
    for v in (view, back):
        assert np.array_equal(v.rendered, truth.rendered) and np.array_equal(v.moved, truth.moved)
        assert np.array_equal(v.seen, truth.seen) and v.n_points == truth.n_points


def test_station_view_roundtrips_through_its_file(tmp_path):
    from dataset.build import StationView

    rng = np.random.default_rng(0)
    view = StationView(
        rendered=rng.random((4, 6), dtype=np.float32), seen=rng.random((4, 6)) > 0.5,
        n_points=17, has_times=True, pixel=np.array([0, 5, 23], np.int32),
        z=np.array([1.5, 2.0, 3.0], np.float32), times_ns=np.array([1, 2, 3], np.int64),
        motion_paths=("a/frame_1.png", "b/frame_2.png"), motion_times_ns=np.array([10, 20]),
        moved=rng.random((2, 4, 6)) > 0.5,
    )  # fmt: skip
    path = tmp_path / "v.npz"
    path.write_bytes(view.to_bytes())
    back = StationView.from_file(path)
    assert (back.n_points, back.has_times, back.motion_paths) == (17, True, view.motion_paths)
    for name in ("rendered", "seen", "pixel", "z", "times_ns", "motion_times_ns", "moved"):
        a, b = getattr(view, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name


@dataclass(frozen=True)
class _Station:
    name: str


@dataclass(frozen=True)
class _Task:
    sample_id: str
    capture: str = "cap"
    station: _Station | None = None


def test_station_gate_runs_each_stations_first_frame_alone_and_lets_others_pass():
    from dataset.build import WAIT, StationGate

    a, b = _Station("A"), _Station("B")
    tasks = [_Task("t0"), _Task("a0", station=a), _Task("a1", station=a), _Task("a2", station=a),
             _Task("t1"), _Task("b0", station=b), _Task("b1", station=b)]  # fmt: skip
    gate = StationGate(tasks, lookahead=1, batch=1)
    it = iter(gate)

    def ids(batch) -> list[str]:
        return [t.sample_id for t in batch]

    got = [ids(next(it)) for _ in range(3)]
    # a0 leads station A; a1 and a2 wait for it, and the drive frames t0 and t1 pass them.
    assert got == [["t0"], ["a0"], ["t1"]]
    assert ids(next(it)) == ["b0"]  # B's first frame, found by reading ahead
    assert next(it) is WAIT  # everything else waits on a0 and b0
    gate.finished("t0")  # not a leader: releases nothing
    assert next(it) is WAIT
    gate.finished("a0")
    assert [ids(next(it)) for _ in range(2)] == [["a1"], ["a2"]]
    assert next(it) is WAIT
    gate.finished("b0")
    assert [ids(b) for b in it] == [["b1"]]  # then the stream ends


def test_station_gate_hands_the_lead_on_when_a_first_frame_fails():
    from dataset.build import WAIT, StationGate

    a = _Station("A")
    gate = StationGate([_Task(f"a{i}", station=a) for i in range(4)], batch=8)
    it = iter(gate)
    assert [t.sample_id for t in next(it)] == ["a0"]
    assert next(it) is WAIT
    gate.finished("a0", ok=False)  # e.g. no LiDAR point in its window: no view was made
    assert [t.sample_id for t in next(it)] == ["a1"]  # the next frame leads, alone
    assert next(it) is WAIT
    gate.finished("a1", ok=True)
    assert [[t.sample_id for t in b] for b in it] == [["a2", "a3"]]


def test_station_gate_holds_at_most_max_held_tasks():
    from dataset.build import WAIT, StationGate

    a = _Station("A")
    read = []

    def stream():
        for i in range(100):
            read.append(i)
            yield _Task(f"a{i}", station=a)
        for i in range(5):
            yield _Task(f"t{i}")

    gate = StationGate(stream(), lookahead=4, max_held=10)
    it = iter(gate)
    assert [t.sample_id for t in next(it)] == ["a0"]
    assert next(it) is WAIT  # the drive frames behind the held ones are not read yet
    assert len(read) == 11  # the leader and ten held
    gate.finished("a0")
    ids = [t.sample_id for b in it for t in b]
    assert ids == [f"a{i}" for i in range(1, 100)] + [f"t{i}" for i in range(5)]


def test_station_gate_batches_consecutive_tasks_and_starts_a_late_station_early():
    from dataset.build import StationGate

    late = _Station("late")
    tasks = [_Task(f"t{i}") for i in range(10)] + [_Task(f"s{i}", station=late) for i in range(5)]
    batches = []
    gate = StationGate(tasks, lookahead=16, batch=4)
    for batch in gate:
        batches.append([t.sample_id for t in batch])
        for t in batch:
            gate.finished(t.sample_id)
    # the station's first frame before the drive frames that precede it; then batches of up to
    # four consecutive tasks in stream order, each task once (s0 finished before s1 was read)
    assert batches == [["s0"], ["t0", "t1", "t2", "t3"], ["t4", "t5", "t6", "t7"],
                       ["t8", "t9", "s1", "s2"], ["s3", "s4"]]  # fmt: skip


def test_a_killed_two_worker_capture_build_resumes_to_the_clean_dataset(tiny_capture, tmp_path):
    # The station cache, the gate and the batches in flight when the build dies.
    calib, _ = _truth_calibration(tiny_capture)
    cfg = _cfg(kitti=KittiConfig(), fsync=True)
    calibs = {str(tiny_capture): calib}
    clean = tmp_path / "clean"
    total = build_dataset(clean, captures=[str(tiny_capture)], cfg=cfg, calibrations=calibs).built
    killed = tmp_path / "killed"
    code = (
        "import sys\n"
        f"sys.path.insert(0, {str(ROOT)!r})\n"
        "from dataset.build import BuildConfig, build_dataset\n"
        "from tests.dataset.test_build import _truth_calibration\n"
        "if __name__ == '__main__':\n"
        "    calib, _ = _truth_calibration(__import__('pathlib').Path(sys.argv[2]))\n"
        "    build_dataset(sys.argv[1], captures=[sys.argv[2]], cfg=BuildConfig(workers=2),\n"
        "                  calibrations={sys.argv[2]: calib})\n"
    )
    script = tmp_path / "build.py"
    script.write_text(code)
    proc = subprocess.Popen([sys.executable, str(script), str(killed), str(tiny_capture)], cwd=ROOT,
                            start_new_session=True)  # fmt: skip
    manifest = killed / store.MANIFEST_FILE
    # the whole group: the parent, the fork server and the workers
    _kill_when_manifest_has(proc, manifest, total // 3, timeout_s=300, group=True)
    lines = manifest.read_bytes().count(b"\n")
    assert total // 3 <= lines < total, "the build was not killed midway"
    recs = store.read_manifest(killed)
    assert store.complete_records(killed, recs) == recs
    s = build_dataset(killed, captures=[str(tiny_capture)], cfg=cfg, calibrations=calibs)
    assert s.skipped == len(recs) and s.built == total - len(recs) and s.failed == 0
    assert _tree_hashes(killed) == _tree_hashes(clean)


def test_frame_travel_without_gnss_or_without_fixes_is_unknown_and_noted(tmp_path):
    from types import SimpleNamespace

    from dataset.build import _frame_travel
    from rig.nmea import format_rmc

    frames = 1_713_598_036_000_000_000 + np.arange(4, dtype=np.int64) * 100_000_000
    no_gnss = SimpleNamespace(rig=SimpleNamespace(gnss=None))
    notes: list[str] = []
    assert np.isnan(_frame_travel(no_gnss, frames, "cap", notes)).all() and notes == []
    log = tmp_path / "nmea.log"

    def cap(lines):
        log.write_text("".join(line + "\r\n" for line in lines))
        return SimpleNamespace(rig=SimpleNamespace(gnss=SimpleNamespace(nmea="nmea.log")),
                               path=lambda rel: tmp_path / rel)  # fmt: skip

    late = [format_rmc(int(frames[-1]) + k * 1_000_000_000, 48.0, 11.0, 2.0) for k in (1, 2)]
    assert np.isnan(_frame_travel(cap(late), frames, "cap", notes)).all()
    assert notes == ["cap: no GNSS fix spans the camera frames: no travel distances"]
    around = [format_rmc(int(frames[0]) + k * 1_000_000_000, 48.0, 11.0, 3.0) for k in (-1, 1)]
    travel = _frame_travel(cap(around), frames, "cap", notes)
    # 3 knots for 0.1 s between frames; none before the first frame nor after the last
    assert np.isnan(travel[0, 0]) and np.isnan(travel[-1, 1])
    np.testing.assert_allclose(travel[1:, 0], 3 * 1852 / 3600 * 0.1, rtol=1e-6)
    np.testing.assert_allclose(travel[:-1, 1], travel[1:, 0])
