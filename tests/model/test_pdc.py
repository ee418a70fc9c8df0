"""PDC on small hand-made tensors: Eq. (4), the per-pixel composition, and Eq. (2), the
uncertainty map."""

from __future__ import annotations

import math

import pytest
import torch

from model.pdc import pdc_select, uncertainty


def _t(rows) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float32)[None, None]


SAMPLES = torch.tensor(
    [[9.0, 11.0, 11.0, 1.0], [12.0, 12.0, 14.0, 2.0], [10.5, 13.0, 12.5, 6.0]]
).view(3, 1, 1, 1, 4)


def test_eq4_pdc_per_pixel_choice():
    previous = _t([[10, 10, 0, 0]])
    partial = _t([[0, 12, 12, 0]])
    out = pdc_select(SAMPLES, previous, partial, lam=2.0)
    # px0: |d - 10| -> 1, 2, 0.5 -> 10.5.  px1: |d - 10| + 2|d - 12| -> 3, 2, 5 -> 12.
    # px2: 2|d - 12| -> 2, 4, 1 -> 12.5.   px3: unconstrained, all tie -> the mean of 1, 2, 6.
    assert out.flatten().tolist() == [10.5, 12.0, 12.5, 3.0]


def test_eq4_lambda_trades_previous_stage_against_partial_depth():
    previous, partial = _t([[10.0]]), _t([[13.0]])
    samples = torch.tensor([10.2, 12.9]).view(2, 1, 1, 1, 1)
    assert float(pdc_select(samples, previous, partial, lam=0.1)) == pytest.approx(10.2)
    assert float(pdc_select(samples, previous, partial, lam=10.0)) == pytest.approx(12.9)


def test_eq2_uncertainty_is_population_std():
    u = uncertainty(SAMPLES).flatten()
    assert u[3].item() == pytest.approx(math.sqrt(((1 - 3) ** 2 + (2 - 3) ** 2 + (6 - 3) ** 2) / 3))
    assert u[0].item() == pytest.approx(float(torch.tensor([9.0, 12.0, 10.5]).std(correction=0)))
