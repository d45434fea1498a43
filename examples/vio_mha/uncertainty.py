"""Laplace uncertainty for a trained odometry network, through the library's public API only.

``fit_laplace`` (diagonal MC Fisher, the paper's choice) on the training windows, ``tune`` of N and τ on
validation windows (nominal and degraded), then T = 30 parameter samples: every sampled relative-pose
sequence is composed into a sampled trajectory, which gives a position variance along the path.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import chain

import numpy as np
import torch
from torch import Tensor, nn
from torch.func import functional_call

import laplace_toolkit as lt
from laplace_toolkit import metrics

from .data.degrade import Degradation
from .data.windows import SequenceTensors
from .evaluate import window_batches
from .geometry import integrate


class ChainLoader:
    """Several loaders read one after the other (e.g. nominal and degraded validation windows)."""

    def __init__(self, *loaders):
        self.loaders = loaders

    def __iter__(self):
        return chain(*self.loaders)

    def __len__(self) -> int:
        return sum(len(x) for x in self.loaders)


@torch.no_grad()
def sampled_relative(posterior: lt.Posterior, model: nn.Module, seq: SequenceTensors, n_samples: int = 30,
                     window: int = 10, degrade: Degradation | None = None, seed: int = 0, degrade_seed: int = 0
                     ) -> Tensor:
    """Relative poses (S, F−1, 6) of ``seq`` under S posterior parameter sets (via ``functional_call``)."""
    model.eval()
    batches = list(window_batches(seq, window, 16, degrade, degrade_seed))
    out = []
    for params in posterior.sample(n_samples, seed=seed):
        rel = [functional_call(model, params, (images, imu)).flatten(0, 1) for (images, imu), _, _ in batches]
        out.append(torch.cat(rel))
    return torch.stack(out)


@dataclass
class SequenceUncertainty:
    """Samples and summaries of one sequence under one degradation."""

    name: str
    degradation: str
    relative: Tensor          # (S, F−1, 6) sampled relative poses
    targets: Tensor           # (F−1, 6)
    noise_variance: Tensor    # (6,)
    trajectories: np.ndarray = field(init=False)  # (S, F, 4, 4)

    def __post_init__(self):
        self.trajectories = integrate(self.relative.double()).numpy()

    @property
    def mean(self) -> Tensor:
        return self.relative.mean(0)

    @property
    def variance(self) -> Tensor:
        """Epistemic variance of the relative poses (F−1, 6)."""
        return self.relative.var(0)

    @property
    def std(self) -> Tensor:
        return self.variance.sqrt()

    @property
    def error(self) -> Tensor:
        return (self.mean - self.targets).abs()

    def position_mean_std(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean (F, 3) and std (F, 3) of the sampled trajectories' positions."""
        p = self.trajectories[:, :, :3, 3]
        return p.mean(0), p.std(0, ddof=1)


def summarise(items: list[SequenceUncertainty]) -> dict:
    """Spearman(error, std) per output, and mean predicted std, pooled over sequences."""
    err = torch.cat([u.error for u in items])
    std = torch.cat([u.std for u in items])
    mean = torch.cat([u.mean for u in items])
    var = torch.cat([u.variance for u in items])
    tgt = torch.cat([u.targets for u in items])
    total = var + items[0].noise_variance
    return {
        "spearman": metrics.error_std_spearman(mean, var, tgt, per_dim=True).tolist(),
        "mean_std": std.mean(0).tolist(),
        "mean_error": err.mean(0).tolist(),
        "nll": float(metrics.gaussian_nll(mean, total, tgt)),
        "miscalibration": float(metrics.miscalibration_area(mean, total, tgt)),
        "end_position_std": float(np.mean([np.linalg.norm(u.position_mean_std()[1][-1]) for u in items])),
    }
