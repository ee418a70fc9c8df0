"""Strict training and evaluation configs (pydantic v2; unknown keys are errors at every level),
the named presets, and the migration of configs stored by earlier versions.

The sections `model`, `data`, `loss` and `optim` hold the paper's settings: where the paper states
a value it is the default (ResNet-18 or 50, five propagation stages, five samples per stage,
discriminator scale/size ranges 0.8-1.2 and 0.5-1.8, an SSIM-heavier pseudo-depth loss), where it
builds on Monodepth2 without restating it Monodepth2's (640x192, batch 12, Adam 1e-4 with a x0.1
step at 3/4 of training, scales 0-3, SSIM 0.85, smoothness 1e-3; reference notes Part B §1.2), and
values the paper leaves open are marked "not stated". Everything the method adds to the paper is
in `extensions`; each extension's default is off, so the defaults are the paper's method.

Every setting declares the phase that reads it (`Phase`, in its type's metadata; unmarked ones
are TEACHER), and the key sets that a resumed run or a run on an earlier run's teacher may change
are derived from it (`GENERATOR_PHASE_KEYS`, `RESUME_FREE_KEYS`).
"""

from __future__ import annotations

from enum import Enum
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from model.errors import ModelError
from rig.settings import validate


class Phase(Enum):
    """Which part of a run reads a setting."""

    # The teacher phase (or both phases): fixed for a run and for every run built on its teacher.
    TEACHER = "teacher"
    # The generator phase only: a run on an earlier run's teacher (`--from-teacher`) may change it.
    GENERATOR = "generator"
    # The machine and the run's bookkeeping, not what a step computes: may change on resume too.
    MACHINE = "machine"


GENERATOR, MACHINE = Phase.GENERATOR, Phase.MACHINE


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ModelConfig(_Strict):
    encoder_layers: Literal[18, 50] = 18  # depth of the teacher / generator ResNet
    encoder_width: Annotated[int, Field(ge=4)] = 64  # conv1 channels (64 = the standard ResNet)
    stem_channels: Annotated[int, Field(ge=1)] = 16  # RGB and depth feature extractors (§3.2)
    decoder_channels: tuple[int, int, int, int, int] = (16, 32, 64, 128, 256)  # Monodepth2
    pose_layers: Literal[18, 50] = 18
    pose_width: Annotated[int, Field(ge=4)] = 64
    # Factor on the pose network's translation output (not stated; Monodepth2's 0.01 suits
    # scale-free depth, ours is metric: see model.pose).
    pose_translation_scale: Annotated[float, Field(gt=0)] = 0.1
    scales: tuple[int, ...] = (0, 1, 2, 3)  # multi-scale outputs (paper Eq. L_pe sums over s)
    min_depth: Annotated[float, Field(gt=0)] = 0.1  # metres, the sigmoid output's range
    max_depth: Annotated[float, Field(gt=0)] = 100.0
    # The depth the untrained network outputs everywhere (not stated; Monodepth2's sigmoid starts
    # at 2 x min_depth, which suits scale-free training but not a metric teacher).
    init_depth: Annotated[float | None, Field(gt=0)] = 20.0
    dropout: Annotated[float, Field(ge=0, lt=1), GENERATOR] = 0.2  # input dropout (not stated)
    n_stages: Annotated[int, Field(ge=1), GENERATOR] = 5  # PPG propagation stages (§3.3: five)
    # PDC samples per stage (§3.4: "we run the generator for 5 times").
    n_samples: Annotated[int, Field(ge=1), GENERATOR] = 5
    # PDC weight of the partial depth (Eq. 4; not stated).
    pdc_lambda: Annotated[float, Field(ge=0), GENERATOR] = 1.0
    disc_width: Annotated[int, Field(ge=1), GENERATOR] = 32

    @model_validator(mode="after")
    def _check(self) -> ModelConfig:
        if self.max_depth <= self.min_depth:
            raise ValueError(
                f"max_depth ({self.max_depth}) must exceed min_depth ({self.min_depth})"
            )
        if (
            not self.scales
            or 0 not in self.scales
            or any(s not in (0, 1, 2, 3) for s in self.scales)
        ):
            raise ValueError(f"scales must include 0 and lie in 0..3, got {self.scales}")
        return self


class DataConfig(_Strict):
    height: Annotated[int, Field(ge=64)] = 192  # network input size (images resized, K scaled)
    width: Annotated[int, Field(ge=64)] = 640
    batch_size: Annotated[int, Field(ge=1)] = 12  # per process
    num_workers: Annotated[int, Field(ge=0), MACHINE] = 0
    augment: bool = True  # Monodepth2: colour jitter and horizontal flip, p = 0.5 each
    split: str = "train"


class LossConfig(_Strict):
    ssim_weight: Annotated[float, Field(ge=0, le=1)] = 0.85  # alpha in F (Monodepth2)
    automask: bool = True
    w_pe: float = 1.0  # teacher: photometric
    w_part: float = 1.0  # teacher: partial depth (not stated)
    w_smooth: float = 1e-3  # teacher: edge-aware smoothness, divided by 2^s (Monodepth2)
    w_peg: Annotated[float, GENERATOR] = 1.0  # generator: photometric, scaled pose (not stated)
    w_pseudo: Annotated[float, GENERATOR] = 1.0  # generator: pseudo depth (not stated)
    # "the weight of SSIM term is larger" in L_pseudo (§3.5).
    pseudo_ssim_weight: Annotated[float, Field(ge=0, le=1), GENERATOR] = 0.95
    w_gan: Annotated[float, GENERATOR] = 0.05  # generator: adversarial (not stated)
    disc_depth_scale: Annotated[tuple[float, float], GENERATOR] = (0.8, 1.2)  # §3.3 S
    disc_size_scale: Annotated[tuple[float, float], GENERATOR] = (0.5, 1.8)  # §3.3 S_size


class OptimConfig(_Strict):
    lr: Annotated[float, Field(gt=0)] = 1e-4  # Adam, teacher + pose and generator
    disc_lr: Annotated[float, Field(gt=0), GENERATOR] = 1e-4
    teacher_steps: Annotated[int, Field(ge=0)] = 28_000
    generator_steps: Annotated[int, Field(ge=0), GENERATOR] = 14_000
    # Fraction of a phase (Monodepth2: epoch 15 of 20).
    lr_decay_at: Annotated[float, Field(gt=0, le=1)] = 0.75
    lr_decay: Annotated[float, Field(gt=0, le=1)] = 0.1


class NetworkExtensions(_Strict):
    """What the networks add to the paper's (model.ppg, model.decoder, model.stn,
    model.stagenorm); each line says why."""

    # Stages pass on, and the output keeps, the LiDAR's returns: none is replaced by a guess.
    keep_measured: Annotated[bool, GENERATOR] = False
    # Full-res features into the decoder's last stage: Monodepth2's finest skip is at 1/2.
    generator_full_res_skip: Annotated[bool, GENERATOR] = False
    # The mask channel marks the returns: D_i^m > 0 is 1 everywhere, hiding them in the teacher.
    generator_return_mask: Annotated[bool, GENERATOR] = False
    # BatchNorm statistics per stage: in training each stage's crop is normalised by its own.
    stage_norm: Annotated[bool, GENERATOR] = False


class LossExtensions(_Strict):
    """What the objectives add to the paper's (model.objectives); each line says why."""

    # Auto-masking from this step on: from scratch it would first mask most of the image.
    automask_after: Annotated[int, Field(ge=0)] = 0
    # Teacher input: a random (lo, hi) box of the returns, L_part on all: it learns to extend.
    part_input_keep: tuple[float, float] | None = None
    # The same crop where the propagation starts; L_pseudo and s still see every return.
    gen_part_input_keep: Annotated[tuple[float, float] | None, GENERATOR] = None
    # L_part on every stage: with the crop, on returns hidden from the generator (0: off).
    w_gen_part: Annotated[float, Field(ge=0), GENERATOR] = 0.0
    # Pose translation against GNSS metres driven (PackNet-SfM): the scale away from returns.
    w_travel: Annotated[float, Field(ge=0)] = 0.0


class Extensions(_Strict):
    """The settings that are not in the paper; each default is off (the paper's method)."""

    model: NetworkExtensions = NetworkExtensions()
    loss: LossExtensions = LossExtensions()


class TrainConfig(_Strict):
    seed: int = 0
    # auto: CUDA when present, else CPU.
    device: Annotated[Literal["auto", "cpu", "cuda"], MACHINE] = "auto"
    # Mixed precision on CUDA: it rounds every step, so a resume keeps it, but a teacher trained
    # at another precision still serves a generator phase.
    amp: Annotated[bool, GENERATOR] = True
    threads: Annotated[int | None, MACHINE] = None  # torch CPU threads (None: torch's default)
    checkpoint_every: Annotated[int, Field(ge=1), MACHINE] = 500  # steps
    keep_checkpoints: Annotated[int, Field(ge=1), MACHINE] = 2
    log_every: Annotated[int, Field(ge=1), MACHINE] = 10
    model: ModelConfig = ModelConfig()
    data: DataConfig = DataConfig()
    loss: LossConfig = LossConfig()
    optim: OptimConfig = OptimConfig()
    extensions: Extensions = Extensions()


class EvalConfig(_Strict):
    split: str = "test"
    min_depth: Annotated[float, Field(gt=0)] = 1e-3  # valid GT and the prediction clamp, metres
    max_depth: Annotated[float, Field(gt=0)] = 1000.0  # prediction clamp (GT cap: max_gt_depth)
    # Ground truth from this depth on is not scored (None or 0: all of it). The extender is meant
    # to reach the range of the partial-depth sensor, whose returns are its only metric signal:
    # the Tele-15 is rated to 500 m ("effective range 3 to 200 m", paper §4.1). Beyond it nothing
    # the rig records tells depth (no return, under a pixel of parallax), so every method guesses
    # there, and those few pixels would carry most of every method's squared error.
    max_gt_depth: Annotated[float | None, Field(ge=0)] = 500.0
    n_panels: Annotated[int, Field(ge=0)] = 4
    ause_steps: Annotated[int, Field(ge=2)] = 20
    # Per image and region (a fixed random subset).
    ause_max_pixels: Annotated[int, Field(ge=100)] = 200_000
    max_samples: Annotated[int | None, Field(ge=1)] = None
    device: Literal["auto", "cpu", "cuda"] = "auto"
    # Dropout samples: image i draws from seed * 1000003 + i.
    seed: Annotated[int, Field(ge=0, le=2**32)] = 0
    # Resamples of the paired comparisons' cluster bootstrap (`model.metrics.paired_difference`).
    n_bootstrap: Annotated[int, Field(ge=100)] = 2000

    @field_validator("max_gt_depth")
    @classmethod
    def _zero_is_no_cap(cls, v: float | None) -> float | None:
        return None if v == 0 else v


def setting_phases(model: type[BaseModel], prefix: str = "") -> dict[str, Phase]:
    """Every leaf setting of `model` as a dotted key -> the phase its field declares (TEACHER
    where it declares none)."""
    out: dict[str, Phase] = {}
    for name, field in model.model_fields.items():
        kind = field.annotation
        if isinstance(kind, type) and issubclass(kind, BaseModel):
            out.update(setting_phases(kind, f"{prefix}{name}."))
        else:
            marks = [m for m in field.metadata if isinstance(m, Phase)]
            out[f"{prefix}{name}"] = marks[0] if marks else Phase.TEACHER
    return out


PHASES = setting_phases(TrainConfig)
# A run started from an earlier run's teacher (`model.train.train(teacher_from=...)`) may change
# these and nothing else.
GENERATOR_PHASE_KEYS = frozenset(k for k, p in PHASES.items() if p is not Phase.TEACHER)
# A killed run may resume with other values of these (more threads, another loader, a GPU).
RESUME_FREE_KEYS = frozenset(k for k, p in PHASES.items() if p is Phase.MACHINE)

# The output range of every preset: the Tele-15's returns in the simulated streets reach 500 m and
# the VZ-2000 ground truth 1 km, so a 100-250 m sigmoid range cannot even reproduce the network's
# own input. 1 m is below the Tele-15's 3 m minimum range; raising min_depth from Monodepth2's
# 0.1 m keeps the far end of the sigmoid usable (the disparity range shrinks tenfold).
_RANGE = {"min_depth": 1.0, "max_depth": 1000.0}

PRESETS: dict[str, dict[str, Any]] = {
    # A seconds-to-minutes smoke run (the README demo and the tests).
    "tiny": {
        "checkpoint_every": 50,
        "log_every": 5,
        "model": {
            "encoder_width": 16,
            "stem_channels": 8,
            "decoder_channels": (8, 8, 16, 16, 32),
            "pose_width": 16,
            **_RANGE,
            "dropout": 0.2,
        },
        "data": {"height": 64, "width": 96, "batch_size": 4},
        "optim": {"lr": 5e-4, "disc_lr": 2e-4, "teacher_steps": 150, "generator_steps": 200},
        "extensions": {  # each is explained on its field
            "model": {"keep_measured": True, "generator_full_res_skip": True},
            "loss": {
                "automask_after": 150,
                "part_input_keep": (0.4, 1.0),
                "gen_part_input_keep": (0.4, 1.0),
                "w_gen_part": 1.0,
            },
        },
    },
    # A run sized for a 2-core CPU: the simulated benchmark's preset (bench/bench_lead.py). A
    # generator step costs several teacher steps (five stage crops, two discriminator passes),
    # hence the shorter generator phase.
    "cpu": {
        "checkpoint_every": 200,
        "model": {
            "encoder_width": 32,
            "stem_channels": 8,
            "decoder_channels": (8, 16, 32, 64, 128),
            "pose_width": 16,
            **_RANGE,
        },
        "data": {"height": 96, "width": 160, "batch_size": 6},
        "optim": {"lr": 3e-4, "disc_lr": 1e-4, "teacher_steps": 1200, "generator_steps": 800},
        "extensions": {  # those of "tiny" and three more
            "model": {
                "keep_measured": True,
                "generator_full_res_skip": True,
                "generator_return_mask": True,
                "stage_norm": True,
            },
            "loss": {
                "automask_after": 800,
                "part_input_keep": (0.4, 1.0),
                "gen_part_input_keep": (0.4, 1.0),
                "w_gen_part": 1.0,
                "w_travel": 0.1,
            },
        },
    },
    # The paper's setting for a GPU: no extension but the auto-masking warm-up that training
    # from scratch needs.
    "paper": {
        "checkpoint_every": 1000,
        "model": {
            "encoder_layers": 18,
            "encoder_width": 64,
            "pose_layers": 18,
            "pose_width": 64,
            # LEAD's LiDAR "effective range is from 3 meters to 200 meters" (§4.1) and its test
            # set scores > 80 m, so the output range exceeds Monodepth2's 100 m (see _RANGE).
            **_RANGE,
        },
        "data": {"height": 192, "width": 640, "batch_size": 12, "num_workers": 4},
        # 20 epochs of LEAD's 16,792 training pairs at batch 12 ~ 28,000 steps (Monodepth2's 20
        # epochs); the generator phase length is not stated: half of that.
        "optim": {"lr": 1e-4, "teacher_steps": 28_000, "generator_steps": 14_000},
        "extensions": {"loss": {"automask_after": 5_000}},
    },
}


def merge_settings(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """`base` with `over` merged in, nested mappings key by key (neither is changed)."""
    out = dict(base)
    for k, v in over.items():
        both = isinstance(v, dict) and isinstance(out.get(k), dict)
        out[k] = merge_settings(out[k], v) if both else v
    return out


def train_config(preset: str | None = None, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """The defaults, then a preset, then `overrides` (a nested dict, e.g. from a YAML file)."""
    data: dict[str, Any] = {}
    if preset is not None:
        if preset not in PRESETS:
            raise ModelError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
        data = merge_settings(data, PRESETS[preset])
    if overrides:
        _refuse_moved_keys(overrides)
        data = merge_settings(data, overrides)
    return validate(TrainConfig, data, "training config", ModelError)


def _refuse_moved_keys(overrides: dict[str, Any]) -> None:
    """A settings file written for the layout before `extensions` gets the keys' new names."""
    moved = [
        f"{old} is now {new}"
        for old, new in MOVED_KEYS.items()
        if isinstance(section := overrides.get(old.split(".")[0]), dict)
        and old.split(".")[1] in section
    ]
    if moved:
        raise ModelError(f"training config: {'; '.join(moved)}")


def eval_config(overrides: dict[str, Any] | None = None) -> EvalConfig:
    return validate(EvalConfig, overrides or {}, "evaluation config", ModelError)


# Where the settings of configs stored before `extensions` existed (checkpoints, a run's
# config.json) live now.
MOVED_KEYS = {
    **{
        f"model.{k}": f"extensions.model.{k}"
        for k in ("keep_measured", "generator_full_res_skip", "generator_return_mask", "stage_norm")
    },
    **{
        f"loss.{k}": f"extensions.loss.{k}"
        for k in ("automask_after", "part_input_keep", "gen_part_input_keep", "w_gen_part")
    },
    "loss.w_travel": "extensions.loss.w_travel",
}
# Options that are gone, with the one value a stored config may hold for them: the behaviour kept.
REMOVED_KEYS: dict[str, Any] = {
    "model.mix_support": "overlap",
    "model.teacher_full_res_skip": False,
    "loss.peg_scale_pose": True,
}


def migrate_stored_config(data: Any, source: str) -> Any:
    """A stored config dump in this version's layout: the keys of `MOVED_KEYS` moved, those of
    `REMOVED_KEYS` dropped. `data` is not changed; anything but a mapping, and a config already
    in this layout, come back as they are (validation then reports what is wrong). Raises
    ModelError naming `source` when a removed option holds another value than the kept one."""
    if not isinstance(data, dict):
        return data
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for old, kept in REMOVED_KEYS.items():
        section, key = old.split(".")
        if isinstance(out.get(section), dict) and key in out[section]:
            value = out[section].pop(key)
            if value != kept:
                raise ModelError(
                    f"{source}: trained with {old} = {value!r}, an option this version no longer "
                    f"has (only {kept!r} remains)"
                )
    for old, new in MOVED_KEYS.items():
        section, key = old.split(".")
        if isinstance(out.get(section), dict) and key in out[section]:
            _, group, name = new.split(".")
            ext = out.get("extensions")
            ext = dict(ext) if isinstance(ext, dict) else {}
            sub = ext.get(group)
            ext[group] = {**(sub if isinstance(sub, dict) else {}), name: out[section].pop(key)}
            out["extensions"] = ext
    return out
