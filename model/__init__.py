"""The LEAD extender (CVPR 2021): the STN teacher, the PPG generator, PDC, their training and
evaluation, and the inference API.

The paper's method, in reading order:
- `config`: the strict training and evaluation configs, the presets, the phase of each setting,
  the migration of configs stored by earlier versions (torch-free).
- `stn`: the depth network of teacher and generator (§3.2); `resnet`, `decoder`: its encoder and
  decoder; `pose`: the pose network; `geometry`: backprojection, projection, warping.
- `ppg`: the propagation (§3.3): stage crops, Eq. (1), one stage, the discriminators.
- `pdc`: Eq. (4) and the uncertainty (§3.4); `stagenorm`: per-stage BatchNorm statistics.
- `losses`: the loss terms (§3.5); `objectives`: L_t, L_s and L_GAN assembled over a batch.
- `networks`: every network a run trains, and the generator's start from the teacher.
- `data`: the dataset interface, batches, resizing and augmentation.
- `optimisers`, `distributed`, `checkpoints`: the optimiser steps, several processes, saving,
  loading and resuming; `train`: the training loop.
- `inference`: load a model.pt, predict depth and uncertainty for an image.
- `evaluate`: the paper's table and its ablation rows; `metrics`: the metrics (torch-free);
  `baselines`: IP-Basic and P scaling (torch-free).
- `errors`: the package's typed error.

Nothing is imported here: `import model.config` does not load torch.
"""

__all__ = [
    "baselines",
    "checkpoints",
    "config",
    "data",
    "decoder",
    "distributed",
    "errors",
    "evaluate",
    "geometry",
    "inference",
    "losses",
    "metrics",
    "networks",
    "objectives",
    "optimisers",
    "pdc",
    "pose",
    "ppg",
    "resnet",
    "stagenorm",
    "stn",
    "train",
]
