"""Training: the teacher phase (STN + pose network, paper §3.2 and Eq. L_t), then the generator
phase (PPG with its per-stage discriminators, Eq. L_s and L_GAN).

`train(cfg, source, out_dir)` is a loop over global steps 0 .. teacher_steps + generator_steps.
Every `checkpoint_every` steps it writes a training checkpoint (`model.checkpoints`), so a killed
run resumes exactly where its last checkpoint left off: the batches depend on the step alone
(`model.data.StepBatches`). The end writes `out_dir/model.pt` for `lead-eval` and
`model.inference.load_checkpoint`.

`teacher_from` starts a run at the generator phase with the teacher and pose network of an
earlier run, so generator settings can be tuned without training the teacher again. Only the
generator phase's settings (`model.config.GENERATOR_PHASE_KEYS`) may differ from the earlier
run's, so the new run's config.json still states how its teacher was trained; RUN/teacher.json
records where it came from. Its generator phase sees the same batches as a full run's but draws
its own dropout, crops and augmentation.

Devices: CPU by default (`device: auto` takes CUDA when present, with bf16/fp16 autocast when
`amp`); several GPUs under torchrun (`model.distributed`).
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from model.checkpoints import (
    checkpoint_dir,
    latest_checkpoint,
    model_state,
    save_atomic,
    save_checkpoint,
    start_run,
)
from model.config import TrainConfig
from model.data import (
    Batch,
    FrameDataset,
    SampleSource,
    StepBatches,
    make_loader,
    with_neighbours,
    worker_errors,
)
from model.distributed import Dist, autocast, end_distributed, setup_distributed
from model.networks import LeadModels, start_generator
from model.objectives import discriminator_losses, generator_losses, teacher_losses
from model.optimisers import Optimisers, optimiser_step, set_lr
from rig.files import NewEntries, OutputError, atomic_write


@dataclass(frozen=True)
class StepReport:
    """What the training loop reports after each step (the CLI draws a progress bar from it)."""

    phase: str  # "teacher" or "generator"
    step: int  # global step just finished, 1-based
    total: int  # teacher_steps + generator_steps
    losses: dict[str, float]


class LossLog:
    """losses.jsonl always; TensorBoard too when the tensorboard package is installed.

    `start`: the step a resumed run continues from. The steps a killed run logged after its
    last checkpoint are logged again by the resumed one, so they are dropped first (from
    losses.jsonl; TensorBoard purges them itself)."""

    def __init__(self, out_dir: Path, start: int = 0) -> None:
        self.path = Path(out_dir) / "losses.jsonl"
        if start > 0 and self.path.is_file():
            kept = [line for line in self.path.read_text().splitlines(keepends=True)
                    if _logged_step(line) <= start]  # fmt: skip
            atomic_write(self.path, "".join(kept).encode(), fsync=False)
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard is an optional dependency
            self.tb = None
        else:
            purge = {"purge_step": start + 1} if start > 0 else {}
            self.tb = SummaryWriter(str(Path(out_dir) / "tensorboard"), **purge)

    def log(self, phase: str, step: int, losses: dict[str, float]) -> None:
        try:
            with self.path.open("a") as f:
                f.write(json.dumps({"phase": phase, "step": step, **losses}) + "\n")
        except OSError as err:
            raise OutputError.of(self.path, err) from err
        if self.tb is not None:
            for k, v in losses.items():
                self.tb.add_scalar(f"{phase}/{k}", v, step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _logged_step(line: str) -> float:
    """The step of a losses.jsonl line; infinity for a line that is not one (a torn tail)."""
    try:
        return int(json.loads(line)["step"])
    except (ValueError, KeyError, TypeError):
        return float("inf")


def train(
    cfg: TrainConfig,
    source: SampleSource,
    out_dir: Path | str,
    resume: bool = False,
    callback: Callable[[StepReport], None] | None = None,
    stop_after: int | None = None,
    teacher_from: Path | str | None = None,
) -> Path:
    """Train the teacher, then the generator; returns the path of `out_dir/model.pt`.

    resume: continue from the latest checkpoint in out_dir (its config must equal `cfg` but for
    `RESUME_FREE_KEYS`; config.json then states the new values);
    without it, an out_dir that already holds checkpoints is an error (nothing is overwritten).
    stop_after: end after this global step (checkpointing it), as if killed; for tests and
    staged runs. Returns the last checkpoint's path then.
    teacher_from: start at the generator phase with this checkpoint's teacher and pose network
    (`model.checkpoints.load_teacher`); a resumed run continues from its checkpoints instead (or,
    killed before its first one, from the teacher its teacher.json names).
    """
    out_dir = Path(out_dir)
    dist = setup_distributed(cfg.device)
    # A run refused before its first checkpoint (a bad sample, a full disk) leaves out_dir as
    # it found it; from the first checkpoint on, its files are kept for --resume.
    guard = NewEntries(out_dir) if dist.rank == 0 else None
    log: LossLog | None = None
    try:
        with guard or contextlib.nullcontext():
            seed_torch(cfg)
            models = LeadModels(cfg).to(dist.device)
            opts = Optimisers(models, cfg, dist.device)
            start = start_run(out_dir, models, opts, cfg, dist.device, resume, teacher_from)
            if dist.rank == 0:
                write_run_files(out_dir, cfg, start.teacher_record)
                log = LossLog(out_dir, start.step if resume else 0)
            return _train_loop(cfg, source, out_dir, models, opts, start.step, stop_after,
                               callback, dist, log, guard)  # fmt: skip
    finally:
        if log is not None:
            log.close()
        end_distributed(dist)


def _train_loop(
    cfg: TrainConfig,
    source: SampleSource,
    out_dir: Path,
    models: LeadModels,
    opts: Optimisers,
    start: int,
    stop_after: int | None,
    callback: Callable[[StepReport], None] | None,
    dist: Dist,
    log: LossLog | None,
    guard: NewEntries | None,
) -> Path:
    """The steps start .. end of `train` (checkpoints, the loss log, model.pt at the end)."""
    total = cfg.optim.teacher_steps + cfg.optim.generator_steps
    end = total if stop_after is None else min(total, stop_after)
    batches = training_batches(cfg, source, start, end, dist)
    step = start
    for batch in worker_errors(batches):
        if step == cfg.optim.teacher_steps:
            start_generator(models)
        phase, losses = train_step(
            models, opts, batch.to(dist.device, non_blocking=True), cfg, dist, step
        )
        step += 1
        if log is not None and (step % cfg.log_every == 0 or step == end):
            log.log(phase, step, losses)
        if dist.rank == 0 and (step % cfg.checkpoint_every == 0 or step == end):
            save_checkpoint(out_dir, models, opts, cfg, step, dist.device)
            if guard is not None:
                guard.keep()
        if callback is not None and dist.rank == 0:
            callback(StepReport(phase, step, total, losses))
    if step < total:
        return latest_checkpoint(out_dir) or out_dir
    return write_model(out_dir, models, cfg, step, dist)


def seed_torch(cfg: TrainConfig) -> None:
    """torch's threads and global seed for a run."""
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    # From-scratch networks produce denormal floats that slow CPU kernels many times over.
    torch.set_flush_denormal(True)
    torch.manual_seed(cfg.seed)


def write_run_files(out_dir: Path, cfg: TrainConfig, teacher_record: dict | None) -> None:
    """The checkpoint folder, config.json and, for a run on an earlier teacher, teacher.json."""
    checkpoint_dir(out_dir).mkdir(parents=True, exist_ok=True)
    if teacher_record is not None:
        text = json.dumps(teacher_record, indent=2) + "\n"
        atomic_write(out_dir / "teacher.json", text.encode())
    text = json.dumps(cfg.model_dump(mode="json"), indent=2) + "\n"
    atomic_write(out_dir / "config.json", text.encode())


def training_batches(
    cfg: TrainConfig, source: SampleSource, start: int, end: int, dist: Dist
) -> torch.utils.data.DataLoader:
    """This process's batches of global steps start..end-1."""
    # Self-supervision needs t-1 and t+1: a drive's first and last frames are left out.
    dataset = FrameDataset(
        with_neighbours(source), cfg.data.height, cfg.data.width, cfg.data.augment
    )
    batches = StepBatches(
        len(dataset), cfg.data.batch_size, cfg.seed, start, end, dist.rank, dist.world
    )
    return make_loader(dataset, batches, cfg.data.num_workers)


def train_step(
    models: LeadModels,
    opts: Optimisers,
    batch: Batch,
    cfg: TrainConfig,
    dist: Dist,
    step: int,
) -> tuple[str, dict[str, float]]:
    """One optimiser step of global step `step` (0-based) -> (its phase, its loss terms).
    Auto-masking applies from `extensions.loss.automask_after` on."""
    automask = cfg.loss.automask and step >= cfg.extensions.loss.automask_after
    t_steps, g_steps = cfg.optim.teacher_steps, cfg.optim.generator_steps
    if step < t_steps:
        models.teacher.train()
        models.pose.train()
        set_lr(opts.teacher, cfg.optim.lr, step, t_steps, cfg)
        with autocast(dist.device, cfg.amp):
            loss, logs = teacher_losses(models, batch, cfg, automask)
        params = nn.ModuleList([models.teacher, models.pose])
        optimiser_step(loss, opts.teacher, opts.scalers["teacher"], params, dist.world)
        return "teacher", logs
    models.teacher.eval()
    models.pose.eval()
    models.generator.train()
    g_step = step - t_steps
    set_lr(opts.generator, cfg.optim.lr, g_step, g_steps, cfg)
    set_lr(opts.disc, cfg.optim.disc_lr, g_step, g_steps, cfg)
    with autocast(dist.device, cfg.amp):
        loss, logs, pairs = generator_losses(models, batch, cfg, automask)
    optimiser_step(loss, opts.generator, opts.scalers["generator"], models.generator, dist.world)
    with autocast(dist.device, cfg.amp):
        d_loss = discriminator_losses(models, pairs, cfg)
    optimiser_step(d_loss, opts.disc, opts.scalers["disc"], models.discs, dist.world)
    logs["disc"] = float(d_loss.detach())
    return "generator", logs


def write_model(out_dir: Path, models: LeadModels, cfg: TrainConfig, step: int, dist: Dist) -> Path:
    """out_dir/model.pt, written by rank 0 (no rank returns before it exists)."""
    final = out_dir / "model.pt"
    if dist.rank == 0:
        save_atomic(model_state(models, cfg, step), final)
    if dist.world > 1:
        torch.distributed.barrier()
    return final
