"""The registration's figures on hand-made inputs: the conditioning of point-to-plane systems
(boxes against walls) and the verdict's reasons."""

from __future__ import annotations

import numpy as np

from dataset.calibration.config import QualityThresholds
from dataset.calibration.quality import Quality, conditioning, verdict


def _plane(rng, normal, offset, n=3000):
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.cross(normal, [0.3, 0.5, 0.8])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    a, b = rng.uniform(-10, 10, (2, n))
    return offset * normal + a[:, None] * u + b[:, None] * v, np.tile(normal, (n, 1))


def _conditioning(planes):
    rng = np.random.default_rng(0)
    p, n = zip(*[_plane(rng, normal, 20.0) for normal in planes])
    p, n = np.vstack(p), np.vstack(n)
    return conditioning(p, n, np.zeros(len(p)), np.ones(len(p)), np.eye(3), 28.65)


def test_conditioning_separates_boxes_from_walls():
    box = _conditioning([(1, 0, 0), (0, 1, 0), (0, 0, 1)])
    wall = _conditioning([(1, 0, 0)])
    corner = _conditioning([(1, 0, 0), (0, 0, 1)])
    assert box.ratio > 1e-3
    assert wall.ratio < 1e-9 and corner.ratio < 1e-9
    # two planes leave the translation along their intersection line (y) free
    assert corner.weak.startswith("translation along") and abs(corner.weak_vector[1]) > 0.99


def _quality(**changes) -> Quality:
    good = _conditioning([(1, 0, 0), (0, 1, 0), (0, 0, 1)])
    base = {"fitness": 0.9, "inlier_rmse_m": 0.02, "overlap": 0.8, "conditioning": good,
            "settled_m": 0.0, "settled_deg": 0.0, "n_source": 1000, "n_target": 1000,
            "residuals_m": np.zeros(10)}  # fmt: skip
    base.update(changes)
    return Quality(**base)


def test_verdict_names_every_failed_check():
    t = QualityThresholds()
    assert verdict(_quality(), t) == ()
    reasons = verdict(_quality(fitness=0.2, inlier_rmse_m=0.2, overlap=0.1, settled_m=0.01), t)
    assert [r.split(" ")[0] for r in reasons] == ["fitness", "inlier", "overlap", "not"]
    assert verdict(_quality(fitness=0.0), t) == (
        "no overlap: no MEMS point has a TLS point within 0.5 m",
    )
