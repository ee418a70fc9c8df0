"""The end-to-end simulated benchmark of issue #6: simulate streets, calibrate, build one dataset,
train a preset, evaluate, and judge the issue's criteria.

    .venv/bin/python bench/bench_lead.py --preset cpu [--caps /tmp/h6/caps] [--work /tmp/h6]
        [--train-seeds 2,3,4,5,6,8] [--test-seeds 11,12,13] [--threads 1] [--set optim.lr=3e-4]
        [--stages pdc|mean] [--depth-bias] [--pose-scale]

1. Every seed's capture is simulated once (`lead-simulate --preset demo --seed S`) and cached
   under --caps; the held-out (test) seeds are calibrated (`lead-calibrate`: their TLS stations
   give the ground truth). Train seeds are calibrated only with --calibrate-train: the build
   keeps station frames out of training whether or not a station is calibrated, so their
   calibration would only add test samples of the training streets, which are not scored here.
2. One dataset (`lead-build-dataset` over all captures, cached and resumed under --work). The
   build puts every drive frame into "train" and every station frame into "test", whatever the
   capture; the benchmark then takes the train split of the train seeds only and the test split
   of the held-out seeds only (by each record's source capture), so no frame of a test street is
   trained on (the held-out streets' drive frames are built but unused).
3. Training with `model.train.train` (resumed when the run folder holds checkpoints), timed
   (wall and this process's CPU time). --from-teacher RUN/model.pt trains only the generator
   phase, on an earlier run's teacher (`lead-train --from-teacher`): for tuning the generator.
4. `model.evaluate.evaluate` on the held-out test frames, ground truth scored to 500 m (lead-eval's
   default `EvalConfig.max_gt_depth`, the Tele-15's rated range; the table with no cap follows
   for information, unless --no-uncapped): the tables (region outside the
   partial-depth input and all valid ground truth, range bin "all"), then PASS/FAIL of the
   issue's criteria: outside the input, the full model beats IP-Basic and MonoDepth2-P on RMSE
   and delta < 1.25 and its RMSE is >= 10 % below MonoDepth2-P's; over all valid ground truth
   (the region of the paper's ablation, Tab. 5) the ablation order STN < STN+PPG < STN+PPG+PDC
   holds (RMSE falls and delta < 1.25 rises row by row). The ablation outside the input is
   printed too, as information, and so are the paired per-image differences of each ablation
   step and of the full model against each baseline, with 95 % intervals that resample whole
   TLS stations (`model.metrics.paired_difference`): a station's frames are near-duplicates.
   Between the tables, RMSE and delta < 1.25 by distance from the input footprint: how far
   beyond the Tele-15's field of view each row holds. The ablation rows are the paper's
   test-time compositions; a model trained with `extensions.model.keep_measured` (the cpu and
   tiny presets) also gets the rows "+keep", what `predict` returns for it (`model.evaluate.KEPT`):
   the baseline criteria are required of both full models, the ablation of the paper's rows,
   and the kept rows' own last step (PDC+keep against the kept mean) is reported.
5. Optional diagnostics of the same run (`lead_diagnostics.py`), on the held-out test frames:
   --stages COMPOSITION breaks the PPG chain down stage by stage (how each stage moves the
   scale, and how near it stays to the returns it is given); --depth-bias gives the input's,
   the teacher's and every row's bias by ground-truth depth band; --pose-scale compares the pose
   network's translation on the training frames with the simulator's true path (and GNSS's).
The peer figures are MonoDepth2-P (the teacher with P scaling) and IP-Basic from the same run,
as ratios; times are wall and this process's CPU time.
Exit status 0 when every criterion passes, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

BIN = Path(sys.executable).parent  # the lead-* commands installed beside this interpreter
ROWS = ("STN", "STN+PPG", "STN+PPG+PDC", "STN+PPG+keep", "STN+PPG+PDC+keep", "IP-Basic",
        "MonoDepth2-P")  # fmt: skip
SHOWN = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
HEAD = ("AbsRel", "SqRel", "RMSE", "RMSElog", "d<1.25", "d<1.25^2", "d<1.25^3")
FULL, TEACHER_P, IPB = "STN+PPG+PDC", "MonoDepth2-P", "IP-Basic"
FULL_KEPT, MEAN_KEPT = "STN+PPG+PDC+keep", "STN+PPG+keep"


def _seeds(text: str) -> list[int]:
    return [int(s) for s in text.split(",") if s.strip()]


def _sh(cmd: list[str], log: Path) -> None:
    """Run a project command, its output into `log`; a failure stops the benchmark."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("w") as f:
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT).returncode
    if rc not in (0,):
        tail = log.read_text()[-2000:]
        raise SystemExit(f"bench_lead: {' '.join(cmd)} exited {rc}; log {log}:\n{tail}")


def prepare_captures(caps: Path, seeds: list[int], calibrate: set[int], work: Path) -> list[Path]:
    out = []
    for s in seeds:
        cap = caps / f"s{s}"
        if not (cap / "rig.yaml").exists():
            print(f"  simulate seed {s} -> {cap}", flush=True)
            _sh(
                [str(BIN / "lead-simulate"), str(cap), "--preset", "demo", "--seed", str(s),
                 "--formats", "pcap", "--force"],
                work / "logs" / f"simulate_s{s}.log",
            )  # fmt: skip
        if s in calibrate and not (cap / "calibration.yaml").exists():
            print(f"  calibrate seed {s}", flush=True)
            log = work / "logs" / f"calibrate_s{s}.log"
            log.parent.mkdir(parents=True, exist_ok=True)
            with log.open("w") as f:
                rc = subprocess.run(
                    [str(BIN / "lead-calibrate"), str(cap), "--json"],
                    stdout=f, stderr=subprocess.STDOUT,
                ).returncode  # fmt: skip
            if rc == 2 or not (cap / "calibration.yaml").exists():  # 1 = a station rejected
                raise SystemExit(f"bench_lead: calibration of {cap} failed; see {log}")
        out.append(cap)
    return out


def subset(reader, keep):
    """The records of a `DatasetReader` that `keep` accepts, with the reader's sample API."""
    from model.data import SubsetSource

    return SubsetSource(reader, [i for i, r in enumerate(reader.records) if keep(r)])


def _parse_set(items: list[str]) -> dict:
    """["optim.lr=3e-4", ...] -> nested overrides (values parsed as JSON, else kept as text)."""
    out: dict = {}
    for item in items:
        key, _, value = item.partition("=")
        try:
            val = json.loads(value)
        except json.JSONDecodeError:
            val = value
        node = out
        *parents, last = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = tuple(val) if isinstance(val, list) else val
    return out


def print_table(table: dict, region: str, title: str) -> None:
    print(f"\n{title} (range bin: all; metrics averaged per image)")
    print(f"  {'method':<17} {'SC':<4} {'imgs':>4} " + " ".join(f"{h:>8}" for h in HEAD))
    sc = {"IP-Basic": "none"}
    for name in (r for r in ROWS if r in table):
        v = table[name][region]["all"]
        cells = " ".join(f"{v[k]:8.3f}" for k in SHOWN)
        print(f"  {name:<17} {sc.get(name, 'P'):<4} {v['n_images']:>4} {cells}")


def print_by_distance(by_distance: dict) -> None:
    """RMSE / delta1 by distance from the input footprint (`model.metrics.DISTANCE_BINS`)."""
    bins = list(next(iter(by_distance.values())))
    print("\nby distance from the input, in image widths (all valid GT; RMSE m / d<1.25):")
    print(f"  {'method':<17} " + " ".join(f"{b:>15}" for b in bins))
    for name in (r for r in ROWS if r in by_distance):
        per = by_distance[name]
        cells = " ".join(f"{per[b]['rmse']:7.3f} / {per[b]['a1']:.3f}" for b in bins)
        print(f"  {name:<17} {cells}")


def print_comparisons(comparisons: dict) -> None:
    """The paired differences of `model.evaluate.COMPARISONS` (b - a, range bin all) with their
    95 % intervals from resampling whole stations: how far each order is from a toss-up."""
    print("\npaired differences b - a (range all; 95 % interval resampling whole stations):")
    for pair, regions in comparisons.items():
        for region, per in regions.items():
            r, d = per["rmse"], per["a1"]
            print(
                f"  {pair:<34} {region:<8} RMSE {r['diff']:+7.3f} [{r['ci_low']:+7.3f}, "
                f"{r['ci_high']:+7.3f}]  d<1.25 {d['diff']:+.4f} [{d['ci_low']:+.4f}, "
                f"{d['ci_high']:+.4f}]  ({r['n_images']} images, {r['n_groups']} stations)"
            )


def _ablation(table: dict, region: str) -> list[tuple[str, bool, str]]:
    a, b, c = (table[k][region]["all"] for k in ("STN", "STN+PPG", FULL))
    return [
        (
            f"ablation RMSE ({region}): STN > STN+PPG > full",
            a["rmse"] > b["rmse"] > c["rmse"],
            f"{a['rmse']:.3f} > {b['rmse']:.3f} > {c['rmse']:.3f}",
        ),
        (
            f"ablation d<1.25 ({region}): STN < STN+PPG < full",
            a["a1"] < b["a1"] < c["a1"],
            f"{a['a1']:.4f} < {b['a1']:.4f} < {c['a1']:.4f}",
        ),
    ]


def _baselines(o: dict, full: str) -> list[tuple[str, bool, str]]:
    f, t, ip = o[full], o[TEACHER_P], o[IPB]
    tag = "full" if full == FULL else "full+keep"
    return [
        (f"RMSE: {tag} < IP-Basic", f["rmse"] < ip["rmse"], f"{f['rmse']:.3f} vs {ip['rmse']:.3f}"),
        (f"RMSE: {tag} < MonoDepth2-P", f["rmse"] < t["rmse"], f"{f['rmse']:.3f} vs {t['rmse']:.3f}"),
        (f"d<1.25: {tag} > IP-Basic", f["a1"] > ip["a1"], f"{f['a1']:.3f} vs {ip['a1']:.3f}"),
        (f"d<1.25: {tag} > MonoDepth2-P", f["a1"] > t["a1"], f"{f['a1']:.3f} vs {t['a1']:.3f}"),
        (
            f"RMSE: {tag} <= 0.9 x MonoDepth2-P",
            f["rmse"] <= 0.9 * t["rmse"],
            f"ratio {f['rmse'] / t['rmse']:.3f}",
        ),
    ]  # fmt: skip


def kept_step(table: dict, region: str) -> list[tuple[str, bool, str]]:
    """The kept rows' last step, PDC+keep against the kept mean (reported, not required)."""
    if FULL_KEPT not in table:
        return []
    b, c = (table[k][region]["all"] for k in (MEAN_KEPT, FULL_KEPT))
    return [
        (
            f"kept RMSE ({region}): STN+PPG+keep > full+keep",
            b["rmse"] > c["rmse"],
            f"{b['rmse']:.3f} > {c['rmse']:.3f}",
        ),
        (
            f"kept d<1.25 ({region}): STN+PPG+keep < full+keep",
            b["a1"] < c["a1"],
            f"{b['a1']:.4f} < {c['a1']:.4f}",
        ),
    ]


def criteria(table: dict) -> list[tuple[str, bool, str]]:
    """The issue's done-when checks: the comparisons with the baselines outside the input, range
    bin "all"; the ablation order over all valid ground truth, the region of the paper's
    ablation (Tab. 5, KITTI's whole ground truth), where PDC's use of the partial depth counts.
    Outside the input PDC only helps near the input (see `reported`). With the kept rows the
    baseline checks are required of the kept full model too."""
    o = {k: table[k]["outside"]["all"] for k in ROWS if k in table}
    out = _baselines(o, FULL) + (_baselines(o, FULL_KEPT) if FULL_KEPT in o else [])
    return out + _ablation(table, "all")


def reported(table: dict) -> list[tuple[str, bool, str]]:
    """The ablation order outside the input and the kept rows' last step: not required."""
    return _ablation(table, "outside") + kept_step(table, "all") + kept_step(table, "outside")


def diagnostics(args: argparse.Namespace, model, test_src, train_src) -> None:
    """The optional tables the flags ask for (`lead_diagnostics`)."""
    if not (args.stages or args.depth_bias or args.pose_scale):
        return
    from lead_diagnostics import depth_bias_table, pose_scale_table, stage_table

    if args.stages:
        stage_table(model, test_src, args.stages)
    if args.depth_bias:
        depth_bias_table(model, test_src)
    if args.pose_scale:
        pose_scale_table(model, train_src, args.caps)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu", choices=["tiny", "cpu", "paper"])
    ap.add_argument("--caps", type=Path, default=Path("/tmp/h6/caps"))
    ap.add_argument("--work", type=Path, default=Path("/tmp/h6"), help="dataset, runs and logs")
    ap.add_argument("--ds", type=Path, default=None, help="dataset folder (default WORK/ds_bench)")
    ap.add_argument("--run", type=Path, default=None, help="run folder (default WORK/run_PRESET)")
    ap.add_argument("--train-seeds", default="2,3,4,5,6,8")
    ap.add_argument("--test-seeds", default="11,12,13")
    ap.add_argument("--calibrate-train", action="store_true")
    ap.add_argument("--min-test-frames", type=int, default=50)
    ap.add_argument("--test-stride", type=int, default=1, help="score every k-th test frame")
    ap.add_argument("--workers", type=int, default=1, help="lead-build-dataset workers")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (training, eval)")
    ap.add_argument("--set", action="append", default=[], help="config override KEY=VALUE")
    ap.add_argument("--config-json", default=None, help="config overrides as one JSON object")
    ap.add_argument("--no-build", action="store_true", help="use the dataset folder as it is")
    ap.add_argument("--eval-only", action="store_true", help="score the run's model.pt as it is")
    ap.add_argument(
        "--from-teacher",
        type=Path,
        default=None,
        help="train only the generator phase, on this earlier run's teacher (its model.pt)",
    )
    ap.add_argument("--max-test", type=int, default=None, help="score at most this many frames")
    ap.add_argument("--no-uncapped", action="store_true", help="skip the table with no GT cap")
    ap.add_argument(
        "--stages",
        choices=("pdc", "mean"),
        default=None,
        help="also break this composition's PPG chain down stage by stage (test frames)",
    )
    ap.add_argument(
        "--depth-bias", action="store_true", help="also the bias by ground-truth depth band"
    )
    ap.add_argument(
        "--pose-scale",
        action="store_true",
        help="also the pose network's translation against the true path (training frames)",
    )
    args = ap.parse_args()
    train_seeds, test_seeds = _seeds(args.train_seeds), _seeds(args.test_seeds)
    if set(train_seeds) & set(test_seeds):
        raise SystemExit("bench_lead: a seed cannot be both a train and a test seed")
    ds = args.ds or args.work / "ds_bench"
    run = args.run or args.work / f"run_{args.preset}"

    import torch

    from dataset.store import DatasetReader
    from model.checkpoints import config_differences, latest_checkpoint, stored_config
    from model.config import RESUME_FREE_KEYS, eval_config, merge_settings, train_config
    from model.data import SubsetSource, with_neighbours
    from model.evaluate import evaluate, write_outputs
    from model.inference import load_checkpoint
    from model.train import train

    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"bench_lead: {time.strftime('%H:%M:%S')} preset {args.preset}", flush=True)
    calib = set(test_seeds) | (set(train_seeds) if args.calibrate_train else set())
    caps = prepare_captures(args.caps, train_seeds + test_seeds, calib, args.work)
    t0 = time.perf_counter()
    if not args.no_build:
        _sh(
            [str(BIN / "lead-build-dataset"), *map(str, caps), "--out", str(ds),
             "--workers", str(args.workers)],
            args.work / "logs" / "build.log",
        )  # fmt: skip
    print(f"  dataset {ds} ready ({time.perf_counter() - t0:.0f} s)", flush=True)
    train_caps = {f"s{s}" for s in train_seeds}
    test_caps = {f"s{s}" for s in test_seeds}
    train_src = with_neighbours(
        subset(DatasetReader(ds, "train"), lambda r: r.source.capture in train_caps)
    )
    test_src = subset(DatasetReader(ds, "test"), lambda r: r.source.capture in test_caps)
    if args.test_stride > 1:  # a station's frames are near-duplicates (the vehicle stands)
        test_src = SubsetSource(test_src, list(range(0, len(test_src), args.test_stride)))
    print(
        f"  train frames {len(train_src)} (seeds {train_seeds}); "
        f"test frames {len(test_src)} (held-out seeds {test_seeds})",
        flush=True,
    )
    if len(test_src) < args.min_test_frames:
        raise SystemExit(
            f"bench_lead: only {len(test_src)} test frames (< {args.min_test_frames}); "
            "add held-out seeds with --test-seeds"
        )
    overrides = _parse_set(args.set)
    if args.config_json:
        overrides = merge_settings(overrides, json.loads(args.config_json))
    if args.threads:
        overrides.setdefault("threads", args.threads)
    cfg = train_config(args.preset, overrides)
    wall = cpu = None
    if not args.eval_only:
        resume = latest_checkpoint(run) is not None
        if resume and (run / "config.json").exists():
            saved = stored_config(json.loads((run / "config.json").read_text()), str(run))
            differ = config_differences(cfg, saved, RESUME_FREE_KEYS)
            if differ:
                raise SystemExit(
                    f"bench_lead: {run} holds a run of another config ({differ}); pick --run"
                )
        total = cfg.optim.teacher_steps + cfg.optim.generator_steps
        last = [time.perf_counter()]

        def tick(p) -> None:
            now = time.perf_counter()
            if p.step % 50 == 0 or p.step == total or now - last[0] > 120:
                last[0] = now
                losses = " ".join(f"{k}={v:.4g}" for k, v in p.losses.items())
                print(f"  [{time.strftime('%H:%M:%S')}] {p.phase} {p.step}/{total} {losses}",
                      flush=True)  # fmt: skip

        print(
            f"  training {run} ({total} steps, {cfg.data.height}x{cfg.data.width}, "
            f"{torch.get_num_threads()} threads{', resumed' if resume else ''})",
            flush=True,
        )
        w0, c0 = time.perf_counter(), time.process_time()
        train(cfg, train_src, run, resume=resume, callback=tick, teacher_from=args.from_teacher)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        (run / "bench_time.json").write_text(json.dumps({"wall_s": wall, "cpu_s": cpu}) + "\n")
    elif (run / "bench_time.json").exists():
        t = json.loads((run / "bench_time.json").read_text())
        wall, cpu = t["wall_s"], t["cpu_s"]
    model = load_checkpoint(run / "model.pt")
    ecfg = eval_config({"max_samples": args.max_test, "n_panels": 4})
    e0, c0 = time.perf_counter(), time.process_time()
    result = evaluate(model, test_src, ecfg, out_dir=run / "eval")
    write_outputs(result, run / "eval")
    print(f"  evaluated {result.n_images} frames in {time.perf_counter() - e0:.0f} s wall, "
          f"{time.process_time() - c0:.0f} s CPU; tables in {run / 'eval'}")  # fmt: skip
    print(
        f"  ground truth scored: {ecfg.min_depth:g} to {ecfg.max_gt_depth:g} m (lead-eval's default)"
    )
    print_table(result.table, "outside", "Region: only pixels outside the partial-depth input")
    print_table(result.table, "all", "Region: all valid ground truth")
    print_by_distance(result.by_distance)
    if not args.no_uncapped:
        # For information: the same table scoring the ground truth beyond the cap too (hills and
        # towers to 1.4 km that no signal of the rig reaches; see EvalConfig.max_gt_depth).
        ucfg = eval_config({"max_samples": args.max_test, "n_panels": 0, "max_gt_depth": None})
        uncapped = evaluate(model, test_src, ucfg)
        write_outputs(uncapped, run / "eval_uncapped")
        print_table(uncapped.table, "outside", "No cap (information): outside the input")
    if wall is not None and cpu is not None:
        load = os.getloadavg()[0]
        print(
            f"\ntrain time: {wall / 60:.1f} min wall, {cpu / 60:.1f} min CPU "
            f"({cfg.threads or torch.get_num_threads()} threads; load average now {load:.2f})"
        )
        if (run / "teacher.json").exists():
            src = json.loads((run / "teacher.json").read_text())["source"]
            print(f"  (the generator phase only: the teacher came from {src})")
    o = result.table
    t, ip, f = (o[k]["outside"]["all"] for k in (TEACHER_P, IPB, FULL))
    print(f"peers (RMSE outside the input): MonoDepth2-P {t['rmse']:.3f} m, IP-Basic "
          f"{ip['rmse']:.3f} m; full model {f['rmse']:.3f} m = {f['rmse'] / t['rmse']:.3f} x "
          f"MonoDepth2-P, {f['rmse'] / ip['rmse']:.3f} x IP-Basic")  # fmt: skip
    if FULL_KEPT in result.table:
        k = result.table[FULL_KEPT]["outside"]["all"]
        print(f"      full model + keep {k['rmse']:.3f} m = {k['rmse'] / t['rmse']:.3f} x "
              f"MonoDepth2-P, {k['rmse'] / ip['rmse']:.3f} x IP-Basic")  # fmt: skip
    checks = criteria(result.table)
    print("\ncriteria (range bin all; baselines outside the input, ablation over all valid GT):")
    for name, ok, detail in checks:
        print(f"  {'PASS' if ok else 'FAIL'}  {name:<50} {detail}")
    print("reported, not required:")
    for name, ok, detail in reported(result.table):
        print(f"  {'holds' if ok else 'fails'} {name:<50} {detail}")
    print_comparisons(result.comparisons)
    diagnostics(args, model, test_src, train_src)
    ok = all(c[1] for c in checks)
    print(f"\nbench_lead: {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
