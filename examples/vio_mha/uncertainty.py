"""Laplace uncertainty for a trained odometry network, through the library's public API only.

A posterior's S parameter samples (``functional_call``) give, per relative pose, the epistemic variance of
the predicted mean; the noise is the model's own ``e^s`` (``mha_nll``) or the learned constant noise. The
predictive std is ``sqrt(epistemic + noise)``. Sampled trajectories compose, per parameter sample, the
sampled relative poses ``μ_θ + sqrt(noise_θ)·ε``, which gives a position spread along the path.

Every summary is taken on the intervals a corruption hit (``Hits.interval``): the std ratio compares the
same intervals degraded and nominal.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor
from torch.func import functional_call

import laplace_toolkit as lt
from laplace_toolkit import metrics

from .data.windows import SequenceTensors
from .evaluate import window_batches
from .geometry import integrate
from .models import OdometryNet


@torch.no_grad()
def sampled_outputs(posterior: lt.Posterior, model: OdometryNet, seq: SequenceTensors, n_samples: int = 30,
                    window: int = 10, seed: int = 0) -> Tensor:
    """Network outputs (S, F−1, K) of ``seq`` under S posterior parameter sets (K = 6, or 12 for ``mha_nll``)."""
    model.eval()
    batches = list(window_batches(seq, window, 16))
    out = []
    for params in posterior.sample(n_samples, seed=seed):
        rel = [functional_call(model, params, (images, imu)).flatten(0, 1) for (images, imu), _, _ in batches]
        out.append(torch.cat(rel))
    return torch.stack(out)


@dataclass
class SequenceUncertainty:
    """Samples and summaries of one sequence under one condition.

    ``outputs`` (S, F−1, K): sampled network outputs; ``noise_variance`` (6,): the constant noise (used when
    K = 6); ``hits`` (F−1,): the intervals the condition's corruption touched (all True when nominal).
    """

    name: str
    condition: str
    outputs: Tensor
    targets: Tensor
    noise_variance: Tensor
    hits: Tensor
    seed: int = 0
    trajectories: np.ndarray = field(init=False)  # (S, F, 4, 4)

    def __post_init__(self):
        gen = torch.Generator().manual_seed(self.seed)
        eps = torch.randn(self.sampled_noise.shape, generator=gen)
        self.trajectories = integrate((self.outputs[..., :6] + self.sampled_noise.sqrt() * eps).double()).numpy()

    @property
    def sampled_noise(self) -> Tensor:
        """Noise variance (S, F−1, 6) of every sample: ``e^s`` or the constant."""
        if self.outputs.shape[-1] == 12:
            return self.outputs[..., 6:].exp()
        return self.noise_variance.expand(self.outputs.shape)

    @property
    def mean(self) -> Tensor:
        return self.outputs[..., :6].mean(0)

    @property
    def epistemic(self) -> Tensor:
        """Variance of the sampled means (F−1, 6)."""
        return self.outputs[..., :6].var(0)

    @property
    def variance(self) -> Tensor:
        """Predictive variance (F−1, 6): epistemic + mean noise."""
        return self.epistemic + self.sampled_noise.mean(0)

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


def summarise(items: list[SequenceUncertainty], nominal: list[SequenceUncertainty] | None = None,
              on: list[Tensor] | None = None) -> dict:
    """Metrics over the hit intervals of ``items`` (pooled over sequences; ``on``: other interval masks, one
    per item); with ``nominal`` (the same sequences undegraded) also the std ratio degraded / nominal on those
    intervals, per output."""
    masks = on if on is not None else [u.hits for u in items]

    def _cat(attr: str) -> Tensor:
        return torch.cat([getattr(u, attr)[m] for u, m in zip(items, masks)])

    mean, var, tgt = _cat("mean"), _cat("variance"), _cat("targets")
    std = var.sqrt()
    out = {
        "intervals": int(sum(int(m.sum()) for m in masks)),
        "spearman": metrics.error_std_spearman(mean, var, tgt, per_dim=True).tolist(),
        "mean_std": std.mean(0).tolist(),
        "mean_epistemic_std": _cat("epistemic").sqrt().mean(0).tolist(),
        "mean_error": (mean - tgt).abs().mean(0).tolist(),
        "nll": float(metrics.gaussian_nll(mean, var, tgt)),
        "miscalibration": float(metrics.miscalibration_area(mean, var, tgt)),
        "end_position_std": float(np.mean([np.linalg.norm(u.position_mean_std()[1][-1]) for u in items])),
    }
    if nominal is not None:
        base = torch.cat([n.std[m] for n, m in zip(nominal, masks)])
        ratio = std.mean(0) / base.mean(0)
        out["std_ratio"] = ratio.tolist()
        out["mean_std_ratio"] = float(ratio.mean())
    return out
