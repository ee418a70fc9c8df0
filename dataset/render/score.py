"""How a rendered ground truth compares with the true depth of a scene (a simulator's): mean
relative error, share of leaks, coverage."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dataset.errors import RenderError


@dataclass(frozen=True)
class GroundTruthScore:
    """How a rendered ground truth compares with the true depth of the scene.

    mean_rel_error: mean |gt - truth| / truth over valid gt pixels that have a truth.
    leak_fraction: share of valid gt pixels off by more than `leak_rel` (relative), counting gt
        depth where the truth has none (sky) as off.
    coverage: share of the pixels with a true depth in (0, coverage_range_m] that have a valid gt.
    n_valid: valid gt pixels; n_seen: pixels with a true depth within the coverage range.
    """

    mean_rel_error: float
    leak_fraction: float
    coverage: float
    n_valid: int
    n_seen: int

    def passes(
        self,
        *,
        max_rel_error: float = 0.005,
        max_leak_fraction: float = 0.005,
        min_coverage: float = 0.70,
    ) -> bool:
        """The targets of the ground truth: mean relative error < 0.5 %, leaks <= 0.5 %,
        coverage >= 70 %."""
        return (
            self.mean_rel_error < max_rel_error
            and self.leak_fraction <= max_leak_fraction
            and self.coverage >= min_coverage
        )


def score_ground_truth(
    gt: np.ndarray,
    truth: np.ndarray,
    *,
    leak_rel: float = 0.05,
    coverage_range_m: float = 300.0,
) -> GroundTruthScore:
    """The three figures of a ground truth against the true depth (both (H, W) metres, 0 =
    none): mean relative error, share of leaks (off by more than `leak_rel`), and coverage of the
    pixels the camera sees within `coverage_range_m`."""
    gt = np.asarray(gt, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    if gt.shape != truth.shape or gt.ndim != 2:
        raise RenderError(f"score_ground_truth: shapes differ: {gt.shape} vs {truth.shape}")
    valid = (gt > 0) & np.isfinite(gt)
    has_truth = (truth > 0) & np.isfinite(truth)
    both = valid & has_truth
    rel = np.abs(gt[both] - truth[both]) / truth[both]
    n_valid = int(valid.sum())
    leaks = int((rel > leak_rel).sum()) + int((valid & ~has_truth).sum())
    seen = has_truth & (truth <= coverage_range_m)
    n_seen = int(seen.sum())
    return GroundTruthScore(
        mean_rel_error=float(rel.mean()) if rel.size else 0.0,
        leak_fraction=leaks / n_valid if n_valid else 0.0,
        coverage=float((valid & seen).sum() / n_seen) if n_seen else 0.0,
        n_valid=n_valid,
        n_seen=n_seen,
    )
