"""Monte-Carlo Bayesian model averaging: outputs under sampled parameter sets, and their moments.

``mean = (1/T) Σ_t f(x; θ_t)``, ``variance = (1/(T−1)) Σ_t (f(x; θ_t) − mean)²`` (epistemic) and
``total_variance = variance + noise_variance``; asked for, the joint covariance of each sample's
``K = prod(target shape)`` elements, ``(1/(T−1)) Σ_t (μ_t − mean)(μ_t − mean)ᵀ`` ``[B, K, K]``. Sampled parameters go
through ``torch.func.functional_call``; the model is never written to.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor, nn
from torch.func import functional_call, vmap

from .batches import Inputs, batch_size, call, concat_outputs, eval_mode, frozen_parameters  # noqa: F401
from .curvature.chunks import CHUNK_ELEMENTS


class _ReadsSamples(Protocol):
    """The part of :class:`~laplace_toolkit.likelihood.Likelihood` the Monte-Carlo predictive uses."""

    def sample_moments(self, output: Tensor, noise_variance: Tensor) -> tuple[Tensor, Tensor]: ...


@dataclass
class Prediction:
    """Predictive moments, each shaped like the target ``[B, ...]``; with ``predict(..., covariance=True)`` also
    the joint covariances ``[B, K, K]`` of each sample's ``K = prod(target shape)`` elements, flattened
    row-major (for a sequence ``[B, T, D]`` element (t, d) is ``t·D + d``), whose diagonals are ``variance`` and
    ``total_variance`` flattened."""

    mean: Tensor
    variance: Tensor        # epistemic: variance of the output over parameter samples
    total_variance: Tensor  # variance + the noise variance of the likelihood
    covariance: Tensor | None = None        # epistemic [B, K, K]: J Σ Jᵀ (GLM), sample covariance (MC)
    total_covariance: Tensor | None = None  # covariance + the noise of total_variance on the diagonal
    variance_samples: int | None = None     # the draws behind a sampled variance (None: exact, the GLM's)

    @property
    def std(self) -> Tensor:
        """``sqrt(total_variance)``."""
        return self.total_variance.sqrt()


def concat_predictions(preds: list[Prediction]) -> Prediction:
    """Per-batch predictions pooled along dimension 0 like :func:`~laplace_toolkit.batches.concat_outputs`
    (covariances only when every batch has one, of the same K)."""
    if len(preds) == 1:
        return preds[0]
    pooled = Prediction(concat_outputs([p.mean for p in preds]), concat_outputs([p.variance for p in preds]),
                        concat_outputs([p.total_variance for p in preds]))
    if len({p.variance_samples for p in preds}) == 1:
        pooled.variance_samples = preds[0].variance_samples
    if all(p.covariance is not None and p.total_covariance is not None for p in preds):
        if len({p.covariance.shape[1:] for p in preds if p.covariance is not None}) > 1:
            raise ValueError("the batches' covariances differ in their number of output elements: "
                             f"{[tuple(p.covariance.shape) for p in preds if p.covariance is not None]}")
        pooled.covariance = torch.cat([p.covariance for p in preds if p.covariance is not None])
        pooled.total_covariance = torch.cat([p.total_covariance for p in preds if p.total_covariance is not None])
    return pooled


def check_covariance_size(batch: int, elements: int, chunk_size: int | None) -> None:
    """Refuse a joint covariance ``[B, K, K]`` of more than :data:`~.curvature.chunks.CHUNK_ELEMENTS` entries
    (the one chunk policy) unless the caller gave ``chunk_size``, and always one whose single sample's ``K²``
    exceeds it."""
    size = batch * elements ** 2
    if elements ** 2 > CHUNK_ELEMENTS:
        raise ValueError(
            f"covariance=True for {elements:,} output elements per sample: one sample's K×K covariance holds "
            f"K² = {elements ** 2:,} numbers, over the chunk policy's {CHUNK_ELEMENTS:,} "
            "(laplace_toolkit.curvature.chunks), whatever chunk_size is; predict the variance only "
            "(covariance=False), or a model of fewer outputs (a crop of the map)")
    if chunk_size is None and size > CHUNK_ELEMENTS:
        raise ValueError(
            f"covariance=True for {batch} samples of {elements} output elements holds B·K² = {size:,} numbers, "
            f"over the chunk policy's {CHUNK_ELEMENTS:,} (laplace_toolkit.curvature.chunks); predict fewer inputs "
            "at a time, or pass chunk_size to accept it")


def with_covariance(pred: Prediction, covariance: Tensor, noise: Tensor) -> Prediction:
    """``pred`` with ``covariance`` ``[B, K, K]`` and ``total_covariance = covariance + diag(noise)`` (``noise``
    ``[B, *target]``, the per-element noise variance of ``total_variance``)."""
    total = covariance.clone()
    total.diagonal(dim1=-2, dim2=-1).add_(noise.reshape(covariance.shape[:2]).to(total))
    return Prediction(pred.mean, pred.variance, pred.total_variance, covariance, total, pred.variance_samples)


@dataclass
class SampledOutputs:
    """What a likelihood reads from the outputs under ``T`` posterior parameter sets, each ``[T, B, ...]``
    shaped like the targets: the predicted ``mean`` and the ``noise_variance`` (for a heteroscedastic
    likelihood the model's ``e^s``, else the shared noise broadcast)."""

    mean: Tensor
    noise_variance: Tensor



#: batches up to this size run all parameter sets at once with ``vmap``; larger ones loop (on a CPU
#: the loop keeps activations in cache and is as fast as plain forward passes)
VMAP_MAX_BATCH = 64


def _vmappable(model: nn.Module, inputs: Inputs) -> bool:
    # vmap has no batching rule for fused recurrent kernels: it would fall back to a slow loop
    if any(isinstance(m, nn.RNNBase) for m in model.modules()):
        return False
    try:
        return batch_size(inputs) <= VMAP_MAX_BATCH
    except ValueError:
        return False


def sampled_outputs(model: nn.Module, inputs: Inputs, params: dict[str, Tensor],
                    chunk_size: int | None = None, differentiable: bool = False) -> Tensor:
    """``[T, B, ...]`` outputs for ``T`` parameter sets ``params`` ({name: [T, *shape]}); without gradients
    unless ``differentiable``, then a smooth function of ``inputs`` at the fixed sets (every other parameter of
    the model a detached stand-in, so no gradient reaches the model's own)."""
    def run(p: dict[str, Tensor]) -> Tensor:
        return call(lambda *a, **k: functional_call(model, p, a, k), inputs)

    T = next(iter(params.values())).shape[0]
    if differentiable:
        params = {n: p if n in params else p.expand(T, *p.shape) for n, p in frozen_parameters(model, params).items()}
    with torch.enable_grad() if differentiable else torch.no_grad():
        if _vmappable(model, inputs):
            try:
                return vmap(run, chunk_size=chunk_size)(params)
            except (RuntimeError, NotImplementedError, ValueError):
                pass  # an op without a batching rule: loop instead
        return torch.stack([run({n: v[t] for n, v in params.items()}) for t in range(T)])


def moments(outputs: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and unbiased variance over dimension 0 of ``outputs`` ``[T, B, ...]`` (zero variance for T = 1)."""
    mean = outputs.mean(0)
    if outputs.shape[0] == 1:
        return mean, torch.zeros_like(mean)
    # two passes, Σ (x − mean)² / (T − 1): the same as Tensor.var(0), 10× faster over a leading dimension
    return mean, ((outputs - mean) ** 2).sum(0) / (outputs.shape[0] - 1)


class StreamingMoments:
    """Mean and unbiased variance over parameter-set chunks ``[k, B, ...]`` without holding them all
    (Chan et al.'s pairwise update of count, mean and sum of squared deviations); with ``cross``, the
    covariance ``[B, K, K]`` of each sample's K elements instead of the variance (sums of outer products)."""

    def __init__(self, cross: bool = False) -> None:
        self.n = 0
        self.cross = cross
        self.mean: Tensor | None = None
        self.m2: Tensor | None = None

    def _squares(self, deviations: Tensor) -> Tensor:
        """``Σ_t d_t²`` (elementwise) or ``Σ_t d_t d_tᵀ`` ``[B, K, K]`` over dimension 0 of ``[t, B, ...]``."""
        if not self.cross:
            return (deviations ** 2).sum(0)
        d = deviations.reshape(*deviations.shape[:2], deviations.shape[2:].numel())  # [t, B, K]; K = 1 for outputs [B]
        return torch.einsum("tbk,tbl->bkl", d, d)

    def add(self, outputs: Tensor) -> None:
        """Add a chunk ``[k, B, ...]``: its mean and squared deviations merged into the running ones."""
        k = outputs.shape[0]
        mean_b = outputs.mean(0)
        m2_b = self._squares(outputs - mean_b)
        if self.mean is None or self.m2 is None:
            self.n, self.mean, self.m2 = k, mean_b, m2_b
            return
        n = self.n + k
        delta = mean_b - self.mean
        self.mean = self.mean + delta * (k / n)
        self.m2 = self.m2 + m2_b + self._squares(delta[None]) * (self.n * k / n)
        self.n = n

    def moments(self) -> tuple[Tensor, Tensor]:
        """Mean and unbiased variance (covariance with ``cross``) of everything added so far."""
        if self.mean is None or self.m2 is None:
            raise ValueError("no outputs were added")
        var = self.m2 / (self.n - 1) if self.n > 1 else torch.zeros_like(self.m2)
        return self.mean, var


def sampled_moments(likelihood: _ReadsSamples, outputs: Tensor, noise_variance: Tensor) -> SampledOutputs:
    """The likelihood's per-sample mean and noise variance of outputs ``[T, B, ...]``."""
    return SampledOutputs(*likelihood.sample_moments(outputs, noise_variance))


class PredictionAccumulator:
    """The Monte-Carlo predictive over chunks of sampled outputs ``[k, B, ...]``: ``mean = E_θ[μ]``,
    ``variance = Var_θ[μ]`` (unbiased), ``total_variance = variance + E_θ[noise]``, without holding every chunk;
    with ``covariance`` also ``Cov_θ[μ]`` ``[B, K, K]`` and ``total_covariance = Cov_θ[μ] + diag(E_θ[noise])``
    (refused over the chunk policy, :func:`check_covariance_size`, unless ``chunk_size`` is given)."""

    def __init__(self, likelihood: _ReadsSamples, noise_variance: Tensor, covariance: bool = False,
                 chunk_size: int | None = None) -> None:
        self.likelihood, self.noise_variance = likelihood, noise_variance
        self.means = StreamingMoments()
        self.cross = StreamingMoments(cross=True) if covariance else None
        self.chunk_size = chunk_size
        self.noise_sum: Tensor | None = None

    def add(self, outputs: Tensor) -> None:
        """Add a chunk of sampled outputs ``[k, B, ...]``: the likelihood's means into the moments, its noise into
        the running sum."""
        s = sampled_moments(self.likelihood, outputs, self.noise_variance)
        self.means.add(s.mean)
        if self.cross is not None:
            if self.cross.n == 0:
                check_covariance_size(s.mean.shape[1], s.mean.shape[2:].numel(), self.chunk_size)
            self.cross.add(s.mean)
        total = s.noise_variance.sum(0)
        self.noise_sum = total if self.noise_sum is None else self.noise_sum + total

    def prediction(self) -> Prediction:
        """The predictive of everything added so far."""
        mean, var = self.means.moments()
        assert self.noise_sum is not None  # moments() raised otherwise
        noise = self.noise_sum / self.means.n
        pred = Prediction(mean, var, var + noise, variance_samples=self.means.n)
        return pred if self.cross is None else with_covariance(pred, self.cross.moments()[1], noise)
