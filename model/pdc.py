"""PDC, probabilistic derivation and composition (paper §3.4), and the uncertainty map (§3.3).

samples: (N, B, 1, h, w) depth maps in metres, the N dropout samples of one stage's generator.
"""

from __future__ import annotations

import torch


def pdc_select(
    samples: torch.Tensor, previous: torch.Tensor, partial: torch.Tensor, lam: float
) -> torch.Tensor:
    """Paper Eq. (4), per pixel:

        D_i = argmin_{d_k in p_i} |(d_k - D_{i-1}) sign(D_{i-1})| + lam |(d_k - D_{s,i}) sign(D_{s,i})|

    previous: D_{i-1} padded into this stage's crop (0 outside the previous crop);
    partial: D_{s,i}, the partial depth cropped to this stage (0 = no measurement); both
    (B, 1, h, w) metres. Returns (B, 1, h, w).

    Where neither D_{i-1} nor D_{s,i} is defined (the ring this stage adds) every sample costs 0
    and the argmin is a tie; there we take the mean of the samples, the paper's "simple way to
    generate the final depth map" (§3.4), rather than an arbitrary first sample.
    """
    prev_on = (previous > 0).to(samples.dtype)
    part_on = (partial > 0).to(samples.dtype)
    cost = (samples - previous).abs() * prev_on + lam * (samples - partial).abs() * part_on
    idx = cost.argmin(dim=0, keepdim=True)  # (1, B, 1, h, w)
    chosen = torch.gather(samples, 0, idx)[0]
    constrained = (prev_on + part_on) > 0
    return torch.where(constrained, chosen, samples.mean(dim=0))


def uncertainty(samples: torch.Tensor) -> torch.Tensor:
    """Paper Eq. (2): U = sigma(p) = sqrt(1/N sum_k (d_k - mu(p))^2), the population standard
    deviation of the N samples (the printed equation drops the square; the text says "standard
    deviation"). samples: (N, B, 1, h, w) -> (B, 1, h, w) metres."""
    return samples.std(dim=0, correction=0)
