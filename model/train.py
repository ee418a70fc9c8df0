"""Training: the teacher phase (STN + pose network, paper §3.2 and Eq. L_t), then the generator
phase (PPG with its per-stage discriminators, Eq. L_s and L_GAN).

`train(cfg, source, out_dir)` is a plain loop over global steps 0 .. teacher_steps +
generator_steps. Every `checkpoint_every` steps it writes `out_dir/checkpoints/step_NNNNNNN.pt`
(all weights, optimiser states, the step, torch's RNG states and the resolved config), so a
killed run resumes exactly where its last checkpoint left off; the batches depend on the step
alone (`model.data.StepBatches`). The end writes `out_dir/model.pt` (weights + config) for
`lead-eval` and `model.inference.load_checkpoint`. Checkpoints load with weights_only=True.

`teacher_from` starts a run at the generator phase with the teacher and pose network of an
earlier run (`load_teacher`), so generator settings can be tuned without training the teacher
again (on the `cpu` preset the teacher phase is about half of a run). Only the generator phase's
settings (`GENERATOR_PHASE_KEYS`) may differ from the earlier run's, so the new run's
config.json still states how its teacher was trained; RUN/teacher.json records where it came
from. Its generator phase sees the same batches as a full run's but draws its own dropout,
crops and augmentation.

Devices: CPU by default (`device: auto` takes CUDA when present, with bf16/fp16 autocast when
`amp`). Several GPUs: launch with `torchrun --nproc_per_node N`; each process reads RANK,
WORLD_SIZE and LOCAL_RANK, takes its share of every step's items, and gradients are averaged
with `torch.distributed.all_reduce` after each backward (the generator runs five stage forwards
and the discriminators two per step before one backward, which DistributedDataParallel's
one-forward-one-backward hooks do not cover). Only rank 0 writes.
"""

from __future__ import annotations

import io
import json
import math
import os
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from model.config import TrainConfig
from model.data import FrameDataset, SampleSource, StepBatches, make_loader, with_neighbours
from model.errors import ModelError
from model.geometry import warp
from model.losses import (
    discriminator_loss,
    generator_adversarial_loss,
    min_reprojection,
    partial_depth_loss,
    pseudo_depth_loss,
    smoothness,
    travel_loss,
)
from model.pose import PoseNet, pose_matrices, relative_poses
from model.ppg import (
    Discriminator,
    crop,
    discriminator_augment,
    keep_measured,
    median_ratio_mix,
    offsets,
    pad_into,
    partial_bbox,
    relative_boxes,
    stage_boxes,
    teacher_scale,
)
from model.stagenorm import copy_running_to_stages, restart_stage_averages, set_stage, stage_norm
from model.stn import DepthNet
from rig.files import atomic_write
from rig.settings import validate

CHECKPOINT_FORMAT = 1

# The settings that only the generator phase reads (and the run's machinery): a run started from
# an earlier run's teacher (`train(teacher_from=...)`) may change these and nothing else.
GENERATOR_PHASE_KEYS = frozenset(
    {
        "device",
        "amp",
        "threads",
        "checkpoint_every",
        "keep_checkpoints",
        "log_every",
        "data.num_workers",
        "model.dropout",
        "model.n_stages",
        "model.n_samples",
        "model.pdc_lambda",
        "model.mix_support",
        "model.keep_measured",
        "model.generator_full_res_skip",
        "model.generator_return_mask",
        "model.stage_norm",
        "model.disc_width",
        "loss.gen_part_input_keep",
        "loss.w_peg",
        "loss.peg_scale_pose",
        "loss.w_pseudo",
        "loss.w_gen_part",
        "loss.pseudo_ssim_weight",
        "loss.w_gan",
        "loss.disc_depth_scale",
        "loss.disc_size_scale",
        "optim.disc_lr",
        "optim.generator_steps",
    }
)


# The settings of the machine and of the run's bookkeeping, which do not change what a step
# computes: a killed run may resume with other values (more threads, another loader, a GPU).
RESUME_FREE_KEYS = frozenset(
    {"device", "threads", "data.num_workers", "log_every", "checkpoint_every", "keep_checkpoints"}
)


class LeadModels(nn.Module):
    """All trained networks: teacher (STN), pose, generator (PPG) and one discriminator per stage."""

    def __init__(self, cfg: TrainConfig) -> None:
        super().__init__()
        m = cfg.model
        common = {
            "num_layers": m.encoder_layers,
            "width": m.encoder_width,
            "stem_channels": m.stem_channels,
            "decoder_channels": tuple(m.decoder_channels),
            "scales": tuple(m.scales),
            "min_depth": m.min_depth,
            "max_depth": m.max_depth,
            "init_depth": m.init_depth,
        }
        self.teacher = DepthNet(**common, dropout=0.0, full_res_skip=m.teacher_full_res_skip)
        self.generator = DepthNet(
            **common, dropout=m.dropout, full_res_skip=m.generator_full_res_skip
        )
        if m.stage_norm:
            stage_norm(self.generator, m.n_stages)
        self.pose = PoseNet(
            m.pose_layers, width=m.pose_width, translation_scale=m.pose_translation_scale
        )
        self.discs = nn.ModuleList(
            [Discriminator(m.disc_width, m.min_depth, m.max_depth) for _ in range(m.n_stages)]
        )


@dataclass(frozen=True)
class Progress:
    """What the training loop reports after each step (the CLI draws a progress bar from it)."""

    phase: str  # "teacher" or "generator"
    step: int  # global step just finished, 1-based
    total: int  # teacher_steps + generator_steps
    losses: dict[str, float]


@dataclass(frozen=True)
class Dist:
    rank: int
    world: int
    device: torch.device
    owns_group: bool = False  # this call joined the process group (and leaves it at the end)


def setup_distributed(device_pref: str) -> Dist:
    """The process's rank and device; joins the process group when torchrun launched it."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device_pref == "cuda" and not torch.cuda.is_available():
        raise ModelError("device 'cuda' was asked for but torch sees no CUDA device")
    use_cuda = device_pref == "cuda" or (device_pref == "auto" and torch.cuda.is_available())
    device = torch.device(f"cuda:{local}") if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(device)
    owns = world > 1 and not torch.distributed.is_initialized()
    if owns:
        torch.distributed.init_process_group(backend="nccl" if use_cuda else "gloo")
    return Dist(rank=rank, world=world, device=device, owns_group=owns)


def average_gradients(module: nn.Module, world: int) -> None:
    """Mean of every parameter gradient over the processes (one flat all-reduce)."""
    if world <= 1:
        return
    grads = [p.grad for p in module.parameters() if p.grad is not None]
    if not grads:
        return
    flat = torch.cat([g.reshape(-1) for g in grads])
    torch.distributed.all_reduce(flat)
    flat /= world
    k = 0
    for g in grads:
        g.copy_(flat[k : k + g.numel()].view_as(g))
        k += g.numel()


def _autocast(device: torch.device, amp: bool):
    if device.type != "cuda" or not amp:
        return nullcontext()
    dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return torch.autocast("cuda", dtype=dtype)


def _floats(terms: dict) -> dict[str, float]:
    return {
        k: float(v.detach()) if isinstance(v, torch.Tensor) else float(v) for k, v in terms.items()
    }


def crop_partial_input(partial: torch.Tensor, keep: tuple[float, float]) -> torch.Tensor:
    """partial: (B, 1, H, W) metres, 0 = none -> the same with only a random box of each image's
    measured extent kept: height and width fractions drawn from U[keep] (independently), the box
    placed uniformly inside the extent (`LossConfig.part_input_keep`). Uses torch's global RNG."""
    b, _, height, width = partial.shape
    box = partial_bbox(partial > 0)
    f = torch.empty(b, 2).uniform_(*keep)
    h = (box[:, 2] * f[:, 0]).round().long().clamp_min(1)
    w = (box[:, 3] * f[:, 1]).round().long().clamp_min(1)
    y0 = box[:, 0] + ((box[:, 2] - h + 1) * torch.rand(b)).long().clamp_max(box[:, 2] - h)
    x0 = box[:, 1] + ((box[:, 3] - w + 1) * torch.rand(b)).long().clamp_max(box[:, 3] - w)
    ys, xs = torch.arange(height), torch.arange(width)
    rows = (ys[None] >= y0[:, None]) & (ys[None] < (y0 + h)[:, None])
    cols = (xs[None] >= x0[:, None]) & (xs[None] < (x0 + w)[:, None])
    mask = (rows[:, :, None] & cols[:, None, :])[:, None].to(partial.device)
    return partial * mask.to(partial.dtype)


def teacher_losses(
    models: LeadModels, batch, cfg: TrainConfig, automask: bool | None = None
) -> tuple[torch.Tensor, dict[str, float]]:
    """Paper Eq. L_t = w_pe L_pe + w_p L_part + w_s L_smooth, over the output scales.
    With `loss.part_input_keep` the teacher's input is a random crop of the partial depth
    (`crop_partial_input`) while L_part scores all of it. With `loss.w_travel` the pose
    network's translations are also held to the metres driven (`travel_loss`).

    automask: auto-masking on or off (None: the config's `automask`; `_step` turns it off before
    `automask_after`). Every scale's depth is upsampled to the input size before warping
    (Monodepth2's full-res multi-scale); the smoothness term is taken at the scale's own size with weight w_s / 2^s;
    the scale terms are averaged (w_s = 1/|scales| in Eq. L_pe).
    """
    lc = cfg.loss
    automask = lc.automask if automask is None else automask
    frames, aug = batch.frames, batch.frames_aug
    target = frames[:, 1]
    inp = batch.partial
    if lc.part_input_keep is not None:
        inp = crop_partial_input(batch.partial, lc.part_input_keep)
    depths = models.teacher(aug[:, 1], inp)
    poses = relative_poses(models.pose, aug[:, 0], aug[:, 1], aug[:, 2])
    T = pose_matrices(poses)
    size = tuple(target.shape[-2:])
    pe_sum = part_sum = smooth_sum = 0.0
    for s, d in depths.items():
        full = d if s == 0 else F.interpolate(d, size=size, mode="bilinear", align_corners=False)
        with torch.autocast(full.device.type, enabled=False):
            full32 = full.float()
            warped = [
                warp(frames[:, 0].float(), full32, batch.K, T[-1].float()),
                warp(frames[:, 2].float(), full32, batch.K, T[1].float()),
            ]
        sources = [frames[:, 0], frames[:, 2]] if automask else None
        pe, _ = min_reprojection(target, warped, sources, lc.ssim_weight)
        pe_sum = pe_sum + pe
        part_sum = part_sum + partial_depth_loss(full, batch.partial)
        img_s = target if s == 0 else F.interpolate(target, size=tuple(d.shape[-2:]), mode="area")
        smooth_sum = smooth_sum + smoothness(d, img_s) / 2**s
    n = len(depths)
    pe, part, smooth = pe_sum / n, part_sum / n, smooth_sum / n
    total = lc.w_pe * pe + lc.w_part * part + lc.w_smooth * smooth
    logs = {"loss": total, "photo": pe, "partial": part, "smooth": smooth}
    if lc.w_travel > 0:
        travel = travel_loss([poses[-1][1], poses[1][1]], batch.travel)
        total = total + lc.w_travel * travel
        logs.update(loss=total, travel=travel)
    return total, _floats(logs)


def generator_losses(
    models: LeadModels, batch, cfg: TrainConfig, automask: bool | None = None
) -> tuple[torch.Tensor, dict[str, float], list]:
    """Paper Eq. L_s = w_peg L_peg + w_pse L_pseudo + w_G L_GAN, averaged over the stages.

    Stage i (1..n): D_i^m by Eq. (1) from the previous stage's depth and the teacher's crop, one
    dropout sample D_i = G(RGB crop, D_i^m); L_peg warps the full t-1/t+1 frames with D_i and the
    pose translation scaled by s (Eq. t-hat = t s; unscaled with `loss.peg_scale_pose` off);
    L_pseudo compares D_i with s D_blur; L_GAN's generator side scores D_i on the previous
    stage's box ("the cropped depth in this stage which aligns with RGB images of the previous
    stage is regarded as the false samples"), restricted to where the previous depth is
    defined, so stage 1's fake has the same support as its real sample, the (possibly sparse)
    partial depth. The previous stage's depth is detached:
    each stage learns from its input, as at test time. With `loss.gen_part_input_keep` the
    propagation starts from a random crop of the partial depth (`crop_partial_input`) and mixes
    in the teacher's depth for that crop, while L_pseudo's target and s stay those of the whole
    partial depth. `loss.w_gen_part` adds L_part on each stage's depth against the whole partial
    depth in its crop. With `model.keep_measured` the depth passed to the next stage keeps the
    measurements of the propagation's input, as at test time (the losses score the generator's
    own output). With `model.generator_return_mask` each stage's generator is also given those
    measurements in its crop (`model.stn.encode_depth`).
    Returns (loss, logs, pairs): pairs holds, per stage, (RGB, real depth, fake depth detached)
    for the discriminator update.
    """
    lc, mc = cfg.loss, cfg.model
    automask = lc.automask if automask is None else automask
    frames, aug, K = batch.frames, batch.frames_aug, batch.K
    rgb, rgb_aug, partial = frames[:, 1], aug[:, 1], batch.partial
    with torch.no_grad():
        teacher_depth = models.teacher(rgb_aug, partial)[0].float()
        s = teacher_scale(teacher_depth, partial)
        pseudo = s.view(-1, 1, 1, 1) * teacher_depth
        T = pose_matrices(
            relative_poses(models.pose, aug[:, 0], aug[:, 1], aug[:, 2]),
            s if lc.peg_scale_pose else 1.0,
        )
        partial_in, teacher_in = partial, teacher_depth
        if lc.gen_part_input_keep is not None:
            partial_in = crop_partial_input(partial, lc.gen_part_input_keep)
            teacher_in = models.teacher(rgb_aug, partial_in)[0].float()
    boxes = stage_boxes(partial_in > 0, mc.n_stages)
    prev = crop(partial_in, boxes[0])
    peg_sum = pse_sum = adv_sum = part_sum = 0.0
    pairs = []
    for i in range(1, mc.n_stages + 1):
        b = boxes[i]
        prev_pad = pad_into(prev, boxes[i - 1], b)
        _, mixed = median_ratio_mix(
            prev_pad, crop(teacher_in, b), mc.mix_support, crop(partial_in, b)
        )
        set_stage(models.generator, i - 1)  # model.stagenorm; a no-op without it
        returns = crop(partial_in, b) if mc.generator_return_mask else None
        d_i = models.generator(crop(rgb_aug, b), mixed, returns)[0]
        off = offsets(b, device=rgb.device)
        with torch.autocast(d_i.device.type, enabled=False):
            d32 = d_i.float()
            warped = [
                warp(frames[:, 0].float(), d32, K, T[-1].float(), off),
                warp(frames[:, 2].float(), d32, K, T[1].float(), off),
            ]
        sources = [crop(frames[:, 0], b), crop(frames[:, 2], b)] if automask else None
        peg, _ = min_reprojection(crop(rgb, b), warped, sources, lc.ssim_weight)
        pse = pseudo_depth_loss(
            d_i,
            crop(pseudo, b),
            lc.pseudo_ssim_weight,
            min_depth=mc.min_depth,
            max_depth=mc.max_depth,
        )
        if lc.w_gen_part > 0:
            part_sum = part_sum + partial_depth_loss(d_i, crop(partial, b))
        rgb_prev = crop(rgb, boxes[i - 1])
        fake = crop(d_i, relative_boxes(boxes[i - 1], b)) * (prev > 0)
        fr, fd = discriminator_augment(rgb_prev, fake, lc.disc_depth_scale, lc.disc_size_scale)
        adv = generator_adversarial_loss(models.discs[i - 1](fr, fd))
        peg_sum, pse_sum, adv_sum = peg_sum + peg, pse_sum + pse, adv_sum + adv
        pairs.append((rgb_prev, prev, fake.detach()))
        prev = d_i.detach()
        if mc.keep_measured:
            # The measurements the propagation started from (partial_in), as at test time.
            prev = keep_measured(prev, crop(partial_in, b))
    n = mc.n_stages
    peg, pse, adv, part = peg_sum / n, pse_sum / n, adv_sum / n, part_sum / n
    total = lc.w_peg * peg + lc.w_pseudo * pse + lc.w_gan * adv + lc.w_gen_part * part
    logs = {"loss": total, "photo": peg, "pseudo": pse, "adv": adv, "scale": s.mean()}
    if lc.w_gen_part > 0:
        logs["partial"] = part
    logs = _floats(logs)
    return total, logs, pairs


def discriminator_losses(models: LeadModels, pairs: list, cfg: TrainConfig) -> torch.Tensor:
    """Paper Eq. L_GAN, the discriminators' side, with the §3.3 scheme: at stage i the previous
    stage's depth is real and this stage's is fake, each with its own random depth scale and size
    (`discriminator_augment`)."""
    lc = cfg.loss
    total = 0.0
    for disc, (rgb, real, fake) in zip(models.discs, pairs):
        rr, rd = discriminator_augment(rgb, real, lc.disc_depth_scale, lc.disc_size_scale)
        fr, fd = discriminator_augment(rgb, fake, lc.disc_depth_scale, lc.disc_size_scale)
        total = total + discriminator_loss(disc(rr, rd), disc(fr, fd))
    return total / len(pairs)


class Optimisers:
    """Adam for teacher + pose, for the generator, and for the discriminators, with one GradScaler
    each (active only for fp16 autocast)."""

    def __init__(self, models: LeadModels, cfg: TrainConfig, device: torch.device) -> None:
        o = cfg.optim
        self.teacher = torch.optim.Adam(
            [*models.teacher.parameters(), *models.pose.parameters()], lr=o.lr
        )
        self.generator = torch.optim.Adam(models.generator.parameters(), lr=o.lr)
        self.disc = torch.optim.Adam(models.discs.parameters(), lr=o.disc_lr, betas=(0.5, 0.999))
        fp16 = device.type == "cuda" and cfg.amp and not torch.cuda.is_bf16_supported()
        self.scalers = {
            k: torch.amp.GradScaler("cuda", enabled=fp16) for k in ("teacher", "generator", "disc")
        }

    def state_dict(self) -> dict:
        return {
            "teacher": self.teacher.state_dict(),
            "generator": self.generator.state_dict(),
            "disc": self.disc.state_dict(),
            "scalers": {k: v.state_dict() for k, v in self.scalers.items()},
        }

    def load_state_dict(self, state: dict) -> None:
        self.teacher.load_state_dict(state["teacher"])
        self.generator.load_state_dict(state["generator"])
        self.disc.load_state_dict(state["disc"])
        for k, v in self.scalers.items():
            v.load_state_dict(state["scalers"][k])


def _set_lr(
    opt: torch.optim.Optimizer, base: float, phase_step: int, phase_steps: int, cfg: TrainConfig
) -> None:
    """Step decay at `lr_decay_at` of the phase (Monodepth2's StepLR at epoch 15 of 20), computed
    from the step so it needs no scheduler state and steps after the optimiser as it should."""
    decayed = phase_step >= math.ceil(cfg.optim.lr_decay_at * phase_steps)
    for g in opt.param_groups:
        g["lr"] = base * (cfg.optim.lr_decay if decayed else 1.0)


def _backward_step(loss, opt, scaler, module: nn.Module, world: int) -> None:
    opt.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    average_gradients(module, world)
    scaler.step(opt)
    scaler.update()


def checkpoint_dir(out_dir: Path) -> Path:
    return Path(out_dir) / "checkpoints"


def latest_checkpoint(out_dir: Path) -> Path | None:
    """The highest-step complete checkpoint (temporary files of an interrupted write are ignored)."""
    found = sorted(checkpoint_dir(out_dir).glob("step_*.pt"))
    return found[-1] if found else None


def save_atomic(obj: dict, path: Path) -> None:
    """torch.save to a temporary name in the same folder, then rename: never a partial file."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write(path, buf.getvalue())


def load_state(path: Path, device: torch.device | str = "cpu") -> dict:
    """A checkpoint dict, loaded with weights_only=True (tensors and plain containers only)."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as err:  # torch raises a bare RuntimeError/UnpicklingError on bad files
        raise ModelError(
            f"{path}: not a loadable checkpoint ({type(err).__name__}: {err})"
        ) from err
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ModelError(
            f"{path}: expected a lead checkpoint of format {CHECKPOINT_FORMAT}, got {type(state).__name__} without it"
        )
    return state


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_changes(ours: dict, theirs: dict, free: frozenset[str]) -> list[str]:
    """The dotted keys outside `free` where two config dumps (`model_dump(mode="json")`)
    differ, sorted, each as "key (theirs there, ours here)"."""
    a, b = _flat(ours), _flat(theirs)
    keys = sorted(k for k in a.keys() | b.keys() if k not in free and a.get(k) != b.get(k))
    return [f"{k} ({b.get(k)!r} there, {a.get(k)!r} here)" for k in keys]


def describe_changes(changes: list[str]) -> str:
    """The first four of `config_changes`, and how many more."""
    more = f" and {len(changes) - 4} more" if len(changes) > 4 else ""
    return ", ".join(changes[:4]) + more


def load_teacher(
    path: Path | str, cfg: TrainConfig, device: torch.device | str = "cpu"
) -> tuple[dict, dict, int]:
    """The teacher and pose network weights of a finished teacher phase, for a run with `cfg`.

    path: an earlier run's model.pt or a training checkpoint at or after its teacher phase.
    Returns (teacher state dict, pose state dict, the checkpoint's step). Raises ModelError when
    the checkpoint's teacher phase is unfinished, or when its config differs from `cfg` in
    anything but `GENERATOR_PHASE_KEYS` (the keys are named).
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: no such checkpoint (expected an earlier run's model.pt)")
    state = load_state(path, device)
    src = validate(TrainConfig, state.get("config"), f"{path}: its config is not valid", ModelError)
    differ = config_changes(
        cfg.model_dump(mode="json"), src.model_dump(mode="json"), GENERATOR_PHASE_KEYS
    )
    if differ:
        raise ModelError(
            f"{path}: its teacher was trained with other settings: {describe_changes(differ)}; "
            "only the generator phase's settings may change"
        )
    step, t_steps = int(state.get("step", -1)), src.optim.teacher_steps
    if step < t_steps:
        raise ModelError(f"{path}: its teacher phase is unfinished (step {step} of {t_steps})")
    models = state.get("models")
    models = models if isinstance(models, dict) else {}
    if state.get("kind") == "model":
        teacher, pose = models.get("teacher"), models.get("pose")
    else:
        teacher = {k[len("teacher.") :]: v for k, v in models.items() if k.startswith("teacher.")}
        pose = {k[len("pose.") :]: v for k, v in models.items() if k.startswith("pose.")}
    if not teacher or not pose:
        raise ModelError(f"{path}: holds no teacher and pose network weights")
    return teacher, pose, step


def _rng_state(device: torch.device) -> dict:
    state = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict, device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


class _Logger:
    """losses.jsonl always; TensorBoard too when the tensorboard package is installed."""

    def __init__(self, out_dir: Path) -> None:
        self.path = Path(out_dir) / "losses.jsonl"
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard is optional
            self.tb = None
        else:
            self.tb = SummaryWriter(str(Path(out_dir) / "tensorboard"))

    def log(self, phase: str, step: int, losses: dict[str, float]) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps({"phase": phase, "step": step, **losses}) + "\n")
        if self.tb is not None:
            for k, v in losses.items():
                self.tb.add_scalar(f"{phase}/{k}", v, step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def train(
    cfg: TrainConfig,
    source: SampleSource,
    out_dir: Path | str,
    resume: bool = False,
    callback: Callable[[Progress], None] | None = None,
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
    (`load_teacher`); a resumed run continues from its checkpoints instead (or, killed before its
    first one, from the teacher its teacher.json names).
    """
    out_dir = Path(out_dir)
    dist = setup_distributed(cfg.device)
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    # From-scratch networks produce denormal floats that slow CPU kernels many times over.
    torch.set_flush_denormal(True)
    torch.manual_seed(cfg.seed)
    models = LeadModels(cfg).to(dist.device)
    opts = Optimisers(models, cfg, dist.device)
    T_steps, G_steps = cfg.optim.teacher_steps, cfg.optim.generator_steps
    total = T_steps + G_steps
    start = 0
    latest = latest_checkpoint(out_dir)
    if latest is not None and not resume:
        raise ModelError(
            f"{out_dir} already holds checkpoints ({latest.name}); resume it or pick a new folder"
        )
    if resume and latest is not None:
        state = load_state(latest, dist.device)
        # Validated first, so a run saved before a setting existed resumes at its default.
        try:
            saved = TrainConfig.model_validate(state["config"]).model_dump(mode="json")
        except ValueError:
            raise ModelError(
                f"{latest}: saved with a config this version does not read; resume with the "
                "version that wrote it"
            ) from None
        differ = config_changes(cfg.model_dump(mode="json"), saved, RESUME_FREE_KEYS)
        if differ:
            raise ModelError(
                f"{latest}: saved with a different config: {describe_changes(differ)}; resume "
                "with the run's own config.json (only the machine's settings may change: "
                f"{', '.join(sorted(RESUME_FREE_KEYS))})"
            )
        models.load_state_dict(state["models"])
        opts.load_state_dict(state["optimisers"])
        _set_rng_state(state["rng"], dist.device)
        start = int(state["step"])
    recorded = out_dir / "teacher.json"
    if teacher_from is None and resume and latest is None and recorded.is_file():
        # Killed before its first checkpoint: start again from the same teacher.
        teacher_from = json.loads(recorded.read_text())["source"]
    provenance = None
    if teacher_from is not None and latest is None:
        teacher, pose, src_step = load_teacher(teacher_from, cfg, dist.device)
        try:
            models.teacher.load_state_dict(teacher)
            models.pose.load_state_dict(pose)
        except RuntimeError as err:  # the same config, so only a damaged file gets here
            msg = " ".join(str(err).split())[:300]
            raise ModelError(f"{teacher_from}: its weights do not fit the config ({msg})") from None
        start = T_steps
        provenance = {"source": str(Path(teacher_from).resolve()), "step": src_step}
    if dist.rank == 0:
        checkpoint_dir(out_dir).mkdir(parents=True, exist_ok=True)
        if provenance is not None:
            text = json.dumps(provenance, indent=2) + "\n"
            atomic_write(recorded, text.encode())
        atomic_write(
            out_dir / "config.json",
            (json.dumps(cfg.model_dump(mode="json"), indent=2) + "\n").encode(),
        )
    # Self-supervision needs t-1 and t+1: a drive's first and last frames are left out.
    source = with_neighbours(source)
    dataset = FrameDataset(source, cfg.data.height, cfg.data.width, cfg.data.augment)
    end = total if stop_after is None else min(total, stop_after)
    batches = StepBatches(
        len(dataset), cfg.data.batch_size, cfg.seed, start, end, dist.rank, dist.world
    )
    logger = _Logger(out_dir) if dist.rank == 0 else None
    try:
        step = start
        for batch in make_loader(dataset, batches, cfg.data.num_workers):
            batch = batch.to(dist.device, non_blocking=True)
            phase = "teacher" if step < T_steps else "generator"
            if phase == "generator" and step == T_steps:
                start_generator(models)
            losses = _step(models, opts, batch, cfg, dist, phase, step, T_steps, G_steps)
            step += 1
            if logger is not None and (step % cfg.log_every == 0 or step == end):
                logger.log(phase, step, losses)
            if dist.rank == 0 and (step % cfg.checkpoint_every == 0 or step == end):
                _save_checkpoint(out_dir, models, opts, cfg, step, dist.device)
            if callback is not None and dist.rank == 0:
                callback(Progress(phase, step, total, losses))
        if step < total:
            return latest_checkpoint(out_dir) or out_dir
        final = out_dir / "model.pt"
        if dist.rank == 0:
            save_atomic(model_state(models, cfg, step), final)
        if dist.world > 1:
            torch.distributed.barrier()  # no rank returns before model.pt exists
        return final
    finally:
        if logger is not None:
            logger.close()
        if dist.owns_group:
            torch.distributed.destroy_process_group()


def start_generator(models: LeadModels) -> None:
    """§3.2: the generator "shares the encoder and decoder structure and initialize[s] with the
    weight of teacher network". With `model.generator_full_res_skip` the decoder's last
    convolution has more input channels than the teacher's: the teacher's weights fill the
    channels they share and the full-resolution features' weights start at zero, so the
    generator's first output is still the teacher's. A teacher with the skip
    (`model.teacher_full_res_skip`) hands over its skip weights too."""
    state = dict(models.teacher.state_dict())
    own = models.generator.state_dict()
    for key, w in state.items():
        if own[key].shape != w.shape:  # the decoder's full-res stage: (out, in + full_skip, 3, 3)
            grown = torch.zeros_like(own[key])
            grown[:, : w.shape[1]] = w
            state[key] = grown
    # With `model.stage_norm` each stage's BatchNorm statistics start as the teacher's.
    state.update({k: v for k, v in own.items() if k not in state})
    models.generator.load_state_dict(state)
    copy_running_to_stages(models.generator)


@torch.no_grad()
def calibrate_stage_norm(
    models: LeadModels,
    source: SampleSource,
    cfg: TrainConfig,
    n_batches: int,
    callback: Callable[[int, int], None] | None = None,
) -> None:
    """Gather the generator's per-stage BatchNorm statistics (`model.stagenorm`, needs
    `model.stage_norm`) afresh: each stage's running mean and variance become the average over
    `n_batches` training batches of `source` of the batch statistics its forwards see in
    `generator_losses`, the generator phase's own forwards (augmentation, input crop), with no
    gradient. For a generator trained before the option existed, or to replace the moving
    averages of training by an average over many batches at the final weights. The batches are
    those of training's first steps with cfg.seed; callback(done, total) after each."""
    if not cfg.model.stage_norm:
        raise ModelError("calibrate_stage_norm needs a model built with model.stage_norm")
    if n_batches < 1:
        raise ModelError(f"calibration needs at least 1 batch, got {n_batches}")
    device = next(models.generator.parameters()).device
    dataset = FrameDataset(
        with_neighbours(source), cfg.data.height, cfg.data.width, cfg.data.augment
    )
    batches = StepBatches(len(dataset), cfg.data.batch_size, cfg.seed, 0, n_batches, 0, 1)
    momenta = {m: m.momentum for m in models.generator.modules() if isinstance(m, nn.BatchNorm2d)}
    models.teacher.eval()
    models.pose.eval()
    models.generator.train()
    restart_stage_averages(models.generator)
    try:
        for k, batch in enumerate(make_loader(dataset, batches, cfg.data.num_workers)):
            generator_losses(models, batch.to(device), cfg, automask=False)
            if callback is not None:
                callback(k + 1, n_batches)
    finally:
        for m, momentum in momenta.items():
            m.momentum = momentum
        models.generator.eval()


def _step(models, opts, batch, cfg, dist, phase, step, T_steps, G_steps) -> dict[str, float]:
    automask = cfg.loss.automask and step >= cfg.loss.automask_after
    if phase == "teacher":
        models.teacher.train()
        models.pose.train()
        _set_lr(opts.teacher, cfg.optim.lr, step, T_steps, cfg)
        with _autocast(dist.device, cfg.amp):
            loss, logs = teacher_losses(models, batch, cfg, automask)
        params = nn.ModuleList([models.teacher, models.pose])
        _backward_step(loss, opts.teacher, opts.scalers["teacher"], params, dist.world)
        return logs
    models.teacher.eval()
    models.pose.eval()
    models.generator.train()
    g_step = step - T_steps
    _set_lr(opts.generator, cfg.optim.lr, g_step, G_steps, cfg)
    _set_lr(opts.disc, cfg.optim.disc_lr, g_step, G_steps, cfg)
    with _autocast(dist.device, cfg.amp):
        loss, logs, pairs = generator_losses(models, batch, cfg, automask)
    _backward_step(loss, opts.generator, opts.scalers["generator"], models.generator, dist.world)
    with _autocast(dist.device, cfg.amp):
        d_loss = discriminator_losses(models, pairs, cfg)
    _backward_step(d_loss, opts.disc, opts.scalers["disc"], models.discs, dist.world)
    logs["disc"] = float(d_loss.detach())
    return logs


def model_state(models: LeadModels, cfg: TrainConfig, step: int) -> dict:
    """The inference checkpoint: weights of teacher, pose and generator, and the config."""
    return {
        "format": CHECKPOINT_FORMAT,
        "kind": "model",
        "config": cfg.model_dump(mode="json"),
        "step": step,
        "models": {k: getattr(models, k).state_dict() for k in ("teacher", "pose", "generator")},
    }


def _save_checkpoint(out_dir: Path, models, opts, cfg, step: int, device: torch.device) -> None:
    state = {
        "format": CHECKPOINT_FORMAT,
        "kind": "training",
        "config": cfg.model_dump(mode="json"),
        "step": step,
        "models": models.state_dict(),
        "optimisers": opts.state_dict(),
        "rng": _rng_state(device),
    }
    save_atomic(state, checkpoint_dir(out_dir) / f"step_{step:07d}.pt")
    for old in sorted(checkpoint_dir(out_dir).glob("step_*.pt"))[: -cfg.keep_checkpoints]:
        old.unlink()
