"""Gaussian likelihoods (the :class:`~laplace_toolkit.likelihood.Likelihood` interface).

:class:`GaussianLikelihood` has a noise shared by all inputs (its level σ² learned as a hyperparameter); the
:class:`HeteroscedasticGaussianLikelihood` reads a log-variance per output from the model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Sequence

import torch
from torch import Tensor

from .likelihood import TrainingResiduals, exact_vectors, register_likelihood
from .options import FisherType
from .predictive import Prediction


def fixed_precision(precision: float | Sequence[float] | Tensor) -> Tensor:
    """``precision`` as a float64 scalar or 1-D tensor of positive finite values (``ValueError`` otherwise)."""
    p = torch.as_tensor(precision, dtype=torch.float64)
    if p.dim() > 1:
        raise ValueError(f"precision must be a scalar or 1-D, got shape {tuple(p.shape)}")
    if not torch.isfinite(p).all() or (p <= 0).any():
        raise ValueError(f"precision must be positive and finite, got {p.tolist()}")
    return p


class SharedNoise:
    """The part every likelihood with a noise level σ² shared by all inputs has in common: fixed ratios λ_d
    between the outputs (``precision``), the noise scale ``σ² / λ_d``, the prediction ``variance + noise``."""

    learns_noise: ClassVar[bool] = True
    _precision: Tensor

    def precision_like(self, output: Tensor) -> Tensor:
        """The precision as a tensor of ``output``'s dtype / device, broadcastable to ``output``."""
        p = self._precision.to(dtype=output.dtype, device=output.device)
        if p.dim() == 1 and output.shape[-1] != p.shape[0]:
            raise ValueError(
                f"the likelihood has {p.shape[0]} precisions but the model output's last dimension "
                f"is {output.shape[-1]}"
            )
        return p

    def target_shape(self, output: Tensor) -> torch.Size:
        """The shape targets of ``output`` have: the output's."""
        return output.shape

    def mean(self, output: Tensor) -> Tensor:
        """The predicted mean: the output itself."""
        return output

    def ratios(self, like: Tensor) -> Tensor:
        """λ_d ``[D]`` in float64 for a ``[D]`` tensor ``like``."""
        return self.precision_like(like.double()).expand(like.shape)

    def sample_moments(self, output: Tensor, noise_variance: Tensor) -> tuple[Tensor, Tensor]:
        """The output, and the shared noise variance broadcast to it."""
        return output, noise_variance.to(output).expand(output.shape)

    def glm_prediction(self, mean: Tensor, variance: Tensor, noise_variance: Tensor) -> Prediction:
        """From the linearised output's mean ``f(x; θ*)`` and variance ``diag(J Σ Jᵀ)``: ``+ noise``."""
        return Prediction(mean, variance, variance + noise_variance.to(variance))


@register_likelihood
@dataclass
class GaussianLikelihood(SharedNoise):
    """``p(y | f) = N(y; f, diag(σ² / precision))``, the precision broadcasting over the last dimension.

    ``precision`` is a positive scalar or a sequence / 1-D tensor with one entry per output dimension: the
    fixed ratios λ_d between the outputs' noise; the common level σ² is the posterior's ``noise_scale``,
    learned by :func:`laplace_toolkit.tune`. The VIO loss ``‖ẑ − z‖² + β‖ψ̂ − ψ‖²`` is
    ``GaussianLikelihood([1, 1, 1, β, β, β])``.
    """

    precision: float | Sequence[float] | Tensor = 1.0

    name: ClassVar[str] = "gaussian"

    def __post_init__(self) -> None:
        self._precision = fixed_precision(self.precision)

    def loss(self, output: Tensor, target: Tensor) -> Tensor:
        """Training loss ``mean_n 0.5 · Σ precision · (f − y)²`` (sum over each sample's elements)."""
        sq = self.precision_like(output) * (output - target) ** 2
        return 0.5 * sq.reshape(sq.shape[0], -1).sum(1).mean()

    def nll(self, mean: Tensor, target: Tensor, variance: Tensor | None = None) -> Tensor:
        """Per-element Gaussian NLL ``0.5·log(2πσ²) + (y − μ)²/(2σ²)``, ``σ² = variance or 1/precision``."""
        var = 1.0 / self.precision_like(mean) if variance is None else variance
        var = torch.as_tensor(var, dtype=mean.dtype, device=mean.device)
        return 0.5 * (torch.log(2 * math.pi * var) + (target - mean) ** 2 / var)

    def log_prob(self, output: Tensor, target: Tensor, noise_scale: float = 1.0) -> Tensor:
        """Per-element ``log N(y; f, σ²/precision)``."""
        return -self.nll(output, target, noise_scale / self.precision_like(output))

    def sample(self, output: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Targets drawn from ``N(output, 1/precision)``; shape of ``output``."""
        eps = torch.randn(output.shape, generator=generator, dtype=output.dtype, device=output.device)
        return output + eps / self.precision_like(output).sqrt()

    def backward_vectors(self, output: Tensor, target: Tensor, fisher: FisherType | str, mc_samples: int,
                         generator: torch.Generator) -> tuple[Tensor, list[float]]:
        """``[K, *output.shape]`` vectors and weights: ``Λ(f − y)`` (empirical), ``Λ^{1/2} ε`` (mc, weights 1/S),
        ``Λ^{1/2} e_k`` for every output element (exact)."""
        fisher = FisherType.check(fisher, "fisher")
        prec = self.precision_like(output)
        if fisher == FisherType.EMPIRICAL:
            return (prec * (output - target)).detach()[None], [1.0]
        if fisher == FisherType.MC:
            eps = torch.randn((mc_samples, *output.shape), generator=generator, dtype=output.dtype)
            return eps.to(output.device) * prec.sqrt(), [1.0 / mc_samples] * mc_samples
        return exact_vectors(prec.sqrt(), output)

    def working_residuals(self, output: Tensor, target: Tensor) -> Tensor:
        """``Λ⁻¹ ∂ log p(y | f)/∂f = y − f`` (the linearised model's target is ``f + y − f``), shaped like the
        output."""
        return target - output

    def fisher_scale(self, noise_scale: float, fisher: FisherType | str) -> float:
        """``1/σ²`` (``1/σ⁴`` for the empirical Fisher, whose vectors carry the precision twice)."""
        return 1.0 / (noise_scale ** 2 if fisher == FisherType.EMPIRICAL else noise_scale)

    def noise_variance(self, noise_scale: float, like: Tensor) -> Tensor:
        """``σ² / λ_d`` ``[D]``."""
        return (noise_scale / self.ratios(like)).to(like.dtype)

    def evidence_statistics(self, output: Tensor, target: Tensor) -> Tensor:
        """None: the residual variance is sufficient."""
        return output.new_zeros(0)

    def log_likelihood(self, residuals: TrainingResiduals, noise_scale: float) -> float:
        """``R · Σ_d [½ log(λ_d / (2πσ²)) − ½ (λ_d/σ²) σ̂²_d]`` (R residual rows, σ̂² the residual variance)."""
        key = residuals.residual_variance
        if getattr(self, "_sums", (None,))[0] is not key:  # Σ_d log λ_d, Σ_d λ_d σ̂²_d and D, once per fit
            rv = key.double()
            lam = self.ratios(rv)
            self._sums = (key, float(torch.log(lam).sum()), float((lam * rv).sum()), rv.numel())
        _, log_lam, weighted, D = self._sums
        return residuals.rows * (0.5 * log_lam - 0.5 * D * math.log(2 * math.pi * noise_scale)
                                 - 0.5 * weighted / noise_scale)

    def default_noise_scale(self, residuals: TrainingResiduals) -> float:
        """The maximum-likelihood σ² for fixed ratios λ_d: ``mean_d λ_d σ̂²_d`` (1 if that is not positive)."""
        rv = residuals.residual_variance.double()
        v = float((self.ratios(rv) * rv).mean())
        return v if v > 0 and math.isfinite(v) else 1.0

    def state_dict(self) -> dict:
        """Plain-tensor state for saving."""
        return {"name": self.name, "precision": self._precision.clone()}

    @classmethod
    def from_state(cls, state: dict) -> "GaussianLikelihood":
        """The likelihood of :meth:`state_dict`."""
        return cls(state["precision"])


@register_likelihood
@dataclass
class HeteroscedasticGaussianLikelihood:
    """``p(y | f) = N(y; μ(x), diag(exp(s(x))))`` for a model whose output's last dimension is ``2·D``: D means
    ``μ``, then D log-variances ``s``; targets have last dimension D.

    Per sample, the Fisher in the output is ``diag(e^{−s}, ½)`` (mean, log-variance), so the exact Fisher is
    ``J_μᵀ diag(e^{−s}) J_μ + ½ J_sᵀ J_s``; the MC Fisher samples ``y ~ N(μ, e^s)`` and uses the gradient of the
    NLL, ``[(μ − y) e^{−s}, ½(1 − (y − μ)² e^{−s})]``; the empirical one the same with the data's ``y``.
    Predictions are of the D means: ``variance`` the epistemic one, ``total_variance = variance + E_θ[e^s]``
    (``exp(s* + ½ Var s)``, the log-normal mean, for the linearised predictive). The noise is the model's: the
    posterior has no noise level to learn.
    """

    name: ClassVar[str] = "heteroscedastic"
    learns_noise: ClassVar[bool] = False

    def split(self, output: Tensor) -> tuple[Tensor, Tensor]:
        """``(μ, s)``, the two halves of the last dimension."""
        if output.shape[-1] % 2:
            raise ValueError("a heteroscedastic model's output needs an even last dimension (D means, D "
                             f"log-variances), got {output.shape[-1]}")
        D = output.shape[-1] // 2
        return output[..., :D], output[..., D:]

    def target_shape(self, output: Tensor) -> torch.Size:
        """Targets have the output's shape with half its last dimension."""
        self.split(output)
        return torch.Size((*output.shape[:-1], output.shape[-1] // 2))

    def mean(self, output: Tensor) -> Tensor:
        """The predicted means ``μ`` (the first half of the last dimension)."""
        return self.split(output)[0]

    def loss(self, output: Tensor, target: Tensor) -> Tensor:
        """Training loss: the Gaussian NLL ``mean_n Σ ½[s + (y − μ)² e^{−s}]`` (without the constant)."""
        mu, s = self.split(output)
        nll = 0.5 * (s + (target - mu) ** 2 * torch.exp(-s))
        return nll.reshape(nll.shape[0], -1).sum(1).mean()

    def log_prob(self, output: Tensor, target: Tensor, noise_scale: float = 1.0) -> Tensor:
        """Per-element ``log N(y; μ, e^s)``, shaped like the target (the noise is the model's: σ² is unused)."""
        mu, s = self.split(output)
        return -0.5 * (math.log(2 * math.pi) + s + (target - mu) ** 2 * torch.exp(-s))

    def backward_vectors(self, output: Tensor, target: Tensor, fisher: FisherType | str, mc_samples: int,
                         generator: torch.Generator) -> tuple[Tensor, list[float]]:
        """``[K, *output.shape]`` vectors and weights of the three Fisher types (see the class docstring)."""
        fisher = FisherType.check(fisher, "fisher")
        mu, s = (t.detach() for t in self.split(output))
        inv = torch.exp(-s)
        if fisher == FisherType.EXACT:
            return exact_vectors(torch.cat([inv.sqrt(), torch.full_like(s, math.sqrt(0.5))], -1), output)
        if fisher == FisherType.EMPIRICAL:
            r = mu - target
            return torch.cat([r * inv, 0.5 * (1 - r ** 2 * inv)], -1)[None], [1.0]
        eps = torch.randn((mc_samples, *mu.shape), generator=generator, dtype=output.dtype).to(output.device)
        # y = μ + e^{s/2} ε: the NLL's gradient in (μ, s) is (−e^{−s/2} ε, ½(1 − ε²))
        return torch.cat([-eps * inv.sqrt(), 0.5 * (1 - eps ** 2)], -1), [1.0 / mc_samples] * mc_samples

    def working_residuals(self, output: Tensor, target: Tensor) -> Tensor:
        """``Λ⁻¹ ∂ log p(y | f)/∂f`` with the output Fisher ``Λ = diag(e^{−s}, ½)``: ``[y − μ, (y − μ)² e^{−s} − 1]``,
        shaped like the output (the targets of the linearised model, Gaussian in ``(μ, s)``, are ``f`` plus these)."""
        mu, s = self.split(output)
        r = target - mu
        return torch.cat([r, r ** 2 * torch.exp(-s) - 1], -1)

    def fisher_scale(self, noise_scale: float, fisher: FisherType | str) -> float:
        """1: the Fisher does not depend on a shared noise level."""
        return 1.0

    def noise_variance(self, noise_scale: float, like: Tensor) -> Tensor:
        """Zeros: the noise is predicted per input (see :meth:`sample_moments`)."""
        return torch.zeros_like(like)

    def sample_moments(self, output: Tensor, noise_variance: Tensor) -> tuple[Tensor, Tensor]:
        """``(μ, e^s)`` of the output."""
        mu, s = self.split(output)
        return mu, torch.exp(s)

    def glm_prediction(self, mean: Tensor, variance: Tensor, noise_variance: Tensor) -> Prediction:
        """``s`` is Gaussian under the linearisation, so ``E[e^s] = exp(s* + ½ Var s)``."""
        mu, s = self.split(mean)
        var_mu, var_s = self.split(variance)
        return Prediction(mu, var_mu, var_mu + torch.exp(s + 0.5 * var_s))

    def evidence_statistics(self, output: Tensor, target: Tensor) -> Tensor:
        """``[Σ log N(y; μ, e^s)]`` over the batch."""
        return self.log_prob(output, target).sum()[None]

    def log_likelihood(self, residuals: TrainingResiduals, noise_scale: float) -> float:
        """``Σ log N(y; μ(x), e^{s(x)})`` summed in the fitting pass."""
        return float(residuals.statistics[0])

    def default_noise_scale(self, residuals: TrainingResiduals) -> float:
        """1 (there is no shared level)."""
        return 1.0

    def state_dict(self) -> dict:
        """Plain state for saving."""
        return {"name": self.name}

    @classmethod
    def from_state(cls, state: dict) -> "HeteroscedasticGaussianLikelihood":
        """The likelihood of :meth:`state_dict`."""
        return cls()
