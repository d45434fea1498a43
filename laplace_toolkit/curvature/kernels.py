"""Per-sample squared-gradient kernels and Kronecker factors, from what a :class:`Tap` recorded.

Notation: ``a`` is a tap's input ``[B, S, in]``, ``gs`` the output gradients ``[K, B, S, out]`` of the K
backward vectors with weights ``ws`` (K numbers). The per-sample weight gradient of a linear op is
``G_n = Σ_s g_ns a_nsᵀ``; the diagonal kernel returns ``Σ_k w_k Σ_n G_n ⊙ G_n``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from .taps import Tap

#: elements of per-sample gradients materialised at once when positions share a weight
CHUNK_ELEMENTS = 1 << 24


def _chunks(batch: int, per_sample: int):
    step = max(1, CHUNK_ELEMENTS // max(per_sample, 1))
    for start in range(0, batch, step):
        yield slice(start, min(batch, start + step))


def linear_squared(a: Tensor, gs: Tensor, ws: Sequence[float], W: Tensor, b: Tensor | None) -> None:
    """Add the weight ``[out, in]`` and bias ``[out]`` sums of squared per-sample gradients to ``W``, ``b``."""
    if a.shape[1] == 1:  # no weight sharing: Σ_n g_n² a_n²ᵀ is one matrix product, added in place
        g = gs[:, :, 0]
        if len(ws) == 1:
            g2, alpha = g[0] ** 2, ws[0]
        else:
            uniform = all(w == ws[0] for w in ws)
            g2 = (g ** 2).sum(0) if uniform else torch.tensordot(g.new_tensor(ws), g ** 2, dims=1)
            alpha = ws[0] if uniform else 1.0
        W.addmm_(g2.T, a[:, 0] ** 2, alpha=alpha)
        if b is not None:
            b.add_(g2.sum(0), alpha=alpha)
        return
    for c in _chunks(a.shape[0], W.numel()):
        for g, w in zip(gs, ws):
            per = torch.einsum("bso,bsi->boi", g[c], a[c])
            W += w * (per ** 2).sum(0)
            if b is not None:
                b += w * (g[c].sum(1) ** 2).sum(0)


def elementwise_squared(u: Tensor, gs: Tensor, ws: Sequence[float]) -> tuple[Tensor, Tensor]:
    """Scale ``[C]`` and shift ``[C]`` sums for ``y = u ⊙ γ + β`` (norm layers): ``G_n = Σ_s g_ns ⊙ u_ns``."""
    gamma = u.new_zeros(u.shape[-1])
    beta = u.new_zeros(u.shape[-1])
    for g, w in zip(gs, ws):
        gamma += w * ((g * u).sum(1) ** 2).sum(0)
        beta += w * (g.sum(1) ** 2).sum(0)
    return gamma, beta


def embedding_squared(idx: Tensor, gs: Tensor, ws: Sequence[float], num_embeddings: int,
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


def add_squared_gradients(tap: Tap, ws: Sequence[float], acc: dict[str, Tensor]) -> None:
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


@dataclass
class KroneckerSums:
    """Running sums behind one layer's Kronecker factors (see :func:`add_kronecker_factors`).

    ``aa`` ``[in, in]``: ``Σ aᵀa / S``; ``a_sum`` ``[in]``: ``Σ a / S``; ``rows``: ``Σ rows / S`` (the bias
    column's entries); ``G`` ``[out, out]``: ``Σ_k w_k Σ gᵀg``. Sums over batches; divided by N at the end.
    """

    aa: Tensor
    a_sum: Tensor | None
    rows: float
    G: Tensor

    def factors(self) -> tuple[Tensor, Tensor]:
        """``(A, G)`` sums: ``A = [[Σaᵀa, Σa], [Σaᵀ, rows]]`` with a bias, ``Σaᵀa`` without (each batch's
        terms already divided by its S)."""
        if self.a_sum is None:
            return self.aa, self.G
        n = self.aa.shape[0]
        A = self.aa.new_empty(n + 1, n + 1)
        A[:n, :n], A[:n, n], A[n, :n], A[n, n] = self.aa, self.a_sum, self.a_sum, self.rows
        return A, self.G


def add_kronecker_factors(tap: Tap, ws: Sequence[float], acc: KroneckerSums | None) -> KroneckerSums:
    """Add one batch to the sums for ``A = Σ_{n,s} ã ãᵀ / S`` (``ã = [a, 1]`` with a bias) and
    ``G = Σ_k w_k Σ_{n,s} g gᵀ``; returns the sums (new ones when ``acc`` is None).

    The *expand* convention for weight sharing (Eschenhagen et al., 2023, "Kronecker-Factored
    Approximate Curvature for Modern Neural Network Architectures"): every shared position counts as
    an extra sample in G, and A is averaged over positions. Both products go in place into the
    accumulators (``addmm_``); the bias row is assembled once, in :meth:`KroneckerSums.factors`.
    """
    a = tap.input()
    S = a.shape[1]
    a2 = a.reshape(-1, a.shape[-1])
    gs = tap.output_grads()
    out = gs.shape[-1]
    if acc is None:
        acc = KroneckerSums(a2.new_zeros(a2.shape[-1], a2.shape[-1]),
                            a2.new_zeros(a2.shape[-1]) if "bias" in tap.names else None, 0.0,
                            gs.new_zeros(out, out))
    acc.aa.addmm_(a2.T, a2, alpha=1.0 / S)
    if acc.a_sum is not None:
        acc.a_sum.add_(a2.sum(0), alpha=1.0 / S)
    acc.rows += a2.shape[0] / S
    if all(w == ws[0] for w in ws):  # the usual case: one weight for every vector
        g = gs.reshape(-1, out)
        acc.G.addmm_(g.T, g, alpha=ws[0])
    else:
        g = (gs * gs.new_tensor(ws).sqrt().view(-1, 1, 1, 1)).reshape(-1, out)
        acc.G.addmm_(g.T, g)
    return acc
