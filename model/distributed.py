"""The process's device and its place among several (torchrun), and the mixed-precision context.

Several GPUs: launch with `torchrun --nproc_per_node N`; each process reads RANK, WORLD_SIZE and
LOCAL_RANK and takes its share of every step's items, and gradients are averaged with one
`torch.distributed.all_reduce` after each backward. The generator runs five stage forwards and the
discriminators two per step before one backward, which DistributedDataParallel's
one-forward-one-backward hooks do not cover. Only rank 0 writes.
"""

from __future__ import annotations

import os
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass

import torch
from torch import nn

from model.errors import ModelError


@dataclass(frozen=True)
class Dist:
    rank: int
    world: int
    device: torch.device
    owns_group: bool = False  # this call joined the process group (and leaves it at the end)


def use_cuda(device_pref: str) -> bool:
    """Whether a device preference ("auto", "cpu" or "cuda") runs on CUDA; "cuda" without a CUDA
    device is a ModelError."""
    if device_pref == "cuda" and not torch.cuda.is_available():
        raise ModelError("device 'cuda' was asked for but torch sees no CUDA device")
    return device_pref == "cuda" or (device_pref == "auto" and torch.cuda.is_available())


def setup_distributed(device_pref: str) -> Dist:
    """The process's rank and device; joins the process group when torchrun launched it."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    cuda = use_cuda(device_pref)
    device = torch.device(f"cuda:{local}") if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
    owns = world > 1 and not torch.distributed.is_initialized()
    if owns:
        torch.distributed.init_process_group(backend="nccl" if cuda else "gloo")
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


def autocast(device: torch.device, amp: bool) -> AbstractContextManager[object]:
    """bf16 autocast on CUDA (fp16 where bf16 is not supported) with `amp`; else nothing."""
    if device.type != "cuda" or not amp:
        return nullcontext()
    dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return torch.autocast("cuda", dtype=dtype)


def end_distributed(dist: Dist) -> None:
    """Leave the process group this process joined (`setup_distributed`)."""
    if dist.owns_group:
        torch.distributed.destroy_process_group()
