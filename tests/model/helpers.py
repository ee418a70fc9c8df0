"""Shared builders for the model tests: a very small training config and a training entry
point the resume test runs in a subprocess."""

from __future__ import annotations

import sys
from typing import Any

import torch

from model.config import TrainConfig, train_config
from model.inference import LoadedModel
from model.train import LeadModels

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
    for k, v in over.items():
        base[k] = {**base[k], **v} if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return train_config("tiny", base)


def micro_model(keep_measured: bool = False) -> LoadedModel:
    """An untrained `model.inference.LoadedModel` of `micro_config` (seeded: the same weights
    whatever keep_measured, which adds no parameters)."""
    torch.manual_seed(0)
    cfg = micro_config(model={"keep_measured": keep_measured})
    m = LeadModels(cfg).eval()
    return LoadedModel(cfg, m.teacher, m.generator, m.pose, torch.device("cpu"), 0)


def main(argv: list[str]) -> int:
    """python -m tests.model.helpers OUT [--resume | --ddp]: train the micro config on SynthSource.

    --ddp (under torchrun): 2 + 2 steps.
    """
    from model.train import train
    from tests.model.synthetic import SynthSource

    out = argv[0]
    if "--ddp" in argv:
        train(micro_config(2, 2), SynthSource([0, 1], frames=2), out)
        return 0
    cfg = micro_config(teacher_steps=6, generator_steps=4)
    train(cfg, SynthSource([0, 1], frames=3), out, resume="--resume" in argv)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
