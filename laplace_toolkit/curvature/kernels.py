"""Per-sample squared-gradient kernels and Kronecker factors, from what a :class:`Tap` recorded.

Notation: ``a`` is a tap's input ``[B, S, in]``, ``gs`` the output gradients ``[K, B, S, out]`` of the K
backward vectors with weights ``ws`` ``[K]``. The per-sample weight gradient of a linear op is
``G_n = Σ_s g_ns a_nsᵀ``; the diagonal kernel returns ``Σ_k w_k Σ_n G_n ⊙ G_n``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .taps import Tap

#: elements of per-sample gradients materialised at once when positions share a weight
CHUNK_ELEMENTS = 1 << 24


def _chunks(batch: int, per_sample: int):
    step = max(1, CHUNK_ELEMENTS // max(per_sample, 1))
    for start in range(0, batch, step):
        yield slice(start, min(batch, start + step))


def linear_squared(a: Tensor, gs: Tensor, ws: Tensor, W: Tensor, b: Tensor | None) -> None:
    """Add the weight ``[out, in]`` and bias ``[out]`` sums of squared per-sample gradients to ``W``, ``b``."""
    if a.shape[1] == 1:  # no weight sharing: Σ_n g_n² a_n²ᵀ is one matrix product, added in place
        g2 = torch.tensordot(ws, gs[:, :, 0] ** 2, dims=1)
        W.addmm_(g2.T, a[:, 0] ** 2)
        if b is not None:
            b += g2.sum(0)
        return
    for c in _chunks(a.shape[0], W.numel()):
        for g, w in zip(gs, ws):
            per = torch.einsum("bso,bsi->boi", g[c], a[c])
            W += w * (per ** 2).sum(0)
            if b is not None:
                b += w * (g[c].sum(1) ** 2).sum(0)


def elementwise_squared(u: Tensor, gs: Tensor, ws: Tensor) -> tuple[Tensor, Tensor]:
    """Scale ``[C]`` and shift ``[C]`` sums for ``y = u ⊙ γ + β`` (norm layers): ``G_n = Σ_s g_ns ⊙ u_ns``."""
    gamma = u.new_zeros(u.shape[-1])
    beta = u.new_zeros(u.shape[-1])
    for g, w in zip(gs, ws):
        gamma += w * ((g * u).sum(1) ** 2).sum(0)
        beta += w * (g.sum(1) ** 2).sum(0)
    return gamma, beta


def embedding_squared(idx: Tensor, gs: Tensor, ws: Tensor, num_embeddings: int,
                      padding_idx: int | None) -> Tensor:
    """``[V, D]`` sums; a sample's gradient of row r sums ``g`` over its positions with index r."""
    B, S = idx.shape
    keys = (torch.arange(B, device=idx.device)[:, None] * num_embeddings + idx).reshape(-1)
    uniq, inv = torch.unique(keys, return_inverse=True)
    rows = uniq % num_embeddings
    out = gs.new_zeros(num_embeddings, gs.shape[-1])
    for g, w in zip(gs, ws):
        summed = g.new_zeros(uniq.numel(), g.shape[-1]).index_add_(0, inv, g.reshape(B * S, -1))
        out.index_add_(0, rows, w * summed ** 2)
    if padding_idx is not None:
        out[padding_idx] = 0
    return out


def add_squared_gradients(tap: Tap, ws: Tensor, acc: dict[str, Tensor]) -> None:
    """Add the sums of squared per-sample gradients of the tap's parameters to ``acc`` (in place)."""
    a, gs = tap.input(), tap.output_grads()
    if tap.kind == "linear":
        W = acc[tap.names["weight"]].view(gs.shape[-1], a.shape[-1]) if "weight" in tap.names else \
            a.new_zeros(gs.shape[-1], a.shape[-1])
        linear_squared(a, gs, ws, W, acc.get(tap.names.get("bias", "")))
        return
    if tap.kind == "norm":
        gamma, beta = elementwise_squared(a, gs, ws)
        parts = {"weight": gamma, "bias": beta}
    elif tap.kind == "embedding":
        parts = {"weight": embedding_squared(a, gs, ws, tap.num_embeddings, tap.padding_idx)}
    else:  # pragma: no cover - a tap of unknown kind is a programming error
        raise AssertionError(tap.kind)
    for role, name in tap.names.items():
        acc[name] += parts[role].reshape(acc[name].shape)


def kronecker_factors(tap: Tap, ws: Tensor) -> tuple[Tensor, Tensor]:
    """Sums for ``A = Σ_{n,s} ã ãᵀ / S`` (``ã = [a, 1]`` with a bias) and ``G = Σ_k w_k Σ_{n,s} g gᵀ``.

    The *expand* convention for weight sharing (Eschenhagen et al., 2023, "Kronecker-Factored
    Approximate Curvature for Modern Neural Network Architectures"): every shared position counts as
    an extra sample in G, and A is averaged over positions.
    """
    a = tap.input()
    S = a.shape[1]
    a2 = a.reshape(-1, a.shape[-1])
    A = a2.T @ a2
    if "bias" in tap.names:  # [[aᵀa, Σa], [Σaᵀ, count]] without copying a next to a column of ones
        total = a2.sum(0)
        full = A.new_empty(A.shape[0] + 1, A.shape[1] + 1)
        full[:-1, :-1], full[:-1, -1], full[-1, :-1], full[-1, -1] = A, total, total, a2.shape[0]
        A = full
    gs = tap.output_grads()
    if bool((ws == ws[0]).all()):  # the usual case: one weight for every vector
        g = gs.reshape(-1, gs.shape[-1])
        G = ws[0] * (g.T @ g)
    else:
        g = (gs * ws.sqrt().view(-1, 1, 1, 1)).reshape(-1, gs.shape[-1])
        G = g.T @ g
    return A / S, G
