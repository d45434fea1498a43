"""The linearised (GLM) predictive: ``f(x; θ) ≈ f(x; θ*) + J(x)(θ − θ*)``, so the output is Gaussian with
mean ``f(x; θ*)`` and variance ``diag(J Σ Jᵀ)`` per output element, ``Σ = (N·c·F + τI)⁻¹``; asked for, the joint
covariance ``J Σ Jᵀ`` ``[B, K, K]`` of each sample's K output elements.

No P×P matrix and no per-sample Jacobian of all parameters is formed: one forward and one batched backward
pass over the output's unit vectors give every layer its inputs and output gradients, which are contracted
with each curvature block in closed form (:mod:`.curvature.output_jacobians`). The contracted pieces do not
depend on (N, τ, σ²), so tuning computes them once and re-contracts them per trial.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from . import sampled_glm
from .batches import Inputs, batch_size, call, frozen_parameters, map_inputs, parameters_at
from .curvature.blocks import FullBlock
from .curvature.chunks import samples_per_chunk
from .curvature.lowrank import LowRankBlock
from .curvature.output_jacobians import Linearisation, linearise
from .options import GLMVariance
from .predictive import Prediction, check_covariance_size, with_covariance

#: a :class:`~laplace_toolkit.Posterior` (not imported: the posterior module imports this one)
Posterior = Any


def linearise_chunks(posterior: Posterior, inputs: Inputs, chunk_size: int | None = None,
                     covariance: bool = False, differentiable: bool = False) -> list[Linearisation]:
    """:class:`Linearisation` of ``inputs`` in chunks of ``chunk_size`` samples (default: memory-bounded by the
    curvature code's one policy, :mod:`.curvature.chunks`, with output elements × the largest parameter per
    sample); with the cross terms of ``J Σ Jᵀ`` when ``covariance``; differentiable in ``inputs`` with
    ``differentiable`` (every parameter a detached stand-in, so no gradient reaches the model's own)."""
    B = batch_size(inputs)
    if chunk_size is None:
        # the largest piece per output element: a weight's gradient, or every parameter's for a full block
        full = any(isinstance(b, (FullBlock, LowRankBlock)) for b in posterior.blocks)
        widest = posterior.num_params if full else max(posterior.map_params[n].numel() for n in posterior.names)
        k = sampled_glm.output_elements(posterior, inputs)
        chunk_size = samples_per_chunk(k * widest)
    elif int(chunk_size) < 1:
        raise ValueError(f"chunk_size must be at least 1, got {chunk_size}")
    at = frozen_parameters(posterior.model, posterior.map_params) if differentiable else posterior.map_params
    with parameters_at(posterior.model, at):  # linearised at θ_MAP, whatever the model holds
        return [linearise(posterior.model, posterior.blocks, posterior.names,
                          map_inputs(lambda t: t[s:s + chunk_size], inputs), covariance, differentiable)
                for s in range(0, B, int(chunk_size))]


def glm_variance(posterior: Posterior, chunks: list[Linearisation], scale: float | None = None,
                 prior_precision: float | None = None, noise_scale: float | None = None) -> Tensor:
    """``diag(J Σ Jᵀ)`` ``[B, *out]`` of the chunks for (N, τ, σ²) (default: the posterior's)."""
    Nc = posterior.curvature_scale(scale, noise_scale)
    tau = posterior.prior_precision if prior_precision is None else prior_precision
    return torch.cat([c.variance(Nc, tau) for c in chunks])


def empty_prediction(posterior: Posterior, inputs: Inputs, covariance: bool = False) -> Prediction:
    """The linearised predictive of a batch of no sample: every moment ``[0, *target]`` (``[0, K, K]`` with
    ``covariance``), from the model's output at θ_MAP for the empty inputs."""
    with parameters_at(posterior.model, posterior.map_params), torch.no_grad():
        output = call(posterior.model, inputs)
    pred = posterior.likelihood.glm_prediction(output, torch.zeros_like(output), posterior.noise_variance)
    if not covariance:
        return pred
    K = pred.mean.shape[1:].numel()
    empty = pred.mean.new_zeros(0, K, K)
    return with_covariance(pred, empty, pred.total_variance - pred.variance)


def mean_covariance(likelihood: Any, output: Tensor, covariance: Tensor, mean: Tensor) -> Tensor:
    """The covariance ``L C Lᵀ`` ``[B, Kt, Kt]`` of the predicted mean from that of the output, ``C`` ``[B, K, K]``,
    for a likelihood whose mean is linear in the output (``L`` ``[Kt, K]``: its mean of the K unit outputs, e.g.
    the first half of the last dimension for the heteroscedastic one); ``mean`` ``[B, *target]`` checks it."""
    B, K = output.shape[0], output[0].numel()
    unit = torch.eye(K, dtype=output.dtype, device=output.device).reshape(K, *output.shape[1:])
    L = likelihood.mean(unit).reshape(K, -1).T.to(covariance)  # [Kt, K]
    if not torch.allclose(mean.reshape(B, -1).to(L), output.reshape(B, -1).to(L) @ L.T):
        raise NotImplementedError(f"the GLM covariance needs a likelihood whose mean is linear in the model output; "
                                  f"{type(likelihood).__name__}.mean is not")
    if L.shape[0] == K and torch.equal(L, torch.eye(K, dtype=L.dtype, device=L.device)):
        return covariance
    return L @ covariance @ L.T


def glm_covariance(posterior: Posterior, chunks: list[Linearisation]) -> Tensor:
    """``J Σ Jᵀ`` ``[B, K, K]`` of the chunks' K output elements per sample, at the posterior's (N, τ, σ²)."""
    Nc = posterior.curvature_scale()
    return torch.cat([c.covariance(Nc, posterior.prior_precision) for c in chunks])


def predict_glm(posterior: Posterior, inputs: Inputs, chunk_size: int | None = None,
                covariance: bool = False, differentiable: bool = False, variance: GLMVariance | str = "auto",
                n_samples: int = 30, seed: int | torch.Generator = 0) -> Prediction:
    """The linearised predictive of ``posterior`` at ``inputs`` (a :class:`Prediction`); with ``covariance``, its
    ``covariance`` is ``L J Σ Jᵀ Lᵀ`` (``L`` the likelihood's mean, :func:`mean_covariance`) and
    ``total_covariance`` adds the noise of ``total_variance`` on the diagonal; with ``differentiable`` every
    moment carries its autograd graph to ``inputs`` (:func:`linearise_chunks`). ``variance``: ``"exact"``,
    ``"sampled"`` (:mod:`.sampled_glm`, ``n_samples`` JVPs from ``seed``, ``chunk_size`` of them at a time) or
    ``"auto"`` (:func:`.sampled_glm.choose` by the output elements per sample)."""
    if batch_size(inputs) == 0:
        return empty_prediction(posterior, inputs, covariance)
    K = sampled_glm.output_elements(posterior, inputs)
    if covariance:
        check_covariance_size(batch_size(inputs), K, chunk_size)
    if sampled_glm.choose(variance, K) == GLMVariance.SAMPLED:
        if differentiable:
            raise ValueError(f"differentiable=True needs glm_variance='exact' ({K} output elements per sample; "
                             f"'auto' samples above {sampled_glm.GLM_EXACT_MAX_OUTPUTS}), got {variance!r}")
        mean, var, cov = sampled_glm.sampled_moments(posterior, inputs, n_samples, seed, chunk_size, covariance)
        pred = posterior.likelihood.glm_prediction(mean, var, posterior.noise_variance)
        pred.variance_samples = int(n_samples)
    else:
        chunks = linearise_chunks(posterior, inputs, chunk_size, covariance, differentiable)
        mean = torch.cat([c.mean for c in chunks])
        pred = posterior.likelihood.glm_prediction(mean, glm_variance(posterior, chunks), posterior.noise_variance)
        cov = glm_covariance(posterior, chunks) if covariance else None
    if cov is None:
        return pred
    return with_covariance(pred, mean_covariance(posterior.likelihood, mean, cov, pred.mean),
                           pred.total_variance - pred.variance)
