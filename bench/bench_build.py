"""Dataset build rate with 1 and 2 workers on a simulated capture, and the ground truth's
figures against the simulator's true depth on held-out seeds, with exact and calibrated poses.

    .venv/bin/python bench/bench_build.py [--preset demo] [--seeds 11,12,13] [--cache DIR]
        [--capture DIR ...] [--poses exact,calibrated] [--no-rate] [--workers 2] [--keep DIR]
        [--config BUILD.yaml]

Captures: --capture folders as given, else one simulated capture per seed of --seeds (held-out
seeds: tests and the demo use 0, 1, 5 and 7), simulated into --cache (reused when there).
Rate: all the captures are built into one dataset from scratch, with 1 worker and then 2
workers of the process pool, --repeat rounds; prints samples/s of each run, the medians and
the median of the rounds' ratios (target >= 1.7x), the CPU time per sample beside them, and the
ceiling of this machine: two independent 1-worker builds side by side (the machine's other
load moves single runs: compare the ratios of one round).
Ground truth: every station frame of every capture is made by `dataset.build.
ground_truth_stages` (the build's own steps) and scored against truth/depth (mean relative
error, share of leaks off by > 5 %, coverage of the pixels with a true depth within 300 m;
targets < 0.5 %, <= 0.5 %, >= 70 %), per capture and pooled, once per pose source:
  exact       the simulator's poses (truth/truth.yaml): the renderer alone;
  calibrated  CAPTURE/calibration.yaml, written by `lead-calibrate CAPTURE` (a capture
              without one is reported and skipped): the whole pipeline;
  registered  calibration.yaml's T_lidar_tls with the true camera (intrinsics, T_cam_lidar):
              the scans' registration alone, without the camera extrinsic's error.
Then where the missing coverage goes, as shares of the seen pixels (each pixel counted once,
in this order): moving objects in the camera frame; never seen by the scanner (its range image
shows something nearer in that direction: its shadows); refused by the renderer (near a depth
step of the true depth, or elsewhere); dropped by the scanner-shadow check (seen_through); by
the MEMS-disagreement check; by the camera motion check.
The scoring keeps the camera's distortion (undistort: false) so that the maps line up with
truth/depth pixel for pixel.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import shutil
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from dataset.build import (
    BuildConfig,
    build_dataset,
    ground_truth_stages,
    load_calibration,
    plan_capture,
)
from dataset.calibration import CALIBRATION_FILE, CalibrationFile, StationEntry
from dataset.render import estimate_angular_step, score_ground_truth, spherical
from rig.capture import IntrinsicsSpec, open_capture
from rig.sim.truth import load_truth

STEPS = ("rendered", "seen_through", "dynamic", "motion")


def truth_calibration(capture: Path) -> CalibrationFile:
    """The simulator's exact camera and station poses, as the calibration a build takes (only
    the parts the builder reads)."""
    truth = load_truth(capture)
    exact = {s.name: StationEntry.model_construct(verdict="accepted", reason="truth",
                                                  T_lidar_tls=s.T_lidar_tls)
             for s in truth.stations}  # fmt: skip
    return CalibrationFile.model_construct(
        intrinsics=IntrinsicsSpec.from_intrinsics(open_capture(capture).intrinsics),
        T_cam_lidar=truth.T_cam_lidar,
        stations=exact,
    )


def _captures(args) -> list[Path]:
    if args.capture:
        return [Path(c) for c in args.capture]
    from rig.sim import simulate

    cache = Path(args.cache)
    out = []
    for seed in (int(s) for s in args.seeds.split(",")):
        cap = cache / f"{args.preset}_{seed}"
        if not (cap / "rig.yaml").is_file():
            t = time.perf_counter()
            simulate(cap, args.preset, seed, force=True)
            print(f"simulated {args.preset} seed {seed} in {time.perf_counter() - t:.1f} s")
        out.append(cap)
    return out


def _stages(task, cfg: BuildConfig) -> tuple[str, dict[str, np.ndarray]]:
    stages = ground_truth_stages(task, cfg)
    return task.frame_name, {k: stages[k] for k in STEPS}


class _ScannerView:
    """Which 3D points (scanner frame) the scanner saw: its nearest range per direction cell
    (one cell = its angular step) is not nearer than the point in any of the 3 x 3 cells."""

    def __init__(self, points: np.ndarray) -> None:
        self.step = estimate_angular_step(points)
        r, az, el = spherical(points)
        self.el0 = float(el.min())
        self.n_el = math.ceil((float(el.max()) - self.el0) / self.step) + 1
        self.n_az = math.ceil(2 * math.pi / self.step)
        ranges = np.full(self.n_el * self.n_az, np.inf, np.float32)
        np.minimum.at(ranges, self._cell(az, el, 0, 0), r.astype(np.float32))
        self.ranges = ranges

    def _cell(self, az, el, de: int, da: int) -> np.ndarray:
        ia = (((az + math.pi) / self.step).astype(np.int64) + da) % self.n_az
        ie = np.clip(np.floor((el - self.el0) / self.step).astype(np.int64) + de, 0, self.n_el - 1)
        return ie * self.n_az + ia

    def saw(self, points: np.ndarray) -> np.ndarray:
        r, az, el = spherical(points)
        seen = np.zeros(r.shape, bool)
        for de in (-1, 0, 1):
            for da in (-1, 0, 1):
                wall = self.ranges[self._cell(az, el, de, da)]
                seen |= np.isfinite(wall) & (wall >= r * 0.98 - 0.1)
        return seen


def _breakdown(capture: Path, frame: str, stages: dict, task, views: dict) -> dict[str, int]:
    """Counts of the seen pixels of one frame by where they end up (see the module text)."""
    import cv2

    from rig.camera import unproject_pixels
    from rig.geometry import invert, transform_points

    truth = np.load(capture / "truth" / "depth" / f"{frame}.npy")
    moving = cv2.imread(str(capture / "truth" / "moving" / f"{frame}.png"), -1) > 0
    seen = (truth > 0) & (truth <= 300.0)
    rows, cols = np.nonzero(seen)
    xy = unproject_pixels(task.intrinsics, np.column_stack([cols, rows]).astype(np.float64))
    z = truth[rows, cols].astype(np.float64)
    st = task.station
    T_true = views["truth"].accepted_stations()[st.name]
    T_cam_tls = views["truth"].camera()[1] @ T_true
    if st.scan not in views:
        from dataset.tls import read_tls

        views[st.scan] = _ScannerView(read_tls(st.scan).points)
    scanned = np.zeros(seen.shape, bool)
    pts = transform_points(invert(T_cam_tls), np.column_stack([xy * z[:, None], z]))
    scanned[rows, cols] = views[st.scan].saw(pts)
    from scipy import ndimage

    near = ndimage.minimum_filter(np.where(truth > 0, truth, np.inf), size=5)
    far = ndimage.maximum_filter(truth, size=5)
    step = far > near * 1.05
    left = seen.copy()
    out = {"seen": int(seen.sum()), "valid": int((seen & (stages["motion"] > 0)).sum())}
    left &= stages["motion"] == 0

    def take(name: str, mask: np.ndarray) -> None:
        nonlocal left
        out[name] = int((left & mask).sum())
        left &= ~mask

    take("moving object in the camera frame", moving)
    take("never seen by the scanner (its shadows)", ~scanned)
    refused = stages["rendered"] == 0
    take("refused by the renderer, near a depth step", refused & step)
    take("refused by the renderer, elsewhere", refused)
    take("dropped by seen_through (scanner shadow on the ray)", stages["seen_through"] == 0)
    take("dropped by the MEMS-disagreement check", stages["dynamic"] == 0)
    take("dropped by the camera motion check", stages["motion"] == 0)
    out["other"] = int(left.sum())
    return out


def _extrinsic_error(capture: Path, calib: CalibrationFile) -> None:
    """calibration.yaml's T_cam_lidar (refined or not) and rig.yaml's, against the truth."""
    from rig.geometry import invert, log_se3

    true = np.array(load_truth(capture).T_cam_lidar)

    def err(T):
        xi = log_se3(np.asarray(T) @ invert(true))
        return (
            f"{np.degrees(np.linalg.norm(xi[3:])):.3f} deg / {np.linalg.norm(xi[:3]) * 1e3:.1f} mm"
        )

    print(
        f"  {capture.name}: T_cam_lidar against the truth: {err(calib.camera()[1])} "
        f"(rig.yaml's: {err(open_capture(capture).T_cam_lidar)})"
    )


def _score_captures(captures, poses: str, workers: int, cfg: BuildConfig) -> None:
    pooled_gt, pooled_truth, counts = [], [], {}
    views: dict = {}
    for cap in captures:
        if poses == "exact":
            calib = truth_calibration(cap)
        else:
            if not (cap / CALIBRATION_FILE).is_file():
                print(f"  {cap.name}: no {CALIBRATION_FILE} (run: lead-calibrate {cap}): skipped")
                continue
            calib = load_calibration(cap)
            assert calib is not None
            if poses == "calibrated":
                _extrinsic_error(cap, calib)
            if poses == "registered":  # the scans' registration alone, with the true camera
                exact = truth_calibration(cap)
                calib = calib.model_copy(
                    update={"intrinsics": exact.intrinsics, "T_cam_lidar": exact.T_cam_lidar}
                )
        views["truth"] = truth_calibration(cap)
        views = {k: v for k, v in views.items() if k == "truth"}  # one capture's scans at a time
        tasks = [t for t in plan_capture(cap, cfg, calib).tasks() if t.station is not None]
        if not tasks:
            print(f"  {cap.name}: no test samples (no accepted station)")
            continue
        t0 = time.perf_counter()
        by_frame = {t.frame_name: t for t in tasks}
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            results = list(pool.map(_stages, tasks, [cfg] * len(tasks)))
        gts, truths = [], []
        for frame, stages in results:
            gts.append(stages["motion"])
            truths.append(np.load(cap / "truth" / "depth" / f"{frame}.npy"))
            for k, v in _breakdown(cap, frame, stages, by_frame[frame], views).items():
                counts[k] = counts.get(k, 0) + v
        score = score_ground_truth(np.concatenate(gts), np.concatenate(truths))
        per_station = {}
        for (frame, _), g, tr in zip(results, gts, truths):
            per_station.setdefault(by_frame[frame].station.name, []).append((g, tr))
        stations = ", ".join(
            f"{name} {score_ground_truth(*map(np.concatenate, zip(*v))).coverage * 100:.1f} %"
            for name, v in sorted(per_station.items())
        )
        pooled_gt += gts
        pooled_truth += truths
        print(
            f"  {cap.name}: {len(gts)} frames in {time.perf_counter() - t0:.0f} s: rel error "
            f"{score.mean_rel_error * 100:.3f} %, leaks {score.leak_fraction * 100:.3f} %, "
            f"coverage {score.coverage * 100:.1f} % ({stations}) -> "
            f"{'PASS' if score.passes() else 'FAIL'}"
        )
    if not pooled_gt:
        return
    score = score_ground_truth(np.concatenate(pooled_gt), np.concatenate(pooled_truth))
    print(
        f"  all {len(pooled_gt)} frames: mean relative error {score.mean_rel_error * 100:.3f} % "
        f"(target < 0.5 %), leaks > 5 %: {score.leak_fraction * 100:.3f} % (<= 0.5 %), "
        f"coverage within 300 m: {score.coverage * 100:.1f} % (>= 70 %) -> "
        f"{'PASS' if score.passes() else 'FAIL'}"
    )
    seen = counts.pop("seen")
    print(f"  where the seen pixels go ({seen} pixels):")
    for name, n in counts.items():
        print(f"    {name:55s} {n * 100 / seen:6.2f} %")


def _rate(captures: list[Path], work: Path, base: BuildConfig, repeat: int) -> None:
    calibrations = {
        str(c): truth_calibration(c) for c in captures if not (c / CALIBRATION_FILE).is_file()
    }
    print(
        f"build rate on {', '.join(c.name for c in captures)} (calibration.yaml, or truth.yaml "
        f"where there is none: {', '.join(Path(c).name for c in calibrations) or 'none'}), "
        f"each build in a fresh process as `lead-build-dataset` runs, {repeat} round(s):"
    )
    rates: dict[int, list[float]] = {1: [], 2: []}
    cpus: dict[int, list[float]] = {1: [], 2: []}
    ceiling: list[float] = []
    for r in range(repeat):
        side = _fresh_builds(2, 1, captures, work, base, calibrations)
        ceiling.append(sum(rate for rate, _, _ in side))
        print(
            f"  round {r + 1}, two independent 1-worker builds at once (same work each): "
            f"{ceiling[-1]:.2f} samples/s together"
        )
        for workers in (1, 2):
            ((rate, built, cpu),) = _fresh_builds(1, workers, captures, work, base, calibrations)
            rates[workers].append(rate)
            cpus[workers].append(cpu / max(built, 1))
            print(
                f"  round {r + 1}, {workers} worker(s): {built} samples in {built / rate:.1f} s = "
                f"{rate:.2f} samples/s; CPU {cpu:.1f} s in all (parent and workers) = "
                f"{cpu / max(built, 1) * 1e3:.0f} ms per sample"
            )
    r1, r2 = float(np.median(rates[1])), float(np.median(rates[2]))
    ratios = [b / a for a, b in zip(rates[1], rates[2], strict=True)]
    print(
        f"  samples/s, median of {repeat}: 1 worker {r1:.2f}, 2 workers {r2:.2f} ({r2 / r1:.2f}x)"
    )
    # Each round's two builds run minutes apart at most, so their ratio is freer of the
    # machine's drifting load than a ratio of medians taken across rounds.
    print(
        f"  scaling 2 workers / 1 worker, median of the rounds' ratios: "
        f"{float(np.median(ratios)):.2f}x (target >= 1.7x); per round "
        + ", ".join(f"{x:.2f}x" for x in ratios)
    )
    # Two processes that share nothing bound what any pool can reach on this machine: when both
    # cores run, each runs slower (shared caches and memory bandwidth, the host's other load).
    c = float(np.median(ceiling))
    print(
        f"  the machine's ceiling, two independent builds / 1 worker: {c / r1:.2f}x; the pool "
        f"reaches {r2 / c * 100:.0f} % of it"
    )
    # On a shared machine the wall-clock ratio says how many free cores there were; the CPU per
    # sample says what the pool itself costs (equal CPU per sample: it scales with free cores).
    print(
        f"  CPU per sample 2 workers / 1 worker: "
        f"{float(np.median(cpus[2])) / float(np.median(cpus[1])):.2f} "
        f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)"
    )


def _tree_cpu() -> float:
    """CPU seconds of this process and its descendants, the finished ones included, from /proc:
    the pool's workers may be children of a fork server (alive), not of this process."""
    tick = os.sysconf("SC_CLK_TCK")
    parents: dict[int, int] = {}
    times: dict[int, float] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            f = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        # fields after the command: state ppid ... utime stime cutime cstime (14th-17th)
        parents[int(d.name)] = int(f[1])
        times[int(d.name)] = sum(int(v) for v in f[11:15]) / tick
    total, todo = 0.0, [os.getpid()]
    while todo:
        pid = todo.pop()
        total += times.get(pid, 0.0)
        todo += [c for c, p in parents.items() if p == pid]
    return total


def _one_build(out: str, captures: list[str], cfg: BuildConfig, calibrations, queue) -> None:
    s = build_dataset(out, captures=captures, cfg=cfg, calibrations=calibrations)
    queue.put((s.samples_per_s, s.built, _tree_cpu()))


def _fresh_builds(n: int, workers: int, captures, work: Path, base: BuildConfig, calibrations):
    """[(samples/s, samples, CPU seconds of the process and its pool)] of `n` builds of the
    captures run side by side, each in a new spawned process (its imports are its own, as for
    a user's `lead-build-dataset`), each timed by build_dataset itself."""
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    cfg = base.model_copy(update={"workers": workers})
    outs = [work / f"ds_{workers}w_{k}" for k in range(n)]
    for o in outs:
        shutil.rmtree(o, ignore_errors=True)
    procs = [ctx.Process(target=_one_build, args=(str(o), [str(c) for c in captures], cfg,
                                                   calibrations or None, queue)) for o in outs]  # fmt: skip
    for p in procs:
        p.start()
    results = []
    while len(results) < n:
        try:
            results.append(queue.get(timeout=1.0))
        except Exception:  # queue.Empty: is a build dead?
            if any(p.exitcode not in (None, 0) for p in procs):
                raise SystemExit("a benchmark build failed") from None
    for p in procs:
        p.join()
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--seeds", default="11,12,13", help="held-out seeds to simulate")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "lead_bench_captures"))
    ap.add_argument("--capture", action="append", help="an existing capture (repeat)")
    ap.add_argument("--poses", default="exact,calibrated", help="'' for none (rate only)")
    ap.add_argument("--no-rate", action="store_true", help="skip the 1- and 2-worker builds")
    ap.add_argument("--workers", type=int, default=2, help="processes scoring the frames")
    ap.add_argument("--keep", help="keep the rate datasets under this folder")
    ap.add_argument("--repeat", type=int, default=3, help="rounds of the 1- and 2-worker builds")
    ap.add_argument("--config", help="a BuildConfig YAML (lead-build-dataset --config)")
    args = ap.parse_args()
    cfg = BuildConfig()
    if args.config:
        import yaml

        cfg = BuildConfig.model_validate(yaml.safe_load(Path(args.config).read_text()) or {})
    captures = _captures(args)
    if not args.no_rate:
        work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_build_"))
        work.mkdir(parents=True, exist_ok=True)
        _rate(captures, work, cfg, max(args.repeat, 1))  # the build as configured
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    cfg = cfg.model_copy(update={"undistort": False})
    for poses in filter(None, args.poses.split(",")):
        if poses not in ("exact", "calibrated", "registered"):
            raise SystemExit(f"--poses: expected exact, calibrated, registered, got {poses!r}")
        print(f"ground truth vs true depth, {poses} poses:")
        _score_captures(captures, poses, args.workers, cfg)


if __name__ == "__main__":
    main()
