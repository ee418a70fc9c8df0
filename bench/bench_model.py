"""Model throughput: training images/s (teacher and generator phases) and inference ms per frame
(teacher alone, and the full STN+PPG+PDC with its 5 stages x N samples), on CPU and on CUDA when
present. The peer figure is IP-Basic + global fill on the same frames (ms per frame), printed as
a ratio. Synthetic frames (tests/model/synthetic.py): nothing is read from disk.

    .venv/bin/python bench/bench_model.py [--preset cpu] [--steps 5] [--threads 2] [--device cpu]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _time(fn, n: int, sync) -> float:
    fn()  # warm-up
    sync()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    sync()
    return (time.perf_counter() - t) / n


def main() -> int:
    import numpy as np
    import torch

    from model.baselines import ip_basic_extend
    from model.config import train_config
    from model.data import FrameDataset, StepBatches, make_loader
    from model.inference import LoadedModel, predict_network, to_network
    from model.train import (
        LeadModels,
        Optimisers,
        _autocast,
        _step,
        setup_distributed,
        start_generator,
    )
    from tests.model.synthetic import SynthSource

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu", choices=["tiny", "cpu", "paper"])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    cfg = train_config(args.preset, {"device": args.device})
    dist = setup_distributed(cfg.device)
    dev = dist.device
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    h, w, b = cfg.data.height, cfg.data.width, cfg.data.batch_size
    src = SynthSource(list(range(b)), frames=2, height=h, width=w)
    ds = FrameDataset(src, h, w, augment=True)
    batch = next(iter(make_loader(ds, StepBatches(len(ds), b, 0, 0, 1), 0))).to(dev)
    torch.manual_seed(0)
    models = LeadModels(cfg).to(dev)
    opts = Optimisers(models, cfg, dev)
    T = cfg.optim.teacher_steps
    t_teacher = _time(
        lambda: _step(models, opts, batch, cfg, dist, "teacher", 0, T, 1), args.steps, sync
    )
    start_generator(models)
    t_gen = _time(
        lambda: _step(models, opts, batch, cfg, dist, "generator", T, T, 1), args.steps, sync
    )
    models.eval()
    loaded = LoadedModel(cfg, models.teacher, models.generator, models.pose, dev, 0)
    s = src.sample(0)
    rgb, part = to_network(loaded, s.image, s.partial_depth)

    def teacher_only():
        with torch.no_grad(), _autocast(dev, cfg.amp):
            models.teacher(rgb, part)

    def full():
        with _autocast(dev, cfg.amp):
            predict_network(loaded, rgb, part, ("pdc",))

    t_inf_teacher = _time(teacher_only, args.steps, sync)
    t_inf_full = _time(full, args.steps, sync)
    partial = np.asarray(s.partial_depth)
    t_ip = _time(lambda: ip_basic_extend(partial), max(args.steps, 10), lambda: None)
    where = (
        torch.cuda.get_device_name(dev)
        if dev.type == "cuda"
        else f"CPU, {torch.get_num_threads()} threads"
    )
    m = cfg.model
    print(
        f"bench_model: preset {args.preset}, {h}x{w}, batch {b}, ResNet-{m.encoder_layers} width {m.encoder_width}, {where}"
    )
    print(f"  train teacher    {b / t_teacher:8.2f} images/s   ({t_teacher * 1000:8.1f} ms/step)")
    print(
        f"  train generator  {b / t_gen:8.2f} images/s   ({t_gen * 1000:8.1f} ms/step, {m.n_stages} stages)"
    )
    print(f"  infer teacher    {t_inf_teacher * 1000:8.1f} ms/frame")
    print(
        f"  infer full       {t_inf_full * 1000:8.1f} ms/frame  ({m.n_stages} stages x {m.n_samples} samples)"
    )
    print(
        f"  peer: IP-Basic + global fill {t_ip * 1000:.1f} ms/frame; full model / IP-Basic = {t_inf_full / t_ip:.1f}x"
    )
    total = cfg.optim.teacher_steps * t_teacher + cfg.optim.generator_steps * t_gen
    print(
        f"  preset's {cfg.optim.teacher_steps}+{cfg.optim.generator_steps} steps at this rate: {total / 60:.1f} min"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
