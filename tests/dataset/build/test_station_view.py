"""Station views: the scan's point times, a view computed once per station and read by the
other frames, made again when torn, its file round trip; the gate that holds a station's frames
back until its first one has made the view."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dataset import store
from dataset.build import WAIT, KittiConfig, StationGate, StationView, build_dataset, plan_capture
from dataset.build import station_view as sv
from tests.dataset.build.helpers import build_cfg, truth_calibration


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
    got = sv._scan_times(str(tmp_path / "s.las"), 500)
    # float64 GPS seconds of 2024 hold microseconds to within a few hundred nanoseconds
    assert got is not None and np.max(np.abs(got - t_ns)) < 1000
    assert sv._scan_times(str(tmp_path / "s.las"), 499) is None  # not the points read
    assert sv._scan_times(str(tmp_path / "s.ply"), 500) is None  # no standard time column


def test_each_station_view_is_computed_once_and_read_by_the_other_frames(tiny_capture, tmp_path,
                                                                        monkeypatch):  # fmt: skip
    calib, _ = truth_calibration(tiny_capture)
    computed = []
    real = sv._compute_view
    monkeypatch.setattr(sv, "_compute_view", lambda t, g: computed.append(t.station.name)
                        or real(t, g))  # fmt: skip
    sv._cached_view.cache_clear()
    s = build_dataset(tmp_path / "ds", captures=[str(tiny_capture)], cfg=build_cfg(kitti=KittiConfig()),
                      calibrations={str(tiny_capture): calib})  # fmt: skip
    stations = {r.source.station for r in store.read_manifest(tmp_path / "ds") if r.gt}
    assert s.splits["test"] > len(stations) >= 2
    assert sorted(computed) == sorted(stations)  # once per station, by its first frame
    info = sv._cached_view.cache_info()
    assert info.misses == len(stations) and info.hits == s.splits["test"] - 2 * len(stations)


def test_a_torn_station_view_in_the_cache_is_made_again_and_rewritten(tiny_capture, tmp_path):
    calib, _ = truth_calibration(tiny_capture)
    cfg = build_cfg(kitti=KittiConfig())
    task = next(t for t in plan_capture(tiny_capture, cfg, calib).tasks() if t.station)
    path = tmp_path / f"{sv._view_key(task, cfg.ground_truth)}.npz"
    path.write_bytes(b"PK\x03\x04 not a whole npz file")  # what a crash of the disk could leave
    view = sv.station_view_of(task, cfg.ground_truth, tmp_path)
    truth = sv._compute_view(task, cfg.ground_truth)
    back = StationView.from_file(path)  # rewritten whole
    for v in (view, back):
        assert np.array_equal(v.rendered, truth.rendered) and np.array_equal(v.moved, truth.moved)
        assert np.array_equal(v.seen, truth.seen) and v.n_points == truth.n_points


def test_station_view_roundtrips_through_its_file(tmp_path):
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

    @property
    def station_key(self) -> str | None:
        return None if self.station is None else f"{self.capture}/{self.station.name}"


def test_station_gate_runs_each_stations_first_frame_alone_and_lets_others_pass():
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
