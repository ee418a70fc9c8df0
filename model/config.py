"""Strict training and evaluation configs (pydantic v2; unknown keys are errors at every level)
and the named presets.

`paper` follows the paper where it states a setting (ResNet-18 or 50, five propagation stages,
five samples per stage, discriminator scale/size ranges 0.8-1.2 and 0.5-1.8, an SSIM-heavier
pseudo-depth loss) and Monodepth2's defaults where the paper builds on it without restating
them (640x192, batch 12, Adam 1e-4 with a x0.1 step at 3/4 of training, scales 0-3, SSIM 0.85,
smoothness 1e-3; reference notes Part B §1.2). Values the paper leaves open are marked
"not stated" where they are set.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from model.errors import ModelError
from rig.settings import validate

MixSupport = Literal["overlap", "crop", "measured"]  # Eq. (1)'s median support (model.ppg)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ModelConfig(_Strict):
    encoder_layers: Literal[18, 50] = 18  # depth of the teacher / generator ResNet
    encoder_width: int = Field(64, ge=4)  # conv1 channels (64 = the standard ResNet)
    stem_channels: int = Field(16, ge=1)  # RGB and depth feature extractors, each (§3.2)
    decoder_channels: tuple[int, int, int, int, int] = (16, 32, 64, 128, 256)  # Monodepth2
    pose_layers: Literal[18, 50] = 18
    pose_width: int = Field(64, ge=4)
    # Factor on the pose network's translation output (Monodepth2: 0.01, for scale-free depth;
    # ours is metric, see model.pose).
    pose_translation_scale: float = Field(0.1, gt=0)
    scales: tuple[int, ...] = (0, 1, 2, 3)  # multi-scale outputs (paper Eq. L_pe sums over s)
    min_depth: float = Field(0.1, gt=0)  # metres, the sigmoid output's range
    max_depth: float = Field(100.0, gt=0)
    # The depth the untrained network outputs everywhere (not stated; Monodepth2's sigmoid starts
    # at 2 x min_depth, which suits scale-free training but not a metric teacher).
    init_depth: float | None = Field(20.0, gt=0)
    dropout: float = Field(0.2, ge=0, lt=1)  # generator input-feature dropout (not stated)
    n_stages: int = Field(5, ge=1)  # PPG propagation stages (§3.3: five)
    n_samples: int = Field(
        5, ge=1
    )  # PDC samples per stage (§3.4: "we run the generator for 5 times")
    pdc_lambda: float = Field(1.0, ge=0)  # PDC weight of the partial depth (Eq. 4; not stated)
    # The median support of Eq. (1)'s ratio (model.ppg.median_ratio_mix).
    mix_support: MixSupport = "overlap"
    # Each stage's depth keeps the measured depth where the partial depth has a return, before it
    # is passed on (not in the paper; see model.ppg.keep_measured). Training and test alike; at
    # test time the output keeps them at the image's size too (model.inference.keep_returns).
    keep_measured: bool = False
    # The generator's decoder also takes the concatenated full-resolution RGB and depth features
    # (the U-Net's input level) at its last stage: Monodepth2's decoder skips from 1/2 at best,
    # so at full resolution it only upsamples. The added weights start at zero, so the
    # generator still starts as the teacher (paper §3.2). The gain is beyond the footprint, not
    # inside it (measured: see the `cpu` preset). Not in the paper.
    generator_full_res_skip: bool = False
    # The generator's depth-mask channel marks the LiDAR's returns in its crop instead of
    # D_i^m > 0, which is 1 everywhere (D_i^m is dense): without it the generator cannot tell a
    # return from the teacher's depth around it (model.stn.encode_depth). The teacher's mask
    # means the same, so its weights still fit. Not in the paper, whose generator sees D_i^m
    # (measured: see the `cpu` preset).
    generator_return_mask: bool = False
    # The same skip in the teacher (in no preset; not in the paper): its finest skip is
    # otherwise at 1/2, so it cannot place a return it is given at its own pixel. On the
    # simulated benchmark (`cpu` preset, full runs of seeds 1 and 2) the scaled teacher at the
    # network cells holding a return came nearer the returns (within 25 %: 0.84 / 0.90 -> 0.89 /
    # 0.92 at 0-15 m, 0.46 / 0.44 -> 0.54 / 0.50 at 120-500 m), and MonoDepth2-P's RMSE outside
    # the input fell (18.86 / 17.92 -> 18.20 / 16.65 m), but the generator did not follow: the
    # paper's full model failed the same checks (README). The generator starts as the teacher,
    # so it needs generator_full_res_skip.
    teacher_full_res_skip: bool = False
    # The generator's BatchNorm keeps running statistics per PPG stage (model.stagenorm), as
    # each stage's forward in training is normalised with its own batch's: with one shared set,
    # at test time every stage is normalised with an average over the five stages' crops. Not in
    # the paper, which does not say how its shared generator normalises.
    stage_norm: bool = False
    disc_width: int = Field(32, ge=1)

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
        if self.teacher_full_res_skip and not self.generator_full_res_skip:
            raise ValueError(
                "teacher_full_res_skip needs generator_full_res_skip: the generator starts as"
                " the teacher (paper §3.2), skip weights included"
            )
        return self


class DataConfig(_Strict):
    height: int = Field(192, ge=64)  # network input size (images are resized, K scaled)
    width: int = Field(640, ge=64)
    batch_size: int = Field(12, ge=1)  # per process
    num_workers: int = Field(0, ge=0)
    augment: bool = True  # Monodepth2: colour jitter and horizontal flip, p = 0.5 each
    split: str = "train"


class LossConfig(_Strict):
    ssim_weight: float = Field(0.85, ge=0, le=1)  # alpha in F (Monodepth2)
    automask: bool = True
    # Global step from which auto-masking is applied. From scratch (no ImageNet weights here),
    # auto-masking from step 0 masks every pixel whose warp is still worse than no warp at all,
    # which is most of the image, and the teacher never learns their depth; Monodepth2 starts
    # from pretrained encoders and needs no warm-up. Not stated in either paper.
    automask_after: int = Field(0, ge=0)
    # Teacher input augmentation (not in the paper): each training image's partial-depth input
    # keeps only a random box of (lo, hi) of its extent's height and width, while L_part still
    # scores every measured pixel, so the teacher is supervised where it has no input, the
    # extension it is used for. Read literally, the paper only ever scores the teacher where its
    # input is, which a network meets by copying the input. None: off.
    part_input_keep: tuple[float, float] | None = None
    # The same crop for the generator phase (not in the paper): the propagation starts from the
    # cropped partial depth (and mixes in the teacher's depth for that input), while the pseudo
    # depth and its scale s come from the teacher given the whole partial depth, so the
    # generator learns to extend towards what a better-informed teacher predicts. None: off.
    gen_part_input_keep: tuple[float, float] | None = None
    w_pe: float = 1.0  # teacher: photometric
    w_part: float = 1.0  # teacher: partial depth (not stated)
    w_smooth: float = 1e-3  # teacher: edge-aware smoothness, divided by 2^s (Monodepth2)
    # Teacher: the pose network's translation against the metres driven between the frames
    # (the dataset's GNSS `travel_m`; PackNet-SfM's velocity supervision, not in the paper).
    # Without it the translation's scale is free wherever no LiDAR return pins the depth, and
    # the teacher's depth away from the returns takes whatever scale the pose network drifts
    # to. Samples without a known distance add nothing. 0: off.
    w_travel: float = Field(0.0, ge=0)
    w_peg: float = 1.0  # generator: photometric with the scaled pose (not stated)
    # Generator: L_peg warps with the pose network's translation scaled by s (Eq. t-hat = t s),
    # which keeps a pose of the teacher's own scale consistent with the metric depth s D_t.
    # False warps with t itself, for a pose network already held to metres (`w_travel`), where
    # t s would be s times too short. Not in the paper, which has no metric pose. On the
    # simulated benchmark (cpu preset, seeds 1 and 2, the generator phase alone) it changed
    # nothing beyond run-to-run noise (README), so no preset turns it off.
    peg_scale_pose: bool = True
    w_pseudo: float = 1.0  # generator: pseudo depth (not stated)
    # Generator: the teacher's partial-depth loss L_part on every stage's depth over the measured
    # pixels in its crop (not in the paper, which gives the generator no depth measurement to
    # learn from). With gen_part_input_keep those are mostly measurements hidden from the
    # generator's input, so it is scored on the extension itself: how far the measured depth
    # carries across the input's border (a tall far building above a MEMS footprint, the street
    # beside it), the pixels where the teacher's depth is worst. 0: off.
    w_gen_part: float = Field(0.0, ge=0)
    pseudo_ssim_weight: float = Field(0.95, ge=0, le=1)  # "the weight of SSIM term is larger"
    w_gan: float = 0.05  # generator: adversarial (not stated)
    disc_depth_scale: tuple[float, float] = (0.8, 1.2)  # §3.3, S ~ U[0.8, 1.2]
    disc_size_scale: tuple[float, float] = (0.5, 1.8)  # §3.3, S_size ~ U[0.5, 1.8]


class OptimConfig(_Strict):
    lr: float = Field(1e-4, gt=0)  # Adam, teacher + pose and generator
    disc_lr: float = Field(1e-4, gt=0)
    teacher_steps: int = Field(28_000, ge=0)
    generator_steps: int = Field(14_000, ge=0)
    lr_decay_at: float = Field(0.75, gt=0, le=1)  # fraction of a phase (Monodepth2: epoch 15 of 20)
    lr_decay: float = Field(0.1, gt=0, le=1)


class TrainConfig(_Strict):
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"  # auto: CUDA when present, else CPU
    amp: bool = True  # mixed precision, on CUDA only
    threads: int | None = None  # torch CPU threads (None: torch's default)
    checkpoint_every: int = Field(500, ge=1)  # steps
    keep_checkpoints: int = Field(2, ge=1)
    log_every: int = Field(10, ge=1)
    model: ModelConfig = ModelConfig()
    data: DataConfig = DataConfig()
    loss: LossConfig = LossConfig()
    optim: OptimConfig = OptimConfig()


class EvalConfig(_Strict):
    split: str = "test"
    min_depth: float = Field(1e-3, gt=0)  # valid GT and the prediction clamp, metres
    max_depth: float = Field(1000.0, gt=0)  # prediction clamp (the GT cap is max_gt_depth)
    # Ground truth from this depth on is not scored (None or 0: all of it). Monodepth2 scores
    # KITTI to 80 m, where its LiDAR ground truth ends. LEAD's scanner sees to 2.5 km, while the
    # extender is meant to reach the range of the partial-depth sensor, whose returns are its
    # only metric signal: the Tele-15 is rated to 500 m ("effective range 3 to 200 m", paper
    # §4.1), and the paper's ground truth reached 400 m (a commented-out line of its source).
    # Beyond that, nothing the rig records tells depth (no return, and less than a pixel of
    # parallax between frames), so every method guesses: on the simulated benchmark's held-out
    # streets the 0.8 % of the pixels outside the input that lie beyond 500 m (hills and towers
    # to 1.4 km) carry ~85 % of every method's squared error. bench_lead.py reports the table
    # with no cap too.
    max_gt_depth: float | None = Field(500.0, ge=0)
    n_panels: int = Field(4, ge=0)
    ause_steps: int = Field(20, ge=2)
    ause_max_pixels: int = Field(200_000, ge=100)  # per image and region (a fixed random subset)
    max_samples: int | None = Field(None, ge=1)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    seed: int = Field(0, ge=0, le=2**32)  # dropout samples: image i draws from seed * 1000003 + i
    # Resamples of the paired comparisons' cluster bootstrap (`model.metrics.paired_difference`).
    n_bootstrap: int = Field(2000, ge=100)

    @field_validator("max_gt_depth")
    @classmethod
    def _zero_is_no_cap(cls, v: float | None) -> float | None:
        return None if v == 0 else v


# The output range of every preset: the Tele-15's returns in the simulated streets reach 500 m and
# the VZ-2000 ground truth 1 km (towers at the street's end), so a 100-250 m sigmoid range cannot
# even reproduce the network's own input, and every far pixel is clamped (on the benchmark's
# held-out streets 3-5 % of the pixels outside the input lie beyond 250 m, and they dominate
# RMSE). 1 m is below the Tele-15's 3 m minimum range and the nearest ground truth (~7 m);
# raising min_depth from Monodepth2's 0.1 m keeps the far end of the sigmoid usable (the
# disparity range shrinks tenfold). Not stated in the paper.
_RANGE = {"min_depth": 1.0, "max_depth": 1000.0}

PRESETS: dict[str, dict[str, Any]] = {
    # Seconds-to-minutes smoke run (the README demo and the tests).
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
            # Each stage passes on the measured depth (ModelConfig.keep_measured): on the
            # simulated benchmark (`cpu` preset, training seeds 0 and 1; ground truth to 500 m)
            # the full model's RMSE outside the input went from 0.81x / 0.94x MonoDepth2-P to
            # 0.80x / 0.89x, and over all valid ground truth from 18.56 / 18.54 m to
            # 15.12 / 14.50 m (STN: 20.18 / 17.49 m); delta1 outside fell on seed 0 (0.571 ->
            # 0.540; MonoDepth2-P 0.519). Off in "paper" (not in the paper).
            "keep_measured": True,
            "generator_full_res_skip": True,  # see "cpu"
        },
        "data": {"height": 64, "width": 96, "batch_size": 4},
        # The teacher input crop (LossConfig.part_input_keep): on the simulated benchmark's
        # held-out streets (tiny preset, 150 + 60 steps, no ground-truth cap) it cut the RMSE
        # outside the input by 17 % (67.8 -> 56.5 m for the teacher with P scaling) and raised
        # delta1 outside from 0.25 to 0.33 for STN+PPG+PDC. Off in "paper" (not in the paper).
        # The generator's partial-depth loss on measurements hidden from its input
        # (LossConfig.w_gen_part, gen_part_input_keep) with the log-depth pseudo loss, and 200
        # generator steps instead of 60: on the same held-out streets (ground truth to 500 m)
        # the RMSE outside the input fell from 24.7 m to 21.5 m (MonoDepth2-P: 26.0 m, IP-Basic
        # 23.1 m) and delta1 rose from 0.33 to 0.38. Off in "paper" (not in the paper).
        "loss": {
            "automask_after": 150,
            "part_input_keep": (0.4, 1.0),
            "gen_part_input_keep": (0.4, 1.0),
            "w_gen_part": 1.0,
        },
        "optim": {"lr": 5e-4, "disc_lr": 2e-4, "teacher_steps": 150, "generator_steps": 200},
    },
    # A run that fits a 2-core CPU in under an hour. A generator step costs ~3 teacher steps
    # (five stage crops, two discriminator passes; bench/bench_model.py, one thread, load ~2:
    # 0.94 s and 2.8 s a step). On the simulated benchmark alone with two threads, data loading
    # included, the teacher phase's 1200 steps took 13.1 min and the generator phase 12.8 min
    # per 400 steps; a full seed-0 run of these 1200 + 800 steps took 43.2 min wall, and one of
    # the preset as it is now 38.3 min of training, 44.0 min with the evaluation (README).
    # 800 generator steps instead of 400: the generator's L_part was still falling (0.18 -> 0.11
    # over the 400). Each seed's generator trained again for 800 steps on its 400-step run's
    # teacher (training seeds 0-3, held-out streets, ground truth to 500 m): outside the input
    # the kept full model's RMSE went from 0.82 / 0.83 / 0.92 / 0.86x MonoDepth2-P's to 0.84 /
    # 0.81 / 0.85 / 0.81x, the paper's full model's from 0.81 / 0.86 / 0.89 / 0.86x to 0.84 /
    # 0.83 / 0.86 / 0.81x, and the benchmark passes on seeds 0 and 3 (none did at 400; README).
    "cpu": {
        "checkpoint_every": 200,
        "model": {
            "encoder_width": 32,
            "stem_channels": 8,
            "decoder_channels": (8, 16, 32, 64, 128),
            "pose_width": 16,
            **_RANGE,
            "keep_measured": True,  # see "tiny"
            # ModelConfig.generator_full_res_skip: on the simulated benchmark (seed-0 teacher,
            # the generator phase alone, held-out streets, ground truth to 500 m) STN+PPG's
            # delta1 outside the input rose from 0.522 to 0.558 and over all valid ground truth
            # from 0.558 to 0.589 (STN: 0.525 / 0.578), the step of the paper's ablation that
            # failed without it; inside the footprint it stayed at 0.82 (STN: 0.97), so the gain
            # is in the extension. Off in "paper" (not in the paper).
            "generator_full_res_skip": True,
            # ModelConfig.stage_norm: with the generator's BatchNorm statistics shared by its
            # five stages, its output at the returns drifted from 1.02 to 0.94 of them over the
            # stages, and the paper's composition's P scaling carried that to every pixel. On
            # the simulated benchmark (generator phase alone on the teachers of seeds 1 and 2,
            # held-out streets, ground truth to 500 m; training is unchanged by it) the paper's
            # full model's delta1 outside the input rose from 0.595 / 0.527 to 0.635 / 0.582
            # (MonoDepth2-P 0.608 / 0.571), its RMSE fell from 15.59 / 15.44 m to 15.51 /
            # 14.93 m, and STN+PPG's delta1 over all valid ground truth from 0.606 / 0.555 to
            # 0.642 / 0.610 (STN 0.640 / 0.618); full runs of seeds 0 and 3 with it pass every
            # criterion of bench/bench_lead.py (README). Off in "paper" (not in the paper).
            "stage_norm": True,
            # ModelConfig.generator_return_mask: on the simulated benchmark (the generator phase
            # alone on the teachers of training seeds 0-3, held-out streets, ground truth to
            # 500 m) bench/bench_lead.py passes every criterion on all four seeds (on 0, 1 and 3
            # without it: seed 2's STN+PPG delta1 over all valid ground truth was 0.610 against
            # STN's 0.618, now 0.624). Outside the input the paper's full model's delta1 went
            # from 0.619 / 0.635 / 0.582 / 0.611 to 0.626 / 0.661 / 0.600 / 0.608, but its RMSE
            # rose from 0.844 / 0.822 / 0.833 / 0.835x MonoDepth2-P's to 0.849 / 0.856 / 0.850 /
            # 0.881x (README). Off in "paper" (not in the paper).
            "generator_return_mask": True,
        },
        "data": {"height": 96, "width": 160, "batch_size": 6},
        "loss": {  # see "tiny"
            "automask_after": 800,
            "part_input_keep": (0.4, 1.0),
            "gen_part_input_keep": (0.4, 1.0),
            "w_gen_part": 1.0,
            # LossConfig.w_travel: on the simulated benchmark (held-out streets, ground truth
            # to 500 m, training seeds 0-3) the pose network's translation went from 1.32x /
            # 1.36x the true path (seeds 2, 3) to 1.04x / 0.98x, and the teacher with P scaling
            # outside the input from delta1 0.510 / 0.517 / 0.527 / 0.431 to 0.559 / 0.608 /
            # 0.571 / 0.539; the full model's delta1 there rose on every seed (mean 0.527 ->
            # 0.567), but it no longer beats that stronger teacher on every check (README).
            # Off in "paper" (not in the paper).
            "w_travel": 0.1,
        },
        "optim": {"lr": 3e-4, "disc_lr": 1e-4, "teacher_steps": 1200, "generator_steps": 800},
    },
    # The paper's setting for a GPU.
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
        "loss": {"automask_after": 5_000},
        # 20 epochs of LEAD's 16,792 training pairs at batch 12 ~ 28,000 steps (Monodepth2's 20
        # epochs); the generator phase length is not stated: half of that.
        "optim": {"lr": 1e-4, "teacher_steps": 28_000, "generator_steps": 14_000},
    },
}


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def train_config(preset: str | None = None, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """The defaults, then a preset, then `overrides` (a nested dict, e.g. from a YAML file)."""
    data: dict[str, Any] = {}
    if preset is not None:
        if preset not in PRESETS:
            raise ModelError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
        data = _merge(data, PRESETS[preset])
    if overrides:
        data = _merge(data, overrides)
    return validate(TrainConfig, data, "training config", ModelError)


def eval_config(overrides: dict[str, Any] | None = None) -> EvalConfig:
    return validate(EvalConfig, overrides or {}, "evaluation config", ModelError)
