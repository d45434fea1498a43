"""The diagonal's squared gradients and the Kronecker factors, from what a :class:`Tap` recorded.

Notation: ``a`` is a tap's input ``[B, S, in]``, ``gs`` the output gradients ``[K, B, S, out]`` of the K
backward vectors with weights ``ws`` (K numbers). The diagonal asks the tap's layer rule
(:mod:`.layers`); the Kronecker factors of a linear map ``y_s = W a_s + b`` follow from ``a`` and ``gs``
whatever the layer, by the expand convention.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from torch import Tensor

from .taps import Tap


def add_squared_gradients(tap: Tap, ws: Sequence[float], acc: dict[str, Tensor]) -> None:
    """Add the sums of squared per-sample gradients of the tap's parameters to ``acc`` (in place), through
    its rule's :meth:`~.layers.LayerRule.add_squared_gradients` (given the rule's own record of a single call,
    :meth:`.Tap.recorded`)."""
    tap.rule.add_squared_gradients(tap.module, tap.recorded(), tap.output_grads(), ws,
                                   {role: acc[name] for role, name in tap.names.items()})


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
