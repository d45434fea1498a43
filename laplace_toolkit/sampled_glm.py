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

from typing import Any, Iterable, Iterator

import torch
from torch import Tensor, nn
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

    deviations = {n: d.to(at[n]) for n, d in deviations.items()}
    with torch.no_grad():
        try:
            means, tangents = vmap(push)(deviations)
            return means[0], tangents
        except (RuntimeError, NotImplementedError, ValueError):
            pass  # an op without a batching rule: loop instead
        S = next(iter(deviations.values())).shape[0]
        pairs = [push({n: d[s] for n, d in deviations.items()}) for s in range(S)]
        return pairs[0][0], torch.stack([t for _, t in pairs])


def output_elements(posterior: Posterior, inputs: Inputs) -> int:
    """Output elements K of one sample (a forward pass of the first, without gradients)."""
    return one_sample_sizes(posterior, inputs)[0]


def one_sample_sizes(posterior: Posterior, inputs: Inputs) -> tuple[int, int]:
    """``(K, A)``: output elements of one sample and the elements of every module's output in its forward pass
    (the first sample, without gradients)."""
    total = [0]

    def count(module: nn.Module, args: Any, out: Any) -> None:
        total[0] += sum(t.numel() for t in (out if isinstance(out, (tuple, list)) else [out]) if isinstance(t, Tensor))
    leaves = [m for m in posterior.model.modules() if not list(m.children())]
    handles = [m.register_forward_hook(count) for m in leaves]
    try:
        with torch.no_grad():
            K = int(call(posterior.model, map_inputs(lambda t: t[:1], inputs))[0].numel())
    finally:
        for h in handles:
            h.remove()
    return K, max(total[0], K)


def draws_per_chunk(posterior: Posterior, inputs: Inputs) -> int:
    """Deviations pushed at once by default: the chunk policy over ``2·B·A`` elements per draw (every module's
    output and its tangent, :func:`one_sample_sizes`)."""
    return samples_per_chunk(2 * batch_size(inputs) * one_sample_sizes(posterior, inputs)[1])


def pushed_moments(posterior: Posterior, inputs: Inputs, chunks: Iterable[dict[str, Tensor]],
                   covariance: bool = False) -> tuple[Tensor, Tensor, Tensor | None]:
    """``(f(x; θ*), v̂ = (1/S) Σ_s (J δ_s)², Ĉ = (1/S) Σ_s (J δ_s)(J δ_s)ᵀ or None)`` over the deviations of
    ``chunks`` (each ``{name: [k, *shape]}``, S in all): ``[B, *out]``, ``[B, *out]``, ``[B, K, K]``."""
    mean: Tensor | None = None
    squares: Tensor | None = None
    cross: Tensor | None = None
    done = 0
    for dev in chunks:
        mean, t = output_deviations(posterior, inputs, dev)
        squares = (t ** 2).sum(0) if squares is None else squares + (t ** 2).sum(0)
        if covariance:
            flat = t.reshape(*t.shape[:2], t.shape[2:].numel())  # [s, B, K]; K = 1 for outputs [B]
            c = torch.einsum("sbk,sbl->bkl", flat, flat)
            cross = c if cross is None else cross + c
        done += t.shape[0]
    if mean is None or squares is None:
        raise ValueError("no deviations to push")
    return mean, squares / done, None if cross is None else cross / done


def slices(deviations: dict[str, Tensor], step: int) -> Iterator[dict[str, Tensor]]:
    """Fixed deviations ``{name: [S, *shape]}`` in chunks of ``step`` along S."""
    S = next(iter(deviations.values())).shape[0]
    for start in range(0, S, step):
        yield {n: d[start:start + step] for n, d in deviations.items()}


def sampled_moments(posterior: Posterior, inputs: Inputs, n_samples: int, seed: int | torch.Generator = 0,
                    chunk_size: int | None = None, covariance: bool = False) -> tuple[Tensor, Tensor, Tensor | None]:
    """:func:`pushed_moments` of ``S = n_samples`` deviations drawn ``chunk_size`` at a time (default
    :func:`draws_per_chunk`) from one generator, at the posterior's (N, τ, σ²)."""
    total = sampling.sample_count(n_samples, "n_samples for the sampled GLM variance")
    step = draws_per_chunk(posterior, inputs) if chunk_size is None else sampling.sample_count(chunk_size, "chunk_size")
    g = sampling.generator(seed)
    Nc, tau = posterior.curvature_scale(), posterior.prior_precision

    def chunks() -> Iterator[dict[str, Tensor]]:
        for start in range(0, total, step):
            k = min(step, total - start)
            yield sampling.deviations(posterior.blocks, posterior.names, sampling.block_noise(posterior.blocks, k, g),
                                      Nc, tau)
    return pushed_moments(posterior, inputs, chunks(), covariance)
