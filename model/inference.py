"""Inference API: image + partial depth + intrinsics in, depth + uncertainty out.

    model = load_checkpoint("run/model.pt")
    pred = predict(model, image, partial_depth, K)
    pred.depth, pred.uncertainty  # (H, W) float32 metres, at the input image's size

The networks run at the training size (the config's data.height x data.width): inputs are
resized there (sparse depth without blending, intrinsics scaled) and the outputs resized back
bilinearly. The depth networks take no intrinsics (the scale comes from the partial depth), so
K is checked and passed through for callers that back-project the result.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from model.checkpoints import load_state, load_weights, stored_config
from model.config import TrainConfig
from model.data import resize_image, resize_sparse_depth
from model.distributed import use_cuda
from model.errors import ModelError
from model.networks import LeadModels
from model.pose import PoseNet
from model.ppg import COMPOSITIONS, propagate
from model.stn import DepthNet


@dataclass(frozen=True)
class LoadedModel:
    """Networks in eval mode (the generator's dropout stays on by design) and their config."""

    config: TrainConfig
    teacher: DepthNet
    generator: DepthNet
    pose: PoseNet
    device: torch.device
    step: int


@dataclass(frozen=True)
class Prediction:
    """depth: (H, W) float32 metres; uncertainty: (H, W) float32 metres (the last stage's sample
    std) or None for the "stn" composition; teacher: (H, W) the teacher's raw depth."""

    depth: np.ndarray
    uncertainty: np.ndarray | None
    teacher: np.ndarray


def pick_device(pref: str) -> torch.device:
    """ "auto", "cpu" or "cuda" -> the device (`model.distributed.use_cuda`)."""
    return torch.device("cuda" if use_cuda(pref) else "cpu")


def load_checkpoint(path: Path | str, device: str = "cpu") -> LoadedModel:
    """Load `model.pt` (or a training checkpoint `step_*.pt`) with weights_only=True; a config
    stored by an earlier version is migrated (`model.config.migrate_stored_config`)."""
    dev = pick_device(device)
    state = load_state(Path(path), dev)
    cfg = stored_config(state["config"], f"{path}: the stored config is not valid")
    models = LeadModels(cfg)
    weights = state["models"]
    if state.get("kind") == "training":  # a full LeadModels state dict
        load_weights(models, weights, str(path))
    else:
        for name in ("teacher", "pose", "generator"):
            load_weights(getattr(models, name), weights.get(name), f"{path}: {name}")
    models.to(dev).eval()
    return LoadedModel(cfg, models.teacher, models.generator, models.pose, dev, int(state["step"]))


def _check_inputs(image: np.ndarray, partial: np.ndarray, K: np.ndarray) -> None:
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ModelError(f"image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    if partial.shape != image.shape[:2]:
        raise ModelError(
            f"partial depth must be {image.shape[:2]} like the image, got {partial.shape}"
        )
    K = np.asarray(K)
    if K.shape != (3, 3) or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ModelError(
            f"K must be a (3, 3) intrinsic matrix with positive focal lengths, got {K.shape}"
        )


def to_network(
    model: LoadedModel, image: np.ndarray, partial: np.ndarray
) -> tuple[torch.Tensor, torch.Tensor]:
    """Resize one sample to the network size -> rgb (1, 3, h, w) in [0, 1], partial (1, 1, h, w)."""
    h, w = model.config.data.height, model.config.data.width
    rgb = (
        torch.from_numpy(np.ascontiguousarray(resize_image(image, h, w)))
        .permute(2, 0, 1)[None]
        .float()
        / 255
    )
    part = torch.from_numpy(resize_sparse_depth(np.nan_to_num(partial.astype(np.float32)), h, w))[
        None, None
    ]
    return rgb.to(model.device), part.to(model.device)


def _back(x: torch.Tensor, size: tuple[int, int]) -> np.ndarray:
    a = x[0, 0].float().cpu().numpy()
    return (
        cv2.resize(a, (size[1], size[0]), interpolation=cv2.INTER_LINEAR) if a.shape != size else a
    )


@torch.no_grad()
def predict_network(
    model: LoadedModel,
    rgb: torch.Tensor,
    partial: torch.Tensor,
    compositions: tuple[str, ...] = ("pdc",),
    keep: bool | None = None,
) -> dict[str, tuple[torch.Tensor, torch.Tensor | None]]:
    """Network-size inference for a batch: {"teacher": (depth, None), composition: (depth,
    uncertainty)} with (B, 1, h, w) tensors. keep: whether each generator stage keeps the
    measured depth (`model.ppg.keep_measured`); None takes the config's
    `extensions.model.keep_measured`, False is the paper's propagation."""
    for c in compositions:
        if c not in COMPOSITIONS:
            raise ModelError(f"composition must be one of {COMPOSITIONS}, got {c!r}")
    m, ext = model.config.model, model.config.extensions.model
    teacher = model.teacher(rgb, partial)[0]
    out: dict[str, tuple[torch.Tensor, torch.Tensor | None]] = {"teacher": (teacher, None)}
    for c in compositions:
        p = propagate(
            model.generator,
            rgb,
            partial,
            teacher,
            n_stages=m.n_stages,
            n_samples=m.n_samples,
            lam=m.pdc_lambda,
            composition=c,
            keep=ext.keep_measured if keep is None else keep,
            return_mask=ext.generator_return_mask,
        )
        out[c] = (p.depth, p.uncertainty)
    return out


def keep_returns(
    depth: np.ndarray, uncertainty: np.ndarray | None, partial: np.ndarray
) -> tuple[np.ndarray, np.ndarray | None]:
    """`extensions.model.keep_measured` at the output's resolution. depth, uncertainty, partial:
    (H, W) metres on one grid (partial: 0 or NaN = no return) -> the depth with the LiDAR's
    returns put back, and the uncertainty 0 there.

    The networks run at the config's size, where every stage keeps the returns; the bilinear
    resize back to the image blends each of them with its neighbours' estimates (at 160x96 for
    a 480x320 image, half the footprint's pixels are returns). Where the rig measured, the
    output is its measurement, and the spread of the generator's samples says nothing about it.
    """
    on = np.nan_to_num(partial) > 0
    depth = np.where(on, partial, depth).astype(np.float32)
    if uncertainty is not None:
        uncertainty = np.where(on, 0.0, uncertainty).astype(np.float32)
    return depth, uncertainty


def predict(
    model: LoadedModel,
    image: np.ndarray,
    partial_depth: np.ndarray,
    K: np.ndarray,
    composition: str = "pdc",
) -> Prediction:
    """image: (H, W, 3) uint8 RGB; partial_depth: (H, W) metres, 0 = none; K: (3, 3) pixels.
    composition: "pdc" (the full model, STN+PPG+PDC), "mean" (STN+PPG) or "stn". With the
    config's `extensions.model.keep_measured` the returns are kept at the image's size (`keep_returns`)."""
    _check_inputs(image, partial_depth, K)
    rgb, part = to_network(model, image, partial_depth)
    out = predict_network(model, rgb, part, (composition,))
    size = image.shape[:2]
    depth, unc = out[composition]
    depth_np = _back(depth, size).astype(np.float32)
    unc_np = None if unc is None else _back(unc, size).astype(np.float32)
    if model.config.extensions.model.keep_measured:
        depth_np, unc_np = keep_returns(depth_np, unc_np, partial_depth)
    return Prediction(
        depth=depth_np,
        uncertainty=unc_np,
        teacher=_back(out["teacher"][0], size).astype(np.float32),
    )
