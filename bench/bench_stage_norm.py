"""Give a trained run's generator per-stage BatchNorm statistics (`model.stage_norm`) and write
the result as a new run folder that `bench_lead.py --eval-only --run OUT` scores.

    .venv/bin/python bench/bench_stage_norm.py RUN/model.pt DS --out OUT [--batches 100]
        [--train-seeds 2,3,4,5,6,8] [--threads 2]

The weights are the run's; only the generator's BatchNorm running statistics are gathered
again, per stage, by `model.train.calibrate_stage_norm` over --batches batches of the training
split of the training seeds' captures (the generator phase's own forwards, no gradient). A run
trained with `model.stage_norm` keeps such statistics as moving averages already; this is for
runs trained before it, so the same weights are scored with and without per-stage statistics.
Prints, per stage, the mean over the generator's BatchNorm channels of |stage mean - shared
mean| / shared std: how far each stage's statistics lie from the shared ones.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path, help="a lead-train model.pt")
    ap.add_argument("dataset", type=Path, help="the lead-build-dataset folder it trained on")
    ap.add_argument("--out", type=Path, required=True, help="the new run folder")
    ap.add_argument("--batches", type=int, default=100)
    ap.add_argument("--train-seeds", default="2,3,4,5,6,8")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if args.batches < 1:
        raise SystemExit(f"bench_stage_norm: --batches must be >= 1, got {args.batches}")
    if (args.out / "model.pt").exists():
        raise SystemExit(f"bench_stage_norm: {args.out / 'model.pt'} exists; pick another --out")

    import torch
    from rich.progress import Progress

    from dataset.store import DatasetReader
    from model.config import TrainConfig
    from model.data import SubsetSource
    from model.stagenorm import StageBatchNorm2d, copy_running_to_stages
    from model.train import LeadModels, calibrate_stage_norm, load_state, model_state, save_atomic
    from rig.errors import LeadError

    torch.set_num_threads(args.threads)
    try:
        state = load_state(args.checkpoint)
        reader = DatasetReader(args.dataset, state["config"]["data"]["split"])
    except (LeadError, OSError, KeyError) as err:
        raise SystemExit(f"bench_stage_norm: {err}") from None
    if state.get("kind") != "model":
        raise SystemExit(f"bench_stage_norm: {args.checkpoint} is not a model.pt")
    data = dict(state["config"])
    data["model"] = {**data["model"], "stage_norm": True}
    cfg = TrainConfig.model_validate(data)
    models = LeadModels(cfg)
    for name in ("teacher", "pose"):
        getattr(models, name).load_state_dict(state["models"][name])
    weights = state["models"]["generator"]
    missing, unexpected = models.generator.load_state_dict(weights, strict=False)
    if unexpected or any("stage_" not in k for k in missing):
        raise SystemExit(f"bench_stage_norm: {args.checkpoint}: generator weights do not fit")
    if not any("stage_" in k for k in weights):  # trained without: start from the shared stats
        copy_running_to_stages(models.generator)

    caps = {f"s{s.strip()}" for s in args.train_seeds.split(",") if s.strip()}
    keep = [i for i, r in enumerate(reader.records) if r.source.capture in caps]
    if not keep:
        raise SystemExit(f"bench_stage_norm: no {cfg.data.split} frame of captures {sorted(caps)}")
    t0 = time.perf_counter()
    with Progress(transient=True) as bar:
        task = bar.add_task("calibrating", total=args.batches)
        calibrate_stage_norm(
            models,
            SubsetSource(reader, keep),
            cfg,
            args.batches,
            callback=lambda done, total: bar.update(task, completed=done),
        )
    wall = time.perf_counter() - t0
    print(f"{args.checkpoint}: {args.batches} batches of {len(keep)} frames in {wall:.0f} s")
    print("stage  mean |stage mean - shared mean| / shared std over the BatchNorm channels")
    norms = [m for m in models.generator.modules() if isinstance(m, StageBatchNorm2d)]
    for i in range(cfg.model.n_stages):
        d = [
            ((m.stage_mean[i] - m.running_mean).abs() / (m.running_var + m.eps).sqrt()).mean()
            for m in norms
        ]
        print(f"{i + 1:5d}  {float(torch.stack(d).mean()):.3f}")
    args.out.mkdir(parents=True, exist_ok=True)
    save_atomic(model_state(models, cfg, int(state["step"])), args.out / "model.pt")
    (args.out / "config.json").write_text(json.dumps(cfg.model_dump(mode="json"), indent=2) + "\n")
    src_time = args.checkpoint.parent / "bench_time.json"
    if src_time.exists():  # the training time is the source run's
        shutil.copy(src_time, args.out / "bench_time.json")
    print(f"wrote {args.out / 'model.pt'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
