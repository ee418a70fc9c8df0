"""Model speed: training images/s (teacher and generator phases) and inference ms per frame
(teacher alone, and the full STN+PPG+PDC with its stages x samples), on CPU or CUDA, wall and
CPU time. The peer is IP-Basic + global fill on the same frame (ms per frame), printed beside
the full model's as a ratio. The frames are made up here (smooth random images, a partial depth
in a centre box like the Tele-15's footprint): nothing is read from disk.

    .venv/bin/python bench/bench_model.py [--preset cpu] [--steps 5] [--threads 2] [--device cpu]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable


def measure(fn: Callable[[], object], n: int, sync: Callable[[], None]) -> tuple[float, float]:
    """(wall, CPU) seconds per call of `fn`, over n calls after one warm-up call."""
    fn()
    sync()
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(n):
        fn()
    sync()
    return (time.perf_counter() - wall) / n, (time.process_time() - cpu) / n


def synthetic_batch(height: int, width: int, batch: int, seed: int = 0):
    """A `model.data.Batch` of smooth random frames t-1, t, t+1, a partial depth (metres) in a
    centre box of 35 % of each side, 0.6 m driven between frames."""
    import torch
    import torch.nn.functional as F

    from model.data import Batch

    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(batch * 3, 3, max(2, height // 8), max(2, width // 8), generator=g)
    frames = F.interpolate(coarse, size=(height, width), mode="bilinear", align_corners=False)
    frames = frames.view(batch, 3, 3, height, width)
    partial = torch.zeros(batch, 1, height, width)
    bh, bw = int(height * 0.35), int(width * 0.35)
    y0, x0 = (height - bh) // 2, (width - bw) // 2
    partial[..., y0 : y0 + bh, x0 : x0 + bw] = 5 + 75 * torch.rand(batch, 1, bh, bw, generator=g)
    f = 0.9 * width
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    return Batch(
        frames=frames,
        frames_aug=frames.clone(),
        partial=partial,
        gt=partial.clone(),
        K=K.expand(batch, 3, 3).clone(),
        index=torch.arange(batch),
        travel=torch.full((batch, 2), 0.6),
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu", choices=["tiny", "cpu", "paper"])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    args = ap.parse_args()

    import torch

    from model.baselines import ip_basic_extend
    from model.config import train_config
    from model.distributed import autocast, setup_distributed
    from model.inference import LoadedModel, predict_network
    from model.networks import LeadModels, start_generator
    from model.optimisers import Optimisers
    from model.train import train_step

    if args.threads:
        torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    cfg = train_config(args.preset, {"device": args.device})
    dist = setup_distributed(cfg.device)
    dev = dist.device
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    h, w, b = cfg.data.height, cfg.data.width, cfg.data.batch_size
    batch = synthetic_batch(h, w, b).to(dev)
    torch.manual_seed(0)
    models = LeadModels(cfg).to(dev)
    opts = Optimisers(models, cfg, dev)
    T = cfg.optim.teacher_steps
    t_teacher = measure(lambda: train_step(models, opts, batch, cfg, dist, 0), args.steps, sync)
    start_generator(models)
    t_gen = measure(lambda: train_step(models, opts, batch, cfg, dist, T), args.steps, sync)
    models.eval()
    loaded = LoadedModel(cfg, models.teacher, models.generator, models.pose, dev, 0)
    rgb, part = batch.image[:1], batch.partial[:1]

    def teacher_only() -> None:
        with torch.no_grad(), autocast(dev, cfg.amp):
            models.teacher(rgb, part)

    def full() -> None:
        with autocast(dev, cfg.amp):
            predict_network(loaded, rgb, part, ("pdc",))

    t_inf_teacher = measure(teacher_only, args.steps, sync)
    t_inf_full = measure(full, args.steps, sync)
    partial = part[0, 0].cpu().numpy()
    t_ip = measure(lambda: ip_basic_extend(partial), max(args.steps, 10), lambda: None)
    where = (
        torch.cuda.get_device_name(dev)
        if dev.type == "cuda"
        else f"CPU, {torch.get_num_threads()} threads"
    )
    m = cfg.model

    def ms(t: tuple[float, float]) -> str:
        return f"{t[0] * 1000:8.1f} ms wall {t[1] * 1000:8.1f} ms CPU"

    print(
        f"bench_model: preset {args.preset}, {h}x{w}, batch {b}, "
        f"ResNet-{m.encoder_layers} width {m.encoder_width}, {where}"
    )
    print(f"  train teacher    {b / t_teacher[0]:8.2f} images/s   per step {ms(t_teacher)}")
    print(
        f"  train generator  {b / t_gen[0]:8.2f} images/s   per step {ms(t_gen)} "
        f"({m.n_stages} stages)"
    )
    print(f"  infer teacher    per frame {ms(t_inf_teacher)}")
    print(
        f"  infer full       per frame {ms(t_inf_full)} "
        f"({m.n_stages} stages x {m.n_samples} samples)"
    )
    print(f"  peer: IP-Basic + global fill per frame {ms(t_ip)}")
    print(
        f"  full model / IP-Basic = {t_inf_full[0] / t_ip[0]:.1f}x wall, "
        f"{t_inf_full[1] / t_ip[1]:.1f}x CPU"
    )
    total = cfg.optim.teacher_steps * t_teacher[0] + cfg.optim.generator_steps * t_gen[0]
    print(
        f"  preset's {cfg.optim.teacher_steps}+{cfg.optim.generator_steps} steps at this rate: "
        f"{total / 60:.1f} min wall"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
