"""A tiny synthetic driving scene for the model tests, ray-cast in numpy: a textured ground
plane, textured boxes on both sides and a far wall, seen by a camera that drives forward, so
photometric self-supervision has real signal. Partial depth is a centre (or bottom) crop of
the ground truth, as the KITTI resampling modes of the paper.

Camera frame: x right, y down, z forward (metres). World frame = the camera frame at frame 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dataset.store import IntrinsicsRecord, Sample, SampleRecord, SourceRecord


def synth_record(
    sid: str,
    K: np.ndarray | None = None,
    size: tuple[int, int] = (64, 96),
    split: str = "train",
    mode: str | None = "center",
    travel: tuple[float | None, float | None] | None = None,
    capture: str = "synthetic",
    frame: str = "000",
    has_gt: bool = False,
) -> SampleRecord:
    """A manifest line (`dataset.store.SampleRecord`) of a synthetic sample: its files under
    images/, partial/ and gt/ named after the id, its neighbours `<id>_prev` and `<id>_next`."""
    height, width = size
    K = intrinsics(height, width) if K is None else K
    intr = IntrinsicsRecord(
        width=width, height=height, fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2]
    )
    return SampleRecord(
        id=sid,
        split=split,
        image=f"images/{capture}/{sid}.png",
        partial_depth=f"partial/{sid}.tif",
        gt=f"gt/{sid}.tif" if has_gt else None,
        prev_image=f"images/{capture}/{sid}_prev.png",
        next_image=f"images/{capture}/{sid}_next.png",
        intrinsics=intr,
        source=SourceRecord(kind="lead", capture=capture, frame=frame),
        resampling=mode,
        travel_m=travel,
    )


def _texture(
    a: np.ndarray, b: np.ndarray, colour: np.ndarray, freq: float, phase: float
) -> np.ndarray:
    """Smooth multi-frequency pattern in surface coordinates (a, b) metres -> (N, 3) in [0, 1]."""
    t = (
        0.5
        + 0.18 * np.sin(freq * a + phase) * np.cos(freq * 0.7 * b)
        + 0.12 * np.sin(freq * 2.3 * a + 1.7 * b + phase)
        + 0.08 * np.sign(np.sin(freq * 0.5 * a) * np.sin(freq * 0.5 * b))
    )
    return np.clip(t[:, None] * colour[None, :], 0, 1)


@dataclass(frozen=True)
class Scene:
    boxes: np.ndarray  # (M, 2, 3) min/max corners, world frame
    colours: np.ndarray  # (M + 2, 3): boxes, ground, wall
    phases: np.ndarray  # (M + 2,)
    ground_y: float
    wall_z: float


def make_scene(seed: int, n_boxes: int = 8) -> Scene:
    rng = np.random.default_rng(seed)
    boxes = []
    for k in range(n_boxes):
        side = -1 if k % 2 == 0 else 1
        x0 = side * rng.uniform(2.5, 6.0)
        w = rng.uniform(1.0, 3.0)
        z0 = rng.uniform(6.0, 45.0)
        d = rng.uniform(1.5, 6.0)
        h = rng.uniform(1.0, 5.0)
        lo = np.array([min(x0, x0 + side * w), 1.5 - h, z0])
        hi = np.array([max(x0, x0 + side * w), 1.5, z0 + d])
        boxes.append([lo, hi])
    colours = rng.uniform(0.4, 1.0, size=(n_boxes + 2, 3))
    return Scene(np.array(boxes), colours, rng.uniform(0, 6.28, n_boxes + 2), 1.5, 70.0)


def render(
    scene: Scene, K: np.ndarray, height: int, width: int, cam_z: float, ss: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """RGB (H, W, 3) uint8 and depth (H, W) float32 metres of a camera at (0, 0, cam_z).

    The image is rendered at `ss` times the size and area-averaged (anti-aliased, as a camera
    integrates over its pixels; point-sampled textures alias and ruin photometric losses); the
    depth is the sample nearest each pixel centre.
    """
    if ss > 1:
        Ks = K.copy()
        Ks[:2, :2] *= ss
        Ks[:2, 2] = (K[:2, 2] + 0.5) * ss - 0.5
        img, depth = render(scene, Ks, height * ss, width * ss, cam_z, ss=1)
        img = img.astype(np.float64).reshape(height, ss, width, ss, 3).mean(axis=(1, 3))
        return (img + 0.5).astype(np.uint8), depth[ss // 2 :: ss, ss // 2 :: ss].copy()
    v, u = np.mgrid[0:height, 0:width]
    rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])  # z = 1
    rays = rays.T  # (N, 3), depth = t
    origin = np.array([0.0, 0.0, cam_z])
    n = rays.shape[0]
    best = np.full(n, np.inf)
    obj = np.full(n, -1)
    # Ground plane y = ground_y (rays going down).
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = (scene.ground_y - origin[1]) / rays[:, 1]
    hit = (rays[:, 1] > 1e-6) & (tg > 0)
    best[hit], obj[hit] = tg[hit], len(scene.boxes)
    # Far wall z = wall_z.
    tw = (scene.wall_z - origin[2]) / rays[:, 2]
    hit = tw < best
    best[hit], obj[hit] = tw[hit], len(scene.boxes) + 1
    for k, (lo, hi) in enumerate(scene.boxes):
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo[None] - origin[None]) / rays
            t2 = (hi[None] - origin[None]) / rays
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tmax >= tmin) & (tmin > 0) & (tmin < best)
        best[hit], obj[hit] = tmin[hit], k
    pts = origin[None] + rays * best[:, None]
    rgb = np.zeros((n, 3))
    for k in range(len(scene.boxes) + 2):
        m = obj == k
        if not m.any():
            continue
        p = pts[m]
        if k == len(scene.boxes):  # ground: texture in (x, z)
            a, b = p[:, 0], p[:, 2]
        elif k == len(scene.boxes) + 1:  # wall: (x, y)
            a, b = p[:, 0], p[:, 1]
        else:  # box faces: the two coordinates that vary most on the face
            a, b = p[:, 2] + p[:, 0], p[:, 1]
        freq = 0.4 if k == len(scene.boxes) + 1 else 1.5  # the far wall coarser, or it aliases
        rgb[m] = _texture(a, b, scene.colours[k], freq, scene.phases[k])
    img = (rgb.reshape(height, width, 3) * 255 + 0.5).astype(np.uint8)
    return img, best.reshape(height, width).astype(np.float32)


def intrinsics(height: int, width: int) -> np.ndarray:
    f = 0.9 * width
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


def partial_from_gt(gt: np.ndarray, mode: str = "center", frac: float = 0.35) -> np.ndarray:
    """The partial-depth input: ground truth kept inside a centre or bottom-centre crop."""
    h, w = gt.shape
    ch, cw = max(2, int(h * frac)), max(2, int(w * frac))
    y0 = (h - ch) // 2 if mode == "center" else h - ch
    x0 = (w - cw) // 2
    out = np.zeros_like(gt)
    out[y0 : y0 + ch, x0 : x0 + cw] = gt[y0 : y0 + ch, x0 : x0 + cw]
    return out


class SynthSource:
    """Samples of one or more drives: frame i of drive d sees its neighbours at cam_z -/+ step.
    Implements `model.data.SampleSource`."""

    def __init__(
        self,
        seeds: list[int],
        frames: int = 4,
        height: int = 64,
        width: int = 96,
        step: float = 0.6,
        mode: str = "center",
    ) -> None:
        self.K = intrinsics(height, width)
        self.items = []
        for seed in seeds:
            scene = make_scene(seed)
            for f in range(frames):
                self.items.append((scene, 1.0 + f * step, seed))
        self.height, self.width, self.step, self.mode = height, width, step, mode
        self._cache: dict[int, Sample] = {}

    def __len__(self) -> int:
        return len(self.items)

    def sample(self, i: int) -> Sample:
        if i not in self._cache:
            scene, z, seed = self.items[i]
            img, gt = render(scene, self.K, self.height, self.width, z)
            prev, _ = render(scene, self.K, self.height, self.width, z - self.step)
            nxt, _ = render(scene, self.K, self.height, self.width, z + self.step)
            size = (self.height, self.width)
            rec = synth_record(
                f"s{seed}_{i:04d}", self.K, size, mode=self.mode, travel=(self.step, self.step)
            )
            intr = rec.intrinsics.intrinsics()
            partial = partial_from_gt(gt, self.mode)
            self._cache[i] = Sample(img, partial, gt, prev, nxt, self.K.copy(), intr, rec)
        return self._cache[i]


def write_dataset(
    ds,
    train_seeds: list[int],
    test_seeds: list[int],
    frames: int = 4,
    height: int = 64,
    width: int = 96,
    mode: str = "center",
    travel: bool = True,
):
    """A dataset folder in the store's format (`dataset.store`): every frame of the train drives
    with its neighbours, and the test drives' frames with ground truth; with `travel`, the
    metres driven to the neighbours (`travel_m`)."""
    from pathlib import Path

    from dataset.store import ManifestWriter, encode_png, init_dataset, write_depth, write_splits
    from rig.files import atomic_write

    ds = Path(ds)
    init_dataset(ds)
    K = intrinsics(height, width)
    records = []
    with ManifestWriter(ds) as writer:
        for split, seeds in (("train", train_seeds), ("test", test_seeds)):
            for seed in seeds:
                scene = make_scene(seed)
                step = 0.6
                for f in range(frames):
                    z = 1.0 + f * step
                    sid = f"{split}_s{seed}_f{f:03d}"
                    rec = synth_record(
                        sid,
                        K,
                        (height, width),
                        split,
                        mode,
                        (step, step) if travel else None,
                        f"synthetic-{seed}",
                        f"{f:03d}",
                        has_gt=split == "test",
                    )
                    img, gt = render(scene, K, height, width, z)
                    for path, dz in ((rec.prev_image, -step), (rec.next_image, step)):
                        im, _ = render(scene, K, height, width, z + dz)
                        atomic_write(ds / str(path), encode_png(im), fsync=False)
                    atomic_write(ds / rec.image, encode_png(img), fsync=False)
                    write_depth(ds / rec.partial_depth, partial_from_gt(gt, mode), fsync=False)
                    if rec.gt is not None:
                        write_depth(ds / rec.gt, gt, fsync=False)
                    writer.append(rec)
                    records.append(rec)
    write_splits(ds, records)
    return ds
