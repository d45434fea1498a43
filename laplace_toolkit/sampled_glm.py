"""The GLM variance of many output elements by sampling: ``diag(J Σ Jᵀ) = E_δ[(J δ)²]``, ``δ ~ N(0, Σ)``.

The exact GLM variance (:mod:`.linearized`) runs one backward vector per output element, so its time and memory
grow with the K output elements of a sample (a 64×64 depth map: K = 4,096). Here each of S posterior deviations
``δ_s = Σ^{1/2} z_s`` (the blocks' ``scale_noise(noise(S))``, the parameter sets the MC predictive draws for the
same seed and chunk size) is pushed through the linearised model by one forward-mode JVP of
``torch.func.functional_call`` at θ_MAP, ``J δ_s`` ``[B, *out]``, and

``v̂ = (1/S) Σ_s (J δ_s)²``, unbiased, with ``S·v̂ / v ~ χ²_S`` per element (relative standard deviation
``sqrt(2/S)``),

at the cost of S JVPs (about 2–3 forward passes each), whatever K is; with ``covariance``, the same draws give
``(1/S) Σ_s (J δ_s)(J δ_s)ᵀ``. The model is never written to.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torch.func import functional_call, jvp, vmap

from . import sampling
from .batches import Inputs, batch_size, call, map_inputs
from .curvature.chunks import samples_per_chunk
from .options import GLMVariance

#: ``glm_variance="auto"`` is exact up to this many output elements per sample, sampled above
#: (docs/api.md, "Dense outputs", has the measurement)
GLM_EXACT_MAX_OUTPUTS = 256

#: a :class:`~laplace_toolkit.Posterior` (not imported: the posterior module imports this one)
Posterior = Any


def choose(glm_variance: GLMVariance | str, output_elements: int) -> GLMVariance:
    """The GLM variance to compute for ``output_elements`` per sample: ``"auto"`` is ``"exact"`` up to
    :data:`GLM_EXACT_MAX_OUTPUTS`, ``"sampled"`` above; the others as given."""
    if glm_variance == "auto":
        return GLMVariance.EXACT if output_elements <= GLM_EXACT_MAX_OUTPUTS else GLMVariance.SAMPLED
    return GLMVariance.check(glm_variance, "glm_variance", extra=("auto",))


def output_deviations(posterior: Posterior, inputs: Inputs, deviations: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
    """``(f(x; θ*) [B, *out], J δ [S, B, *out])`` for deviations ``{name: [S, *shape]}`` of the Bayesian
    parameters: one JVP per deviation (vmapped; a loop for a model ``vmap`` cannot batch)."""
    model, at = posterior.model, posterior.map_params

    def f(p: dict[str, Tensor]) -> Tensor:
        return call(lambda *a, **k: functional_call(model, p, a, k), inputs)

    def push(d: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        pair = jvp(f, (at,), (d,))
        return pair[0], pair[1]

    with torch.no_grad():
        try:
            means, tangents = vmap(push)(deviations)
            return means[0], tangents
        except (RuntimeError, NotImplementedError, ValueError):
            pass  # an op without a batching rule: loop instead
        S = next(iter(deviations.values())).shape[0]
        pairs = [push({n: d[s] for n, d in deviations.items()}) for s in range(S)]
        return pairs[0][0], torch.stack([t for _, t in pairs])


def draws_per_chunk(inputs: Inputs, output_elements: int) -> int:
    """Deviations pushed at once by default: the chunk policy over the tangent outputs ``B·K`` per draw."""
    return samples_per_chunk(batch_size(inputs) * output_elements)


def sampled_moments(posterior: Posterior, inputs: Inputs, n_samples: int, seed: int | torch.Generator = 0,
                    chunk_size: int | None = None, covariance: bool = False) -> tuple[Tensor, Tensor, Tensor | None]:
    """``(f(x; θ*), v̂ = (1/S) Σ_s (J δ_s)², Ĉ = (1/S) Σ_s (J δ_s)(J δ_s)ᵀ or None)`` over ``S = n_samples``
    deviations drawn ``chunk_size`` at a time (default :func:`draws_per_chunk`) from one generator: ``[B, *out]``,
    ``[B, *out]``, ``[B, K, K]``."""
    if int(n_samples) < 1:
        raise ValueError(f"n_samples must be at least 1 for the sampled GLM variance, got {n_samples}")
    with torch.no_grad():
        one = call(posterior.model, map_inputs(lambda t: t[:1], inputs))[0].numel()
    step = draws_per_chunk(inputs, one) if chunk_size is None else int(chunk_size)
    if step < 1:
        raise ValueError(f"chunk_size must be at least 1, got {chunk_size}")
    g = sampling.generator(seed)
    Nc, tau = posterior.curvature_scale(), posterior.prior_precision
    mean: Tensor | None = None
    squares: Tensor | None = None
    cross: Tensor | None = None
    done = 0
    while done < int(n_samples):
        k = min(step, int(n_samples) - done)
        dev = sampling.deviations(posterior.blocks, posterior.names, sampling.block_noise(posterior.blocks, k, g),
                                  Nc, tau)
        mean, t = output_deviations(posterior, inputs, dev)
        sq = (t ** 2).sum(0)
        squares = sq if squares is None else squares + sq
        if covariance:
            flat = t.flatten(2)
            c = torch.einsum("sbk,sbl->bkl", flat, flat)
            cross = c if cross is None else cross + c
        done += k
    assert mean is not None and squares is not None
    return mean, squares / done, None if cross is None else cross / done
