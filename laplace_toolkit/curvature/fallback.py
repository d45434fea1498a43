"""Per-sample squared gradients for parameters no fast kernel covers, with ``torch.func``.

For sample ``n`` and backward vectors ``v_k`` the gradient is ``∂(v_kᵀ f(x_n; θ)) / ∂θ``, computed with
``vmap`` over samples of a ``vjp`` of ``functional_call(model, θ, x_n)``. Modules that ``vmap`` cannot
batch fall back to a loop over samples with plain autograd. The model's parameters are never written.
"""

from __future__ import annotations

import warnings

import torch
from torch import Tensor, nn
from torch.func import functional_call, vjp, vmap

from ..batches import Inputs, call, map_inputs
from .chunks import sample_chunks


def _slice(inputs: Inputs, c: slice) -> Inputs:
    return map_inputs(lambda t: t[c], inputs)


def _vmapped(model: nn.Module, params: dict[str, Tensor], inputs: Inputs, vectors: Tensor,
             ws: Tensor) -> dict[str, Tensor]:
    def one(p: dict[str, Tensor], x: Inputs, v: Tensor) -> dict[str, Tensor]:
        x1 = map_inputs(lambda t: t.unsqueeze(0), x)

        def f(q: dict[str, Tensor]) -> Tensor:
            return call(lambda *a, **k: functional_call(model, q, a, k), x1)[0]

        pullback = vjp(f, p)[1]
        grads = vmap(pullback)(v)[0]  # {name: [K, *shape]}
        return {n: torch.tensordot(ws, g ** 2, dims=1) for n, g in grads.items()}

    per = vmap(one, in_dims=(None, 0, 1))(params, inputs, vectors)
    return {n: g.sum(0) for n, g in per.items()}


def _looped(model: nn.Module, params: dict[str, Tensor], inputs: Inputs, vectors: Tensor,
            ws: Tensor) -> dict[str, Tensor]:
    named = dict(model.named_parameters())
    plist = [named[n] for n in params]
    out = {n: torch.zeros_like(p) for n, p in params.items()}
    B = vectors.shape[1]
    for i in range(B):
        y = call(model, _slice(inputs, slice(i, i + 1)))
        for k in range(vectors.shape[0]):
            gs = torch.autograd.grad(y, plist, vectors[k, i:i + 1], retain_graph=True,
                                     allow_unused=True)
            for n, g in zip(params, gs):
                if g is not None:
                    out[n] += ws[k] * g ** 2
    return out


def squared_gradients(model: nn.Module, names: list[str], inputs: Inputs, vectors: Tensor,
                      ws: Tensor) -> dict[str, Tensor]:
    """``Σ_n Σ_k w_k (∂ v_knᵀ f(x_n) / ∂θ)²`` for the parameters ``names``; ``vectors``: ``[K, B, ...]``."""
    named = dict(model.named_parameters())
    params = {n: named[n].detach() for n in names}
    size = sum(p.numel() for p in params.values()) * vectors.shape[0]
    B = vectors.shape[1]
    total = {n: torch.zeros_like(p) for n, p in params.items()}
    for c in sample_chunks(B, size):
        x, v = _slice(inputs, c), vectors[:, c]
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # vmap's "performance drop" notices
                part = _vmapped(model, params, x, v, ws)
        except (RuntimeError, NotImplementedError, ValueError):
            part = _looped(model, params, x, v, ws)
        for n in total:
            total[n] += part[n].detach()
    return total


def _flat_grads(grads: dict[str, Tensor], names: list[str], lead: int) -> Tensor:
    return torch.cat([grads[n].reshape(*grads[n].shape[:lead], -1) for n in names], dim=-1)


def per_sample_gradients(model: nn.Module, names: list[str], inputs: Inputs, vectors: Tensor,
                         keep_graph: bool = False) -> Tensor:
    """``[K, B, P]``: ``∂(v_knᵀ f(x_n)) / ∂θ`` per vector k and sample n, flattened over ``names`` in order;
    with ``keep_graph`` differentiable in ``inputs`` (else detached)."""
    done = (lambda t: t) if keep_graph else (lambda t: t.detach())
    named = dict(model.named_parameters())
    params = {n: named[n].detach() for n in names}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)

            def one(x: Inputs, v: Tensor) -> Tensor:
                x1 = map_inputs(lambda t: t.unsqueeze(0), x)

                def f(q: dict[str, Tensor]) -> Tensor:
                    return call(lambda *a, **k: functional_call(model, q, a, k), x1)[0]

                pullback = vjp(f, params)[1]
                return _flat_grads(vmap(pullback)(v)[0], names, 1)  # [K, P]

            return done(vmap(one, in_dims=(0, 1), out_dims=1)(inputs, vectors))
    except (RuntimeError, NotImplementedError, ValueError):
        pass
    plist = [named[n] for n in names]
    K, B = vectors.shape[:2]
    rows = []
    for i in range(B):
        y = call(model, _slice(inputs, slice(i, i + 1)))
        per_k = []
        for k in range(K):
            gs = torch.autograd.grad(y, plist, vectors[k, i:i + 1], retain_graph=True, create_graph=keep_graph,
                                     allow_unused=True)
            per_k.append(torch.cat([(g if g is not None else torch.zeros_like(p)).reshape(-1)
                                    for g, p in zip(gs, plist)]))
        rows.append(torch.stack(per_k))
    return done(torch.stack(rows, dim=1))
