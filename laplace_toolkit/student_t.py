"""Student-t likelihood for robust regression, written against :class:`~laplace_toolkit.likelihood.Likelihood`.

``p(y | f) = t_ν(y; f, s_d²)`` per output with ``s_d² = σ² / λ_d``: ν (``df``) fixed, λ_d (``precision``) the
fixed ratios between the outputs, the level σ² learned like the Gaussian's noise. Heavy tails make the MAP
and the curvature insensitive to outliers: the score ``ψ(r) = (ν+1) λ r / (ν + λ r²)`` is bounded in the
residual ``r = f − y``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Sequence

import numpy as np
import torch
from scipy import interpolate, special
from torch import Tensor

from .gaussian import SharedNoise, fixed_precision
from .likelihood import TrainingResiduals, exact_vectors, register_likelihood
from .options import FisherType

#: ``log10 σ²`` at which the training data's log likelihood is recorded (interpolated between by a cubic spline)
NOISE_GRID = np.linspace(-12.0, 12.0, 481)
#: grid points evaluated at once (``[chunk, elements]`` held)
_GRID_CHUNK = 32


@register_likelihood
@dataclass
class StudentTLikelihood(SharedNoise):
    """``y_d ~ f_d + s_d · t_ν`` with ``s_d² = σ² / precision_d``, ``df = ν > 2`` (a finite noise variance).

    Per output, the Fisher of the location is ``(ν+1)/(ν+3) / s²`` (``"exact"``); the ``"mc"`` Fisher samples
    ``y ~ t_ν(f, s²)`` and takes the score ``(ν+1) λ r / (ν + λ r²)``; the ``"empirical"`` one the same score at the
    data's targets. The exact and MC Fisher scale as ``1/σ²``; the empirical one is recorded at σ² = 1 (the
    likelihood as constructed) and scaled by ``1/σ⁴``, its Gaussian limit (exact for ν → ∞). The noise variance
    of a prediction is ``s² ν / (ν − 2)``. The evidence needs ``log p(D | θ*; σ²)`` for any σ²: the fitting pass
    records it on :data:`NOISE_GRID` and a cubic spline interpolates.
    """

    df: float = 4.0
    precision: float | Sequence[float] | Tensor = 1.0

    name: ClassVar[str] = "student_t"

    def __post_init__(self) -> None:
        if not isinstance(self.df, (int, float)) or not math.isfinite(self.df) or self.df <= 2:
            raise ValueError(f"df must be a number above 2 (a finite noise variance), got {self.df!r}")
        self.df = float(self.df)
        self._precision = fixed_precision(self.precision)
        self._spline: tuple[Tensor, interpolate.CubicSpline] | None = None

    def _log_t(self, r: Tensor, scale2: Tensor) -> Tensor:
        """``log t_ν(r; 0, scale2)`` elementwise."""
        nu = self.df
        const = math.lgamma((nu + 1) / 2) - math.lgamma(nu / 2) - 0.5 * math.log(nu * math.pi)
        return const - 0.5 * torch.log(scale2) - 0.5 * (nu + 1) * torch.log1p(r ** 2 / (nu * scale2))

    def loss(self, output: Tensor, target: Tensor) -> Tensor:
        """Training loss ``mean_n Σ (ν+1)/2 · log(1 + λ (f − y)² / ν)`` (the NLL without its constant)."""
        q = self.precision_like(output) * (output - target) ** 2 / self.df
        nll = 0.5 * (self.df + 1) * torch.log1p(q)
        return nll.reshape(nll.shape[0], -1).sum(1).mean()

    def log_prob(self, output: Tensor, target: Tensor, noise_scale: float = 1.0) -> Tensor:
        """Per-element ``log t_ν(y; f, σ²/λ)``."""
        return self._log_t(target - output, noise_scale / self.precision_like(output))

    def score(self, output: Tensor, target: Tensor) -> Tensor:
        """``∂(−log p)/∂f = (ν+1) λ (f − y) / (ν + λ (f − y)²)`` at σ² = 1, shaped like ``output``."""
        lam = self.precision_like(output)
        r = output - target
        return (self.df + 1) * lam * r / (self.df + lam * r ** 2)

    def backward_vectors(self, output: Tensor, target: Tensor, fisher: FisherType | str, mc_samples: int,
                         generator: torch.Generator) -> tuple[Tensor, list[float]]:
        """The score at the data (empirical), at ``mc_samples`` draws of ``t_ν`` (mc, weights 1/S), or
        ``sqrt((ν+1)/(ν+3)·λ) e_k`` for every output element (exact); ``[K, *output.shape]``."""
        fisher = FisherType.check(fisher, "fisher")
        output = output.detach()
        lam = self.precision_like(output)
        if fisher == FisherType.EMPIRICAL:
            return self.score(output, target)[None], [1.0]
        if fisher == FisherType.MC:
            u = torch.rand((mc_samples, *output.shape), generator=generator, dtype=torch.float64)
            t = torch.as_tensor(special.stdtrit(self.df, u.clamp(1e-12, 1 - 1e-12).numpy()))
            t = t.to(dtype=output.dtype, device=output.device)
            # y = f + t / sqrt(λ): the score is (ν+1) sqrt(λ) t / (ν + t²) up to its sign
            return (self.df + 1) * lam.sqrt() * t / (self.df + t ** 2), [1.0 / mc_samples] * mc_samples
        return exact_vectors(((self.df + 1) / (self.df + 3) * lam).sqrt(), output)

    def fisher_scale(self, noise_scale: float, fisher: FisherType | str) -> float:
        """``1/σ²`` (``1/σ⁴`` for the empirical Fisher: see the class docstring)."""
        return 1.0 / (noise_scale ** 2 if fisher == FisherType.EMPIRICAL else noise_scale)

    def noise_variance(self, noise_scale: float, like: Tensor) -> Tensor:
        """The variance of the t, ``σ²/λ_d · ν/(ν−2)`` ``[D]``."""
        return (noise_scale / self.ratios(like) * self.df / (self.df - 2)).to(like.dtype)

    def evidence_statistics(self, output: Tensor, target: Tensor) -> Tensor:
        """``Σ log t_ν(y; f, 10^g/λ)`` over the batch for every ``g`` of :data:`NOISE_GRID` ``[G]`` (float64)."""
        r = (target - output).double().reshape(-1, output.shape[-1] if output.dim() > 1 else 1)
        inv_lam = 1.0 / self.precision_like(r).reshape(-1)
        grid = torch.as_tensor(10.0 ** NOISE_GRID, dtype=torch.float64, device=r.device)
        sums = [self._log_t(r[None], g[:, None, None] * inv_lam).sum((1, 2))
                for g in grid.split(_GRID_CHUNK)]
        return torch.cat(sums)

    def _curve(self, residuals: TrainingResiduals) -> interpolate.CubicSpline:
        stats = residuals.statistics
        if self._spline is None or self._spline[0] is not stats:  # the spline of these statistics, once
            values = stats.detach().double().cpu().numpy()
            if values.shape != NOISE_GRID.shape:
                raise ValueError(f"a Student-t posterior needs {NOISE_GRID.size} evidence statistics, got "
                                 f"{values.shape}")
            self._spline = (stats, interpolate.CubicSpline(NOISE_GRID, values))
        return self._spline[1]

    def log_likelihood(self, residuals: TrainingResiduals, noise_scale: float) -> float:
        """``Σ log t_ν(y; f(x; θ*), σ²/λ)`` over the training data: the spline in ``log10 σ²`` (−inf off the grid)."""
        g = math.log10(noise_scale)
        if not NOISE_GRID[0] <= g <= NOISE_GRID[-1]:
            return -math.inf
        return float(self._curve(residuals)(g))

    def default_noise_scale(self, residuals: TrainingResiduals) -> float:
        """The maximum-likelihood σ² (the spline's maximum on a grid ten times finer)."""
        fine = np.linspace(NOISE_GRID[0], NOISE_GRID[-1], 10 * (NOISE_GRID.size - 1) + 1)
        return float(10.0 ** fine[int(np.argmax(self._curve(residuals)(fine)))])

    def state_dict(self) -> dict:
        """Plain state for saving."""
        return {"name": self.name, "df": self.df, "precision": self._precision.clone()}

    @classmethod
    def from_state(cls, state: dict) -> "StudentTLikelihood":
        """The likelihood of :meth:`state_dict`."""
        return cls(float(state["df"]), state["precision"])
