"""Regression metrics for predictive uncertainty, on tensors.

Every function takes ``mean``, ``variance`` (the predictive variance, e.g. ``Prediction.total_variance``)
and ``target`` of one shape ``[B, ..., D]`` and returns the average over all elements, or one value per
output dimension (the last) with ``per_dim=True``; a 1-D ``[B]`` is one output per sample (``D = 1``).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from scipy import stats
from torch import Tensor


def _columns(x: Tensor) -> Tensor:
    """``[B, ..., D]`` → ``[M, D]``, one column per output dimension; ``[B]`` → ``[B, 1]``."""
    return x.reshape(-1, 1) if x.dim() < 2 else x.reshape(-1, x.shape[-1])


def _reduce(x: Tensor, per_dim: bool) -> Tensor:
    return _columns(x).mean(0) if per_dim else x.mean()


def _check(mean: Tensor, variance: Tensor, target: Tensor) -> None:
    if mean.shape != target.shape or variance.shape != mean.shape:
        raise ValueError(f"mean {tuple(mean.shape)}, variance {tuple(variance.shape)} and target "
                         f"{tuple(target.shape)} must have one shape")
    bad = ~(variance > 0)  # NaN compares false
    if bad.any():
        raise ValueError(f"variance must be positive; {int(bad.sum())} of its {variance.numel()} values are not "
                         f"({int(variance.isnan().sum())} NaN)")


def gaussian_nll(mean: Tensor, variance: Tensor, target: Tensor, per_dim: bool = False) -> Tensor:
    """``0.5·log(2πσ²) + (y − μ)² / (2σ²)``, averaged."""
    _check(mean, variance, target)
    return _reduce(0.5 * (torch.log(2 * math.pi * variance) + (target - mean) ** 2 / variance), per_dim)


def crps(mean: Tensor, variance: Tensor, target: Tensor, per_dim: bool = False) -> Tensor:
    """CRPS of a Gaussian: ``σ·[z(2Φ(z) − 1) + 2φ(z) − 1/√π]`` with ``z = (y − μ)/σ``, averaged."""
    _check(mean, variance, target)
    sd = variance.sqrt()
    z = (target - mean) / sd
    normal = torch.distributions.Normal(torch.zeros((), dtype=z.dtype), torch.ones((), dtype=z.dtype))
    pdf = torch.exp(normal.log_prob(z))
    value = sd * (z * (2 * normal.cdf(z) - 1) + 2 * pdf - 1 / math.sqrt(math.pi))
    return _reduce(value, per_dim)


def coverage(mean: Tensor, variance: Tensor, target: Tensor, levels: Sequence[float] | Tensor,
             per_dim: bool = False) -> Tensor:
    """Fraction of targets inside the central interval of each level: ``[L]`` (``[L, D]`` per dim)."""
    _check(mean, variance, target)
    lv = torch.as_tensor(levels, dtype=mean.dtype)
    if ((lv <= 0) | (lv >= 1)).any():
        raise ValueError(f"levels must lie in (0, 1), got {lv.tolist()}")
    z = torch.as_tensor(stats.norm.ppf(0.5 + lv.numpy() / 2), dtype=mean.dtype)
    score = _columns((target - mean).abs() / variance.sqrt())
    inside = (score[None] <= z.view(-1, 1, 1)).to(mean.dtype)  # [L, M, D]
    return inside.mean(1) if per_dim else inside.mean((1, 2))


def miscalibration_area(mean: Tensor, variance: Tensor, target: Tensor, n_levels: int = 99,
                        per_dim: bool = False) -> Tensor:
    """Mean ``|coverage(p) − p|`` over ``n_levels`` evenly spaced levels in (0, 1): the area between the
    calibration curve and the diagonal (0 = calibrated, 0.5 = worst)."""
    if isinstance(n_levels, bool) or not isinstance(n_levels, int) or n_levels < 1:
        raise ValueError(f"n_levels must be a whole number at least 1, got {n_levels!r}")
    lv = torch.linspace(0, 1, n_levels + 2, dtype=mean.dtype)[1:-1]
    cov = coverage(mean, variance, target, lv, per_dim)
    return (cov - (lv[:, None] if per_dim else lv)).abs().mean(0)


def sharpness(variance: Tensor, per_dim: bool = False) -> Tensor:
    """Mean predicted standard deviation."""
    return _reduce(variance.sqrt(), per_dim)


def error_std_spearman(mean: Tensor, variance: Tensor, target: Tensor, per_dim: bool = False) -> Tensor:
    """Spearman rank correlation between ``|y − μ|`` and ``σ`` (positive: errors and uncertainty agree)."""
    _check(mean, variance, target)
    err = _columns((target - mean).abs()).cpu().numpy()
    sd = _columns(variance.sqrt()).cpu().numpy()
    if per_dim:
        return torch.tensor([stats.spearmanr(err[:, d], sd[:, d]).statistic for d in range(err.shape[1])],
                            dtype=mean.dtype)
    return torch.tensor(float(stats.spearmanr(err.reshape(-1), sd.reshape(-1)).statistic), dtype=mean.dtype)


def summary(mean: Tensor, variance: Tensor, target: Tensor) -> dict[str, float]:
    """All scalar metrics at once: nll, crps, miscalibration area, sharpness, spearman, rmse."""
    return {
        "nll": float(gaussian_nll(mean, variance, target)),
        "crps": float(crps(mean, variance, target)),
        "miscalibration_area": float(miscalibration_area(mean, variance, target)),
        "sharpness": float(sharpness(variance)),
        "spearman": float(np.nan_to_num(float(error_std_spearman(mean, variance, target)))),
        "rmse": float(((target - mean) ** 2).mean().sqrt()),
    }
