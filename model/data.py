"""Training data: a torch Dataset over `dataset.store.DatasetReader`, the typed `Batch`, resizing
and Monodepth2's augmentations.

Every sample is resized to the network size (H, W) with its intrinsics scaled to match. Sparse
depth is resized by keeping, per target pixel, the nearest (smallest) measured depth that falls
in it, so no measurement is blended with "no measurement" (0) and none is invented.

Augmentation randomness comes from a per-item seed chosen by the sampler (`StepBatches`), never
from a global RNG, so a resumed run sees exactly the batches an uninterrupted one would.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, fields
from typing import Any, Protocol

import cv2
import numpy as np
import torch

from dataset.store import DatasetReader
from model.errors import ModelError
from rig.errors import LeadError


class SampleOrigin(Protocol):
    """Where a sample comes from (`dataset.store.SourceRecord`): the evaluation groups the
    near-duplicate frames of one capture's station."""

    @property
    def capture(self) -> str: ...

    @property
    def station(self) -> str | None: ...


class SampleRecord(Protocol):
    """The manifest fields model/ reads (`dataset.store.SampleRecord`)."""

    @property
    def id(self) -> str: ...

    @property
    def split(self) -> str: ...

    @property
    def resampling(self) -> str | None:
        """KITTI resampling mode (center | sparse | random | bottom) or None."""

    @property
    def prev_image(self) -> str | None:
        """The t-1 frame's path (and `next_image` the t+1 one's), None where the drive has none."""

    @property
    def next_image(self) -> str | None: ...

    @property
    def travel_m(self) -> tuple[float | None, float | None] | None:
        """Metres driven t-1 -> t and t -> t+1 (GNSS), each None where unknown; a record
        without the attribute counts as unknown (`record_travel`)."""

    @property
    def source(self) -> SampleOrigin: ...


class FrameSample(Protocol):
    """What model/ reads from a dataset sample (`dataset.store.Sample`): image (H, W, 3) uint8
    RGB; partial_depth (H, W) float32 metres, 0 = no measurement; gt (H, W) float32 metres,
    0 = invalid, or None; prev_image, next_image the t-1 and t+1 frames like image, or None;
    K (3, 3) pixels (images are used as stored: undistorted by the builder)."""

    @property
    def image(self) -> np.ndarray: ...

    @property
    def partial_depth(self) -> np.ndarray: ...

    @property
    def gt(self) -> np.ndarray | None: ...

    @property
    def prev_image(self) -> np.ndarray | None: ...

    @property
    def next_image(self) -> np.ndarray | None: ...

    @property
    def K(self) -> np.ndarray: ...

    @property
    def record(self) -> SampleRecord: ...


class SampleSource(Protocol):
    """Random access to samples (`dataset.store.DatasetReader(DS, split)`)."""

    def __len__(self) -> int: ...

    def sample(self, i: int) -> FrameSample: ...


@dataclass
class Batch:
    """A collated batch. frames: (B, 3, 3, H, W) float in [0, 1] for t-1, t, t+1 (clean, for the
    losses); frames_aug: the same with colour jitter (the networks' input); partial, gt: (B, 1,
    H, W) metres, 0 = none; K: (B, 3, 3) at (H, W); index: (B,) dataset indices; travel: (B, 2)
    metres driven t-1 -> t and t -> t+1, NaN where unknown (`SampleRecord.travel_m`)."""

    frames: torch.Tensor
    frames_aug: torch.Tensor
    partial: torch.Tensor
    gt: torch.Tensor
    K: torch.Tensor
    index: torch.Tensor
    travel: torch.Tensor

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Batch:
        return Batch(
            **{
                f.name: getattr(self, f.name).to(device, non_blocking=non_blocking)
                for f in fields(self)
            }
        )

    @property
    def image(self) -> torch.Tensor:
        """(B, 3, H, W) the clean frame t."""
        return self.frames[:, 1]


def resize_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """(h, w, 3) uint8 -> (height, width, 3) uint8 (area filter when shrinking)."""
    if image.shape[:2] == (height, width):
        return image
    shrink = height < image.shape[0] or width < image.shape[1]
    return cv2.resize(
        image, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    )


def resize_sparse_depth(depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """(h, w) metres, 0 = none -> (height, width): each measured pixel lands in the target pixel
    holding its centre; where several land, the nearest (smallest) depth wins (the one a
    camera would see). When enlarging, pixels no source centre maps to stay 0; dense inputs are
    then better resized by `resize_dense_depth`."""
    h, w = depth.shape
    if (h, w) == (height, width):
        return depth.astype(np.float32, copy=True)
    v, u = np.nonzero(depth > 0)
    ty = np.minimum(((v + 0.5) * height / h).astype(np.int64), height - 1)
    tx = np.minimum(((u + 0.5) * width / w).astype(np.int64), width - 1)
    out = np.full(height * width, np.inf, dtype=np.float32)
    np.minimum.at(out, ty * width + tx, depth[v, u].astype(np.float32))
    out[~np.isfinite(out)] = 0
    return out.reshape(height, width)


def scale_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics after resizing by (sx, sy), pixel-centre convention u' + 0.5 = s (u + 0.5)."""
    out = np.asarray(K, dtype=np.float64).copy()
    out[0, 0] *= sx
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 1] *= sy
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def colour_jitter(images: list[np.ndarray], rng: np.random.Generator) -> list[np.ndarray]:
    """Monodepth2's jitter, one draw for all frames: brightness, contrast, saturation in
    [0.8, 1.2] and hue in [-0.1, 0.1] of a turn, in a random order. uint8 in, uint8 out."""
    b, c, s = (float(v) for v in rng.uniform(0.8, 1.2, size=3))
    hue = float(rng.uniform(-0.1, 0.1))
    order = rng.permutation(4)
    out = []
    for im in images:
        x = im.astype(np.float32) / 255.0
        for op in order:
            if op == 0:
                x = x * b
            elif op == 1:
                mean = float(x.mean())
                x = (x - mean) * c + mean
            elif op == 2:
                grey = x @ np.array([0.299, 0.587, 0.114], np.float32)
                x = (x - grey[..., None]) * s + grey[..., None]
            else:
                hsv = cv2.cvtColor(np.clip(x, 0, 1), cv2.COLOR_RGB2HSV)  # H in degrees
                hsv[..., 0] = np.mod(hsv[..., 0] + hue * 360.0, 360.0)
                x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
            x = np.clip(x, 0, 1)
        out.append((x * 255.0 + 0.5).astype(np.uint8))
    return out


class FrameDataset(torch.utils.data.Dataset):
    """Items are (index, seed) pairs from `StepBatches`; each gives a dict of tensors that
    `collate` stacks into a `Batch`. `need_neighbours` requires t-1 and t+1 (training)."""

    def __init__(
        self,
        source: SampleSource,
        height: int,
        width: int,
        augment: bool,
        need_neighbours: bool = True,
    ) -> None:
        self.source, self.height, self.width = source, height, width
        self.augment, self.need_neighbours = augment, need_neighbours

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, key: tuple[int, int]) -> dict[str, Any]:
        index, seed = key
        s = self.source.sample(int(index))
        prev, nxt = s.prev_image, s.next_image
        if prev is None or nxt is None:
            if self.need_neighbours:
                raise ModelError(
                    f"sample {index} has no t-1/t+1 frame; self-supervised training needs both"
                )
            prev = s.image if prev is None else prev
            nxt = s.image if nxt is None else nxt
        h0, w0 = s.image.shape[:2]
        sx, sy = self.width / w0, self.height / h0
        imgs = [resize_image(im, self.height, self.width) for im in (prev, s.image, nxt)]
        partial = resize_sparse_depth(s.partial_depth, self.height, self.width)
        gt = (
            np.zeros_like(partial)
            if s.gt is None
            else resize_sparse_depth(s.gt, self.height, self.width)
        )
        K = scale_K(s.K, sx, sy)
        rng = np.random.default_rng(seed)
        aug = imgs
        if self.augment:
            if rng.random() < 0.5:
                imgs = [im[:, ::-1] for im in imgs]
                partial, gt = partial[:, ::-1], gt[:, ::-1]
                K = K.copy()
                K[0, 2] = self.width - 1 - K[0, 2]
            aug = colour_jitter(imgs, rng) if rng.random() < 0.5 else imgs

        def to_t(ims: list[np.ndarray]) -> torch.Tensor:
            return (
                torch.from_numpy(np.ascontiguousarray(np.stack(ims))).permute(0, 3, 1, 2).float()
                / 255.0
            )

        return {
            "frames": to_t(imgs),
            "frames_aug": to_t(aug),
            "partial": torch.from_numpy(np.ascontiguousarray(partial))[None].float(),
            "gt": torch.from_numpy(np.ascontiguousarray(gt))[None].float(),
            "K": torch.from_numpy(K).float(),
            "index": torch.tensor(int(index)),
            "travel": torch.tensor(record_travel(s.record), dtype=torch.float32),
        }


def record_travel(record: SampleRecord) -> tuple[float, float]:
    """A record's (t-1 -> t, t -> t+1) metres driven, NaN where unknown (records of sources
    that do not carry `travel_m` included)."""
    before, after = getattr(record, "travel_m", None) or (None, None)

    def metres(d: float | None) -> float:
        return float("nan") if d is None else float(d)

    return metres(before), metres(after)


def collate(items: list[dict[str, Any]]) -> Batch:
    return Batch(**{k: torch.stack([it[k] for it in items]) for k in items[0]})


class StepBatches(torch.utils.data.Sampler):
    """Batches of (index, augmentation seed) for global steps start..stop-1 of a run.

    The index stream is the concatenation of per-epoch permutations drawn from (seed, epoch);
    step s of rank r takes items [(s W + r) B, (s W + r + 1) B) of it (W processes, batch B),
    and item j's augmentation seed is derived from (seed, j). Both depend on the step alone, so
    resuming at step s replays the same batches.
    """

    def __init__(
        self,
        n: int,
        batch_size: int,
        seed: int,
        start: int,
        stop: int,
        rank: int = 0,
        world: int = 1,
    ) -> None:
        if n <= 0:
            raise ModelError("the training split has no sample")
        self.n, self.b, self.seed, self.start, self.stop = n, batch_size, seed, start, stop
        self.rank, self.world = rank, world

    def __len__(self) -> int:
        return max(0, self.stop - self.start)

    def _item(self, j: int) -> tuple[int, int]:
        epoch, pos = divmod(j, self.n)
        perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
        aug_seed = int(np.random.default_rng([self.seed, 1, j]).integers(2**63 - 1))
        return int(perm[pos]), aug_seed

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        for step in range(self.start, self.stop):
            first = (step * self.world + self.rank) * self.b
            yield [self._item(j) for j in range(first, first + self.b)]


def make_loader(
    dataset: FrameDataset, batches: StepBatches, num_workers: int
) -> torch.utils.data.DataLoader:
    return torch.utils.data.DataLoader(
        dataset,
        batch_sampler=batches,
        num_workers=num_workers,
        collate_fn=collate,
        persistent_workers=False,
        # Its own generator: creating an iterator must not draw from torch's global RNG,
        # or a resumed run's dropout and augmentation draws would shift by one.
        generator=torch.Generator().manual_seed(0),
    )


def worker_errors(loader: torch.utils.data.DataLoader) -> Iterator[Batch]:
    """The loader's batches; a package error raised in a loader worker comes out with its own
    message (torch re-raises it with the worker's traceback as the message)."""
    try:
        yield from loader
    except LeadError as err:
        text = str(err)
        if "Original Traceback" not in text:
            raise
        last = text.rstrip().splitlines()[-1]
        raise type(err)(last.split(": ", 1)[1] if ": " in last else last) from None


class SubsetSource:
    """The samples `index` of `source`, in that order, with the source's sample API (and its
    `records`, when it has them)."""

    def __init__(self, source: SampleSource, index: list[int]) -> None:
        self.source, self.index = source, list(index)
        records = getattr(source, "records", None)
        self.records = None if records is None else [records[i] for i in self.index]

    def __len__(self) -> int:
        return len(self.index)

    def sample(self, i: int) -> FrameSample:
        return self.source.sample(self.index[i])


def with_neighbours(source: SampleSource) -> SampleSource:
    """The samples of `source` whose records name both a t-1 and a t+1 frame (the first and last
    frame of a drive have only one neighbour; the builder still makes them train samples). A
    source without `records` is returned as it is: its samples are checked as they are read."""
    records = getattr(source, "records", None)
    if records is None:
        return source
    keep = [i for i, r in enumerate(records) if r.prev_image and r.next_image]
    return source if len(keep) == len(records) else SubsetSource(source, keep)


def open_split(ds: str | os.PathLike[str], split: str) -> DatasetReader:
    """The samples of one split of a dataset folder (a `SampleSource` with its records)."""
    return DatasetReader(ds, split)
