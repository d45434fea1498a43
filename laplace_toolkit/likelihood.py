"""Gaussian likelihood with a per-output-dimension precision."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor


@dataclass
class GaussianLikelihood:
    """``p(y | f) = N(y; f, diag(1 / precision))``, the precision broadcasting over the last dimension.

    ``precision`` is a positive scalar or a sequence / 1-D tensor with one entry per output dimension.
    The VIO loss ``‖ẑ − z‖² + β‖ψ̂ − ψ‖²`` is ``GaussianLikelihood([1, 1, 1, β, β, β])``.
    """

    precision: float | Sequence[float] | Tensor = 1.0

    def __post_init__(self) -> None:
        p = torch.as_tensor(self.precision, dtype=torch.float64)
        if p.dim() > 1:
            raise ValueError(f"precision must be a scalar or 1-D, got shape {tuple(p.shape)}")
        if not torch.isfinite(p).all() or (p <= 0).any():
            raise ValueError(f"precision must be positive and finite, got {p.tolist()}")
        self._precision = p

    def precision_like(self, output: Tensor) -> Tensor:
        """The precision as a tensor of ``output``'s dtype / device, broadcastable to ``output``."""
        p = self._precision.to(dtype=output.dtype, device=output.device)
        if p.dim() == 1 and output.shape[-1] != p.shape[0]:
            raise ValueError(
                f"the likelihood has {p.shape[0]} precisions but the model output's last dimension "
                f"is {output.shape[-1]}"
            )
        return p

    def loss(self, output: Tensor, target: Tensor) -> Tensor:
        """Training loss ``mean_n 0.5 · Σ precision · (f − y)²`` (sum over each sample's elements)."""
        sq = self.precision_like(output) * (output - target) ** 2
        return 0.5 * sq.reshape(sq.shape[0], -1).sum(1).mean()

    def nll(self, mean: Tensor, target: Tensor, variance: Tensor | None = None) -> Tensor:
        """Per-element Gaussian NLL ``0.5·log(2πσ²) + (y − μ)²/(2σ²)``, ``σ² = variance or 1/precision``."""
        var = 1.0 / self.precision_like(mean) if variance is None else variance
        var = torch.as_tensor(var, dtype=mean.dtype, device=mean.device)
        return 0.5 * (torch.log(2 * math.pi * var) + (target - mean) ** 2 / var)

    def sample(self, output: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Targets drawn from ``N(output, 1/precision)``; shape of ``output``."""
        eps = torch.randn(output.shape, generator=generator, dtype=output.dtype, device=output.device)
        return output + eps / self.precision_like(output).sqrt()

    def state_dict(self) -> dict:
        """Plain-tensor state for saving."""
        return {"precision": self._precision.clone()}
