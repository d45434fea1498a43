"""Monte-Carlo Bayesian model averaging: outputs under sampled parameter sets, and their moments.

``mean = (1/T) Σ_t f(x; θ_t)``, ``variance = (1/(T−1)) Σ_t (f(x; θ_t) − mean)²`` (epistemic) and
``total_variance = variance + noise_variance``. Sampled parameters go through
``torch.func.functional_call``; the model is never written to.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor, nn
from torch.func import functional_call, vmap

from .batches import Inputs, batch_size, call, concat_outputs, eval_mode  # noqa: F401 (eval_mode re-exported)


class _ReadsSamples(Protocol):
    """The part of :class:`~laplace_toolkit.likelihood.Likelihood` the Monte-Carlo predictive uses."""

    def sample_moments(self, output: Tensor, noise_variance: Tensor) -> tuple[Tensor, Tensor]: ...


@dataclass
class Prediction:
    """Predictive moments, each shaped like the model output ``[B, ...]``."""

    mean: Tensor
    variance: Tensor        # epistemic: variance of the output over parameter samples
    total_variance: Tensor  # variance + the noise variance of the likelihood

    @property
    def std(self) -> Tensor:
        """``sqrt(total_variance)``."""
        return self.total_variance.sqrt()


def concat_predictions(preds: list[Prediction]) -> Prediction:
    """Per-batch predictions pooled along dimension 0 like :func:`~laplace_toolkit.batches.concat_outputs`."""
    if len(preds) == 1:
        return preds[0]
    return Prediction(concat_outputs([p.mean for p in preds]), concat_outputs([p.variance for p in preds]),
                      concat_outputs([p.total_variance for p in preds]))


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
                    chunk_size: int | None = None) -> Tensor:
    """``[T, B, ...]`` outputs for ``T`` parameter sets ``params`` ({name: [T, *shape]})."""
    def run(p: dict[str, Tensor]) -> Tensor:
        return call(lambda *a, **k: functional_call(model, p, a, k), inputs)

    T = next(iter(params.values())).shape[0]
    with torch.no_grad():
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
    (Chan et al.'s pairwise update of count, mean and sum of squared deviations)."""

    def __init__(self) -> None:
        self.n = 0
        self.mean: Tensor | None = None
        self.m2: Tensor | None = None

    def add(self, outputs: Tensor) -> None:
        k = outputs.shape[0]
        mean_b = outputs.mean(0)
        m2_b = ((outputs - mean_b) ** 2).sum(0)
        if self.mean is None or self.m2 is None:
            self.n, self.mean, self.m2 = k, mean_b, m2_b
            return
        n = self.n + k
        delta = mean_b - self.mean
        self.mean = self.mean + delta * (k / n)
        self.m2 = self.m2 + m2_b + delta ** 2 * (self.n * k / n)
        self.n = n

    def moments(self) -> tuple[Tensor, Tensor]:
        """Mean and unbiased variance of everything added so far."""
        if self.mean is None or self.m2 is None:
            raise ValueError("no outputs were added")
        var = self.m2 / (self.n - 1) if self.n > 1 else torch.zeros_like(self.mean)
        return self.mean, var


def sampled_moments(likelihood: _ReadsSamples, outputs: Tensor, noise_variance: Tensor) -> SampledOutputs:
    """The likelihood's per-sample mean and noise variance of outputs ``[T, B, ...]``."""
    return SampledOutputs(*likelihood.sample_moments(outputs, noise_variance))


class PredictionAccumulator:
    """The Monte-Carlo predictive over chunks of sampled outputs ``[k, B, ...]``: ``mean = E_θ[μ]``,
    ``variance = Var_θ[μ]`` (unbiased), ``total_variance = variance + E_θ[noise]``, without holding every chunk."""

    def __init__(self, likelihood: _ReadsSamples, noise_variance: Tensor) -> None:
        self.likelihood, self.noise_variance = likelihood, noise_variance
        self.means = StreamingMoments()
        self.noise_sum: Tensor | None = None

    def add(self, outputs: Tensor) -> None:
        s = sampled_moments(self.likelihood, outputs, self.noise_variance)
        self.means.add(s.mean)
        total = s.noise_variance.sum(0)
        self.noise_sum = total if self.noise_sum is None else self.noise_sum + total

    def prediction(self) -> Prediction:
        """The predictive of everything added so far."""
        mean, var = self.means.moments()
        assert self.noise_sum is not None  # moments() raised otherwise
        return Prediction(mean, var, var + self.noise_sum / self.means.n)
