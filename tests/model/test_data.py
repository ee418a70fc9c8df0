"""Resizing, intrinsics, the deterministic step batches and the collated Batch."""

from __future__ import annotations

import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from model.data import (
    Batch,
    FrameDataset,
    StepBatches,
    collate,
    make_loader,
    record_travel,
    resize_sparse_depth,
    scale_K,
    with_neighbours,
)
from model.errors import ModelError
from tests.model.synthetic import SynthSource, synth_record


def test_resize_sparse_depth_keeps_the_nearest_measurement_and_never_blends():
    d = np.zeros((4, 4), np.float32)
    d[0, 0], d[0, 1], d[3, 3] = 10.0, 4.0, 7.0
    out = resize_sparse_depth(d, 2, 2)
    assert out.tolist() == [[4.0, 0.0], [0.0, 7.0]]
    up = resize_sparse_depth(d, 8, 8)
    assert set(np.unique(up).tolist()) == {0.0, 4.0, 7.0, 10.0}


def test_scale_K_keeps_the_principal_point_at_the_centre():
    K = np.array([[100.0, 0, 47.5], [0, 100.0, 31.5], [0, 0, 1]])
    K2 = scale_K(K, 0.5, 0.5)
    assert K2[0, 0] == 50.0 and K2[0, 2] == 23.5 and K2[1, 2] == 15.5


def test_step_batches_depend_on_the_step_only():
    full = list(StepBatches(10, 3, seed=5, start=0, stop=8))
    tail = list(StepBatches(10, 3, seed=5, start=5, stop=8))
    assert full[5:] == tail
    first_epoch = [i for b in full for i, _ in b][:10]
    assert sorted(first_epoch) == list(range(10))  # a permutation per epoch
    r0 = list(StepBatches(10, 2, seed=5, start=0, stop=2, rank=0, world=2))
    r1 = list(StepBatches(10, 2, seed=5, start=0, stop=2, rank=1, world=2))
    single = [i for b in StepBatches(10, 4, seed=5, start=0, stop=2) for i in b]
    assert [i for b in zip(r0, r1) for part in b for i in part] == single  # ranks split each step


def test_dataset_items_and_collate():
    src = SynthSource([0], frames=2)
    ds = FrameDataset(src, 32, 48, augment=True)
    batch = collate([ds[(0, 1)], ds[(1, 2)]])
    assert batch.frames.shape == (2, 3, 3, 32, 48) and batch.frames_aug.shape == (2, 3, 3, 32, 48)
    assert batch.partial.shape == (2, 1, 32, 48) and batch.K.shape == (2, 3, 3)
    assert torch.equal(batch.image, batch.frames[:, 1])
    assert torch.equal(ds[(0, 7)]["frames_aug"], ds[(0, 7)]["frames_aug"])  # seeded
    moved = batch.to("cpu")
    assert isinstance(moved, Batch) and torch.equal(moved.partial, batch.partial)
    # the synthetic camera steps 0.6 m a frame, and its records say so
    assert torch.allclose(batch.travel, torch.full((2, 2), 0.6))
    d = record_travel(synth_record("x", travel=(0.5, None)))
    assert d[0] == 0.5 and math.isnan(d[1])
    assert all(math.isnan(v) for v in record_travel(SimpleNamespace(id="y")))  # no such field


def test_flip_mirrors_images_depth_and_principal_point():
    src = SynthSource([0], frames=1)
    plain = FrameDataset(src, 64, 96, augment=False)[(0, 0)]
    aug = FrameDataset(src, 64, 96, augment=True)
    for seed in range(20):
        item = aug[(0, seed)]
        if not torch.equal(item["partial"], plain["partial"]):
            assert torch.equal(item["partial"], plain["partial"].flip(-1))
            assert torch.equal(item["frames"], plain["frames"].flip(-1))
            assert float(item["K"][0, 2]) == pytest.approx(95 - float(plain["K"][0, 2]))
            return
    pytest.fail("no flip in 20 seeds")


def test_training_needs_neighbours():
    s = SynthSource([0], frames=1).sample(0)
    lone = replace(s, prev_image=None, next_image=None, record=synth_record("lone"))

    class One:
        def __len__(self):
            return 1

        def sample(self, i):
            return lone

    with pytest.raises(ModelError, match="t-1/t"):
        FrameDataset(One(), 64, 96, augment=False)[(0, 0)]
    assert (
        FrameDataset(One(), 64, 96, augment=False, need_neighbours=False)[(0, 0)]["frames"].shape[0]
        == 3
    )


def test_training_set_leaves_out_frames_without_both_neighbours():
    src = SynthSource([0], frames=3)

    class Records:
        records = (
            SimpleNamespace(prev_image=None, next_image="b.png"),  # a drive's first frame
            SimpleNamespace(prev_image="a.png", next_image="c.png"),
            SimpleNamespace(prev_image="b.png", next_image=None),  # its last frame
        )

        def __len__(self):
            return 3

        def sample(self, i):
            return src.sample(i)

    kept = with_neighbours(Records())
    assert len(kept) == 1 and kept.sample(0) is src.sample(1)
    assert kept.records[0].prev_image == "a.png"
    assert with_neighbours(src) is src  # no records: checked as samples are read


def test_loader_yields_batches():
    ds = FrameDataset(SynthSource([0], frames=3), 64, 96, augment=False)
    batches = list(make_loader(ds, StepBatches(len(ds), 2, 0, 0, 2), 0))
    assert len(batches) == 2 and batches[0].frames.shape[0] == 2
