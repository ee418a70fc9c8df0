"""The registration's figures on hand-made inputs: the conditioning of point-to-plane systems
(boxes against walls) and the verdict's reasons."""

from __future__ import annotations

import numpy as np
import pytest

from dataset.calibration.config import QualityThresholds
from dataset.calibration.quality import Quality, block_bootstrap, conditioning, error_bound, verdict
from dataset.calibration.rays import RayCheck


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
    base = {"fitness": 0.9, "rays": RayCheck(900, 50, 40, 10), "scan_step_deg": 0.1,
            "inlier_rmse_m": 0.02, "overlap": 0.8, "conditioning": good,
            "settled_m": 0.0, "settled_deg": 0.0, "n_source": 1000, "n_target": 1000,
            "residuals_m": np.zeros(10)}  # fmt: skip
    base.update(changes)
    return Quality(**base)


def test_verdict_names_every_failed_check():
    t = QualityThresholds()
    assert verdict(_quality(), t) == ()
    # a low fitness and overlap alone (a coarse or partial scan) are no reason to reject
    assert verdict(_quality(fitness=0.2, overlap=0.1, rays=RayCheck(300, 20, 600, 80)), t) == ()
    bad = _quality(rays=RayCheck(150, 100, 0, 0), inlier_rmse_m=0.2, settled_m=0.01)
    reasons = verdict(bad, t)
    assert [r.split(" ")[0] for r in reasons] == ["contradicted", "too", "inlier", "not"]
    assert "saw through 40% of the MEMS points" in reasons[0]
    assert "51.5 mm (2.5 x both sensors' noise)" in reasons[2]
    # the noise the residual is judged by is the sensors'
    noisy = t.model_copy(update={"mems_sigma_m": 0.1})
    assert [r.split(" ")[0] for r in verdict(bad, noisy)] == ["contradicted", "too", "not"]
    assert verdict(_quality(rays=RayCheck(0, 0, 10, 990)), t) == (
        "no overlap: no MEMS point lies where the scan's rays stopped (within 62 mm)",
    )


def _box_system(noise_m: float, n: int = 4000):
    """Correspondences on the three faces of a box 20 m away, residuals of `noise_m`."""
    rng = np.random.default_rng(3)
    p, nrm = zip(*[_plane(rng, normal, 20.0, n) for normal in np.eye(3)])
    p, nrm = np.vstack(p), np.vstack(nrm)
    return p, nrm, noise_m * rng.standard_normal(len(p)), np.ones(len(p))


def test_block_bootstrap_grows_with_the_noise_and_shrinks_with_the_blocks_seen():
    t = QualityThresholds()
    quiet = block_bootstrap(*_box_system(0.01), t)
    loud = block_bootstrap(*_box_system(0.04), t)
    assert loud[0] == pytest.approx(4 * quiet[0], rel=1e-6)
    assert loud[1] == pytest.approx(4 * quiet[1], rel=1e-6)
    # the same residuals in one block per face: a pose barely constrained by three patches
    coarse = block_bootstrap(*_box_system(0.01), t.model_copy(update={"bound_block_m": 1000.0}))
    assert coarse[1] > quiet[1]
    assert block_bootstrap(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3), np.ones(3), t) == (
        float("inf"),
        float("inf"),
    )


def test_error_bound_adds_what_every_patch_shares():
    t = QualityThresholds()
    assert error_bound((0.003, 0.004), (0.0, 0.0), t) == pytest.approx((0.003, 0.004))
    assert error_bound((0.0, 0.0), (0.01, 0.002), t) == pytest.approx((0.028, 0.0056))
    two = t.model_copy(update={"bound_spread_factor": 2.0})
    assert error_bound((0.003, 0.0), (0.002, 0.0), two)[0] == pytest.approx(0.005)
