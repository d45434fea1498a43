"""The linearised (GLM) predictive: ``f(x; θ) ≈ f(x; θ*) + J(x)(θ − θ*)``, so the output is Gaussian with
mean ``f(x; θ*)`` and variance ``diag(J Σ Jᵀ)`` per output element, ``Σ = (N·F + τI)⁻¹``.

No P×P matrix is formed: per-sample Jacobians ``J`` (``[B, *out, *param]`` per parameter, from
``torch.func.jacrev``, chunked over samples) are contracted block by block — ``Σ_p σ²_p J_p²`` for a
diagonal block, ``Σ (Q_Gᵀ J Q_A)² ⊘ (N·λ_G λ_Aᵀ + τ)`` for a Kronecker block. The Jacobians do not depend on
(N, τ), so tuning computes them once and re-contracts them per trial.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import Tensor
from torch.func import functional_call, jacrev, vmap

from .batches import Inputs, batch_size, call, map_inputs
from .predictive import Prediction, _vmappable

if TYPE_CHECKING:
    from .posterior import Posterior

#: per chunk, at most this many Jacobian entries (samples × outputs × parameters) are held at once
MAX_JACOBIAN_ENTRIES = 2 ** 25


def jacobians(posterior: "Posterior", inputs: Inputs, chunk_size: int | None = None
              ) -> tuple[Tensor, list[dict[str, Tensor]]]:
    """MAP outputs ``[B, *out]`` and per-sample Jacobians in chunks: ``[{name: [b, *out, *shape]}, …]``."""
    model, params = posterior.model, {n: posterior.map_params[n] for n in posterior.names}

    def single(p: dict[str, Tensor], x_one: Inputs) -> Tensor:
        x = map_inputs(lambda t: t.unsqueeze(0), x_one)
        return call(lambda *a, **k: functional_call(model, p, a, k), x).squeeze(0)

    with torch.no_grad():
        mean = call(lambda *a, **k: functional_call(model, params, a, k), inputs)
    B = batch_size(inputs)
    per_sample = mean[0].numel() * posterior.num_params
    chunk = chunk_size or max(1, MAX_JACOBIAN_ENTRIES // max(per_sample, 1))
    use_vmap = _vmappable(model, inputs)
    chunks = []
    for start in range(0, B, chunk):
        part = map_inputs(lambda t: t[start:start + chunk], inputs)
        if use_vmap:
            try:
                chunks.append(vmap(jacrev(single), in_dims=(None, 0))(params, part))
                continue
            except (RuntimeError, NotImplementedError, ValueError):
                use_vmap = False  # an op without a batching rule: one sample at a time
        n = batch_size(part)
        rows = [jacrev(single)(params, map_inputs(lambda t: t[i], part)) for i in range(n)]
        chunks.append({k: torch.stack([r[k] for r in rows]) for k in params})
    return mean, chunks


def jacobian_variance(posterior: "Posterior", chunks: list[dict[str, Tensor]], out_shape: torch.Size,
                      scale: float | None = None, prior_precision: float | None = None) -> Tensor:
    """``diag(J Σ Jᵀ)`` ``[B, *out]`` from :func:`jacobians` chunks for (N, τ) (default: the posterior's)."""
    scale = posterior.scale if scale is None else scale
    prior = posterior.prior_precision if prior_precision is None else prior_precision
    k = math.prod(out_shape)
    parts = []
    for jac in chunks:
        b = next(iter(jac.values())).shape[0]
        flat = {n: j.reshape(b * k, *posterior.map_params[n].shape) for n, j in jac.items()}
        var = sum(block.jacobian_variance({n: flat[n] for n in block.names}, scale, prior)
                  for block in posterior.blocks)
        parts.append(var.reshape(b, *out_shape))
    return torch.cat(parts)


def predict_glm(posterior: "Posterior", inputs: Inputs, chunk_size: int | None = None) -> Prediction:
    """The linearised predictive of ``posterior`` at ``inputs`` (a :class:`Prediction`)."""
    mean, chunks = jacobians(posterior, inputs, chunk_size)
    var = jacobian_variance(posterior, chunks, mean.shape[1:])
    noise = posterior.noise_variance.to(mean)
    return Prediction(mean, var, var + noise)
