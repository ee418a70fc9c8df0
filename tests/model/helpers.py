"""Shared builders for the model tests: a very small training config, an untrained model and a
batch of it, and a training entry point the resume test runs in a subprocess."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import torch

from model.config import MOVED_KEYS, REMOVED_KEYS, TrainConfig, merge_settings, train_config
from model.data import Batch, FrameDataset, StepBatches, make_loader
from model.inference import LoadedModel
from model.networks import LeadModels
from tests.model.synthetic import SynthSource

MICRO_MODEL = {
    "encoder_width": 8,
    "stem_channels": 4,
    "decoder_channels": (4, 4, 8, 8, 16),
    "pose_width": 8,
    "disc_width": 4,
    "max_depth": 120.0,
    "n_stages": 3,
    "n_samples": 3,
}


def micro_config(teacher_steps: int = 4, generator_steps: int = 3, **over: Any) -> TrainConfig:
    """The tiny preset shrunk further (one thread: bitwise-reproducible on CPU)."""
    base = {
        "threads": 1,
        "checkpoint_every": 2,
        "log_every": 1,
        "model": MICRO_MODEL,
        "data": {"height": 64, "width": 96, "batch_size": 2},
        "optim": {"teacher_steps": teacher_steps, "generator_steps": generator_steps, "lr": 1e-3},
    }
    return train_config("tiny", merge_settings(base, over))


def micro_model(keep_measured: bool = False) -> LoadedModel:
    """An untrained `model.inference.LoadedModel` of `micro_config` (seeded: the same weights
    whatever keep_measured, which adds no parameters)."""
    torch.manual_seed(0)
    cfg = micro_config(extensions={"model": {"keep_measured": keep_measured}})
    m = LeadModels(cfg).eval()
    return LoadedModel(cfg, m.teacher, m.generator, m.pose, torch.device("cpu"), 0)


def one_batch(cfg: TrainConfig, seed: int = 0) -> Batch:
    """A training batch of two synthetic frames at the config's size, without augmentation."""
    ds = FrameDataset(SynthSource([seed], frames=2), cfg.data.height, cfg.data.width, augment=False)
    return next(iter(make_loader(ds, StepBatches(len(ds), 2, 0, 0, 1), 0)))


def same_weights(a: Path, b: Path) -> None:
    """Assert that two model.pt files hold the same step and the same weights."""
    sa, sb = torch.load(a, weights_only=True), torch.load(b, weights_only=True)
    assert sa["step"] == sb["step"]
    for net in ("teacher", "pose", "generator"):
        for k, v in sa["models"][net].items():
            assert torch.equal(v, sb["models"][net][k]), f"{net}.{k} differs"


def old_layout(dump: dict[str, Any]) -> dict[str, Any]:
    """A config dump as versions before `extensions` stored it: the extensions in the sections
    they extended, and the options since removed at the values they had."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in dump.items()}
    ext = out.pop("extensions")
    for old, new in MOVED_KEYS.items():
        section, key = old.split(".")
        _, group, name = new.split(".")
        out[section][key] = ext[group][name]
    for old, value in REMOVED_KEYS.items():
        section, key = old.split(".")
        out[section][key] = value
    return out


def main(argv: list[str]) -> int:
    """python -m tests.model.helpers OUT [--resume | --ddp]: train the micro config on SynthSource.

    --ddp (under torchrun): 2 + 2 steps.
    """
    from model.train import train

    out = argv[0]
    if "--ddp" in argv:
        train(micro_config(2, 2), SynthSource([0, 1], frames=2), out)
        return 0
    cfg = micro_config(teacher_steps=6, generator_steps=4)
    train(cfg, SynthSource([0, 1], frames=3), out, resume="--resume" in argv)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
