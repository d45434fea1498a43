"""Gaussian likelihoods: what the curvature, the evidence and the predictives need to know of ``p(y | f)``.

A likelihood answers four questions, and the blocks and predictives use nothing else:

- ``backward_vectors``: the vectors ``v`` ``[K, *output.shape]`` whose per-sample gradients ``J_nᵀ v`` make the
  Fisher ``F = mean_n Σ_k w_k (J_nᵀ v_nk)(J_nᵀ v_nk)ᵀ`` (``"exact"``, ``"mc"``, ``"empirical"``);
- ``mean``: the part of the output that predicts the target (shape of the target);
- ``mc_view`` / ``mc_prediction``: the moments of Monte-Carlo outputs → a :class:`Prediction`;
- ``glm_prediction``: the linearised output's mean and variance → a :class:`Prediction`.

:class:`GaussianLikelihood` has a noise shared by all inputs (learned as a hyperparameter); the
:class:`HeteroscedasticGaussianLikelihood` reads a log-variance per output from the model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from .predictive import Prediction


def _exact_vectors(sqrt_prec: Tensor, output: Tensor) -> tuple[Tensor, list[float]]:
    """One vector per output element k of a sample, ``sqrt(λ_k) e_k``, for every sample: ``[K, *output.shape]``."""
    per_sample = int(torch.Size(output.shape[1:]).numel())
    eye = torch.eye(per_sample, dtype=output.dtype, device=output.device).reshape(per_sample, *output.shape[1:])
    return eye[:, None] * sqrt_prec.expand(output.shape)[None], [1.0] * per_sample


@dataclass
class GaussianLikelihood:
    """``p(y | f) = N(y; f, diag(σ² / precision))``, the precision broadcasting over the last dimension.

    ``precision`` is a positive scalar or a sequence / 1-D tensor with one entry per output dimension: the
    fixed ratios λ_d between the outputs' noise; the common level σ² is the posterior's ``noise_scale``,
    learned by :func:`laplace_toolkit.tune`. The VIO loss ``‖ẑ − z‖² + β‖ψ̂ − ψ‖²`` is
    ``GaussianLikelihood([1, 1, 1, β, β, β])``.
    """

    precision: float | Sequence[float] | Tensor = 1.0

    #: the noise level σ² is a hyperparameter of the posterior (the Fisher scales with 1/σ²)
    learns_noise = True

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

    def target_shape(self, output: Tensor) -> torch.Size:
        """The shape targets of ``output`` have: the output's."""
        return output.shape

    def mean(self, output: Tensor) -> Tensor:
        """The predicted mean: the output itself."""
        return output

    def loss(self, output: Tensor, target: Tensor) -> Tensor:
        """Training loss ``mean_n 0.5 · Σ precision · (f − y)²`` (sum over each sample's elements)."""
        sq = self.precision_like(output) * (output - target) ** 2
        return 0.5 * sq.reshape(sq.shape[0], -1).sum(1).mean()

    def nll(self, mean: Tensor, target: Tensor, variance: Tensor | None = None) -> Tensor:
        """Per-element Gaussian NLL ``0.5·log(2πσ²) + (y − μ)²/(2σ²)``, ``σ² = variance or 1/precision``."""
        var = 1.0 / self.precision_like(mean) if variance is None else variance
        var = torch.as_tensor(var, dtype=mean.dtype, device=mean.device)
        return 0.5 * (torch.log(2 * math.pi * var) + (target - mean) ** 2 / var)

    def log_prob(self, output: Tensor, target: Tensor) -> Tensor:
        """Per-element ``log N(y; f, 1/precision)`` (the precision as given, σ² = 1)."""
        return -self.nll(output, target)

    def sample(self, output: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Targets drawn from ``N(output, 1/precision)``; shape of ``output``."""
        eps = torch.randn(output.shape, generator=generator, dtype=output.dtype, device=output.device)
        return output + eps / self.precision_like(output).sqrt()

    def backward_vectors(self, output: Tensor, target: Tensor, fisher: str, mc_samples: int,
                         generator: torch.Generator) -> tuple[Tensor, list[float]]:
        """``[K, *output.shape]`` vectors and weights: ``Λ(f − y)`` (empirical), ``Λ^{1/2} ε`` (mc, weights 1/S),
        ``Λ^{1/2} e_k`` for every output element (exact)."""
        prec = self.precision_like(output)
        if fisher == "empirical":
            return (prec * (output - target)).detach()[None], [1.0]
        sqrt_prec = prec.sqrt()
        if fisher == "mc":
            eps = torch.randn((mc_samples, *output.shape), generator=generator, dtype=output.dtype)
            return eps.to(output.device) * sqrt_prec, [1.0 / mc_samples] * mc_samples
        return _exact_vectors(sqrt_prec, output)

    def fisher_scale(self, noise_scale: float, fisher: str) -> float:
        """The factor the stored Fisher takes for the noise level σ²: ``1/σ²`` (``1/σ⁴`` for the empirical
        Fisher, whose vectors carry the precision twice)."""
        return 1.0 / (noise_scale ** 2 if fisher == "empirical" else noise_scale)

    def mc_view(self, outputs: Tensor) -> Tensor:
        """What Monte-Carlo moments are taken of: the sampled outputs ``[T, B, ...]`` themselves."""
        return outputs

    def mc_prediction(self, mean: Tensor, variance: Tensor, noise_variance: Tensor) -> Prediction:
        """From the moments of :meth:`mc_view` over parameter samples."""
        return Prediction(mean, variance, variance + noise_variance.to(variance))

    def glm_prediction(self, mean: Tensor, variance: Tensor, noise_variance: Tensor) -> Prediction:
        """From the linearised output's mean ``f(x; θ*)`` and variance ``diag(J Σ Jᵀ)``."""
        return Prediction(mean, variance, variance + noise_variance.to(variance))

    def state_dict(self) -> dict:
        """Plain-tensor state for saving."""
        return {"kind": "gaussian", "precision": self._precision.clone()}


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

    #: the noise is an output of the model, not a hyperparameter
    learns_noise = False

    def _split(self, output: Tensor) -> tuple[Tensor, Tensor]:
        if output.shape[-1] % 2:
            raise ValueError("a heteroscedastic model's output needs an even last dimension (D means, D "
                             f"log-variances), got {output.shape[-1]}")
        D = output.shape[-1] // 2
        return output[..., :D], output[..., D:]

    def precision_like(self, output: Tensor) -> Tensor:
        """Unit ratios between the outputs (the noise is per input, not a shared level)."""
        return torch.ones((), dtype=output.dtype, device=output.device)

    def target_shape(self, output: Tensor) -> torch.Size:
        """Targets have the output's shape with half its last dimension."""
        self._split(output)
        return torch.Size((*output.shape[:-1], output.shape[-1] // 2))

    def mean(self, output: Tensor) -> Tensor:
        """The predicted means ``μ`` (the first half of the last dimension)."""
        return self._split(output)[0]

    def loss(self, output: Tensor, target: Tensor) -> Tensor:
        """Training loss: the Gaussian NLL ``mean_n Σ ½[s + (y − μ)² e^{−s}]`` (without the constant)."""
        mu, s = self._split(output)
        nll = 0.5 * (s + (target - mu) ** 2 * torch.exp(-s))
        return nll.reshape(nll.shape[0], -1).sum(1).mean()

    def log_prob(self, output: Tensor, target: Tensor) -> Tensor:
        """Per-element ``log N(y; μ, e^s)``, shaped like the target."""
        mu, s = self._split(output)
        return -0.5 * (math.log(2 * math.pi) + s + (target - mu) ** 2 * torch.exp(-s))

    def backward_vectors(self, output: Tensor, target: Tensor, fisher: str, mc_samples: int,
                         generator: torch.Generator) -> tuple[Tensor, list[float]]:
        """``[K, *output.shape]`` vectors and weights of the three Fisher types (see the class docstring)."""
        mu, s = (t.detach() for t in self._split(output))
        inv = torch.exp(-s)
        if fisher == "exact":
            return _exact_vectors(torch.cat([inv.sqrt(), torch.full_like(s, math.sqrt(0.5))], -1), output)
        if fisher == "empirical":
            r = mu - target
            return torch.cat([r * inv, 0.5 * (1 - r ** 2 * inv)], -1)[None], [1.0]
        eps = torch.randn((mc_samples, *mu.shape), generator=generator, dtype=output.dtype).to(output.device)
        # y = μ + e^{s/2} ε: the NLL's gradient in (μ, s) is (−e^{−s/2} ε, ½(1 − ε²))
        return torch.cat([-eps * inv.sqrt(), 0.5 * (1 - eps ** 2)], -1), [1.0 / mc_samples] * mc_samples

    def fisher_scale(self, noise_scale: float, fisher: str) -> float:
        """1: the Fisher does not depend on a shared noise level."""
        return 1.0

    def mc_view(self, outputs: Tensor) -> Tensor:
        """``[μ, e^s]`` of the sampled outputs: their mean gives ``E_θ[μ]`` and ``E_θ[e^s]``."""
        mu, s = self._split(outputs)
        return torch.cat([mu, torch.exp(s)], -1)

    def mc_prediction(self, mean: Tensor, variance: Tensor, noise_variance: Tensor) -> Prediction:
        """From the moments of :meth:`mc_view`: the means' mean and variance, plus the mean ``e^s``."""
        mu, noise = self._split(mean)
        var = self._split(variance)[0]
        return Prediction(mu, var, var + noise)

    def glm_prediction(self, mean: Tensor, variance: Tensor, noise_variance: Tensor) -> Prediction:
        """``s`` is Gaussian under the linearisation, so ``E[e^s] = exp(s* + ½ Var s)``."""
        mu, s = self._split(mean)
        var_mu, var_s = self._split(variance)
        return Prediction(mu, var_mu, var_mu + torch.exp(s + 0.5 * var_s))

    def state_dict(self) -> dict:
        """Plain state for saving."""
        return {"kind": "heteroscedastic"}


Likelihood = GaussianLikelihood | HeteroscedasticGaussianLikelihood


def likelihood_from_state(state: dict) -> Likelihood:
    """Rebuild a likelihood from its :meth:`state_dict` (files without ``kind`` are Gaussian)."""
    if state.get("kind", "gaussian") == "heteroscedastic":
        return HeteroscedasticGaussianLikelihood()
    return GaussianLikelihood(state["precision"])
