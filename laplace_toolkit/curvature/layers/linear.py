"""``nn.Linear`` and ``nn.Conv2d`` (its unfolded patches): ``y_s = W a_s + b`` at every position s.

The per-sample weight gradient is ``ĝ_W = Σ_s g_s a_sᵀ`` ``[out, in]`` and the bias's ``ĝ_b = Σ_s g_s``. With
one position it is an outer product, so ``Σ_n ĝ_W²`` is one matrix product ``(g²)ᵀ a²`` and the GLM piece
``Σ_ij σ²_ij g²_i a²_j`` is one contraction, and its cross terms ``Σ_i g_ki g_li (σ² a²)_i`` another; with
shared positions the per-sample gradients are formed in
chunks (:mod:`..chunks`).
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.nn.grad import conv2d_weight

from ..chunks import sample_chunks
from .base import JacobianCovariancePiece, JacobianPiece, LayerRule, ToPositions, weighted_gram


def _rows(t: Tensor) -> Tensor:
    """``[B, ..., d]`` → ``[B, S, d]`` (every leading dimension after the batch is a position)."""
    return t.reshape(t.shape[0], -1, t.shape[-1])


def weight_gradients(a: Tensor, g: Tensor) -> Tensor:
    """``ĝ_W = Σ_s g_s a_sᵀ``: ``[K, B, out, in]`` from ``a`` ``[B, S, in]`` and ``g`` ``[K, B, S, out]``."""
    return (g.permute(1, 0, 3, 2) @ a[:, None]).transpose(0, 1)


def squared_weighted_sum(a: Tensor, g: Tensor, W: Tensor) -> Tensor:
    """``Σ_ij (Σ_s g_s a_sᵀ)²_ij W_ij`` → ``[K, B]`` for ``W`` ``[out, in]``, in memory-bounded chunks."""
    K, B, _, out = g.shape
    w = W.reshape(-1)
    return torch.cat([(weight_gradients(a[c], g[:, c]) ** 2).flatten(2) @ w
                      for c in sample_chunks(B, K * out * a.shape[-1])], 1)


def gradient_gram(a: Tensor, g: Tensor, W: Tensor) -> Tensor:
    """``Σ_ij W_ij ĝ_kij ĝ_lij`` ``[B, K, K]`` with ``ĝ = Σ_s g_s a_sᵀ``, for ``W`` ``[out, in]``, in memory-bounded
    chunks; with one position ``ĝ = g aᵀ`` and this is ``Σ_i g_ki g_li (W a²)_i``, formed without ``ĝ``."""
    K, B, S, out = g.shape
    if S == 1:
        return weighted_gram(g[:, :, 0], (a[:, 0] ** 2) @ W.T)
    w = W.reshape(-1)
    return torch.cat([weighted_gram(weight_gradients(a[c], g[:, c]).flatten(2), w)
                      for c in sample_chunks(B, K * out * a.shape[-1])])


def linear_squared(a: Tensor, gs: Tensor, ws: Sequence[float], W: Tensor, b: Tensor | None) -> None:
    """Add the weight ``[out, in]`` and bias ``[out]`` sums ``Σ_k w_k Σ_n ĝ²`` to ``W``, ``b`` (in place)."""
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
    for c in sample_chunks(a.shape[0], W.numel()):
        for g, w in zip(gs, ws):
            per = torch.einsum("bso,bsi->boi", g[c], a[c])
            W += w * (per ** 2).sum(0)
            if b is not None:
                b += w * (g[c].sum(1) ** 2).sum(0)


class LinearRule(LayerRule):
    """``y = x Wᵀ + b`` over any leading dimensions (``nn.Linear``): records ``x`` as ``[B, S, in]``.

    Subclass it and override :meth:`record` for any layer that is this linear map of some recorded input
    (everything else, the Kronecker factors included, then follows).
    """

    kronecker = True

    def record(self, module: nn.Module, args: tuple, output: Tensor) -> tuple[Tensor, ToPositions]:
        """The input ``x`` ``[B, *, in]`` as rows ``[B, S, in]`` (S the product of the middle dimensions; a 1-D
        input ``[B]`` as ``[B, 1, 1]``), and the same flattening for ``∂/∂output``."""
        x = args[0]
        return (_rows(x) if x.dim() > 1 else x[:, None, None]), _rows

    def per_sample_gradients(self, module: nn.Module, a: Tensor, g: Tensor) -> dict[str, Tensor]:
        """``ĝ_W = Σ_s g_s a_sᵀ`` ``[K, B, out, in]`` and ``ĝ_b = Σ_s g_s`` ``[K, B, out]`` from ``a`` ``[B, S, in]``
        and ``g`` ``[K, B, S, out]``."""
        return {"weight": weight_gradients(a, g), "bias": g.sum(2)}

    def add_squared_gradients(self, module: nn.Module, a: Tensor, gs: Tensor, ws: Sequence[float],
                              sums: dict[str, Tensor]) -> None:
        """``sums["weight"] += Σ_k w_k Σ_n ĝ_W²`` and ``sums["bias"] += Σ_k w_k Σ_n ĝ_b²`` (in place), from
        ``a`` ``[B, S, in]`` and ``gs`` ``[K, B, S, out]``; for S = 1 without forming ``ĝ_W``."""
        W = sums["weight"].view(gs.shape[-1], a.shape[-1]) if "weight" in sums else \
            a.new_zeros(gs.shape[-1], a.shape[-1])
        linear_squared(a, gs, ws, W, sums.get("bias"))

    def jacobian_piece(self, module: nn.Module, a: Tensor, g: Tensor, roles: Sequence[str]) -> JacobianPiece:
        """``{role: σ²} ↦ Σ_ij σ²_ij ĝ_W,ij² + Σ_i σ²_i ĝ_b,i²`` ``[K, B]`` over the roles in ``roles`` (for S = 1 one
        contraction of ``g²``, ``σ²_W`` and ``a²``)."""
        out_dim, in_dim = g.shape[-1], a.shape[-1]
        with_w, with_b = "weight" in roles, "bias" in roles
        single = a.shape[1] == 1  # ĝ_W an outer product: Σ_ij σ²_ij g²_i a²_j, one contraction
        g2 = g[:, :, 0] ** 2 if single else g.sum(2) ** 2  # [K, B, out]: the bias's ĝ²
        a2 = a[:, 0] ** 2 if single else a

        def piece(variances: dict[str, Tensor]) -> Tensor:
            out = g.new_zeros(g.shape[:2])
            if with_w:
                var_w = variances["weight"].reshape(out_dim, in_dim)
                out = out + (torch.einsum("kbo,oi,bi->kb", g2, var_w, a2) if single
                             else squared_weighted_sum(a, g, var_w))
            if with_b:
                out = out + g2 @ variances["bias"]
            return out
        return piece

    def jacobian_covariance_piece(self, module: nn.Module, a: Tensor, g: Tensor,
                                  roles: Sequence[str]) -> JacobianCovariancePiece:
        """``{role: σ²} ↦ Σ_p σ²_p ĝ_kp ĝ_lp`` ``[B, K, K]`` over the roles in ``roles`` (the weight's share by
        :func:`gradient_gram`, in memory-bounded chunks)."""
        gb = g.sum(2)  # [K, B, out]: the bias's ĝ

        def piece(variances: dict[str, Tensor]) -> Tensor:
            out = g.new_zeros(g.shape[1], g.shape[0], g.shape[0])
            if "weight" in roles:
                out = out + gradient_gram(a, g, variances["weight"].reshape(g.shape[-1], a.shape[-1]).to(g))
            if "bias" in roles:
                out = out + weighted_gram(gb, variances["bias"])
            return out
        return piece


class Conv2dRule(LinearRule):
    """``nn.Conv2d`` with zero padding and one group: a linear map of the unfolded patches ``[B, H'W', c·kh·kw]``.

    It records the input image ``[B, c, H, W]`` and unfolds it only where rows are needed (the Kronecker
    factors, the GLM pieces). For the diagonal with one backward vector (the MC and empirical Fishers) the
    per-sample gradients ``ĝ_W[n] = Σ_s g_ns a_nsᵀ`` are one convolution's weight gradient with the batch as its
    groups, which never forms the patches (the VIO example's MC diagonal fit: 2.5 s against 4.7 s with
    them, docs/benchmarks.md). With several vectors (the exact Fisher) one unfolding serves all of them and
    is the faster.
    """

    def accepts(self, module: nn.Module) -> bool:
        assert isinstance(module, nn.Conv2d)
        return module.groups == 1 and module.padding_mode == "zeros" and not isinstance(module.padding, str)

    def record(self, module: nn.Module, args: tuple, output: Tensor) -> tuple[Tensor, ToPositions]:
        x = args[0]
        if x.dim() == 3:
            raise ValueError(f"{type(module).__name__}: unbatched Conv2d input is not supported")
        return x, lambda g: g.flatten(2).transpose(1, 2)

    def rows(self, module: nn.Module, recorded: Tensor) -> Tensor:
        assert isinstance(module, nn.Conv2d) and not isinstance(module.padding, str)  # see accepts
        if recorded.dim() == 3:  # already rows (several calls, concatenated)
            return recorded
        return F.unfold(recorded, module.kernel_size, module.dilation, module.padding, module.stride).transpose(1, 2)

    def add_squared_gradients(self, module: nn.Module, a: Tensor, gs: Tensor, ws: Sequence[float],
                              sums: dict[str, Tensor]) -> None:
        assert isinstance(module, nn.Conv2d) and not isinstance(module.padding, str)  # see accepts
        K, B, S, out = gs.shape
        if a.dim() != 4 or K > 1:  # the rows of several calls, or several vectors that share one unfolding
            return super().add_squared_gradients(module, self.rows(module, a), gs, ws, sums)
        c, H, W = a.shape[1:]
        kh, kw = module.kernel_size
        Ho, Wo = conv_output_size(module, H, W)
        weight, bias = sums.get("weight"), sums.get("bias")
        for chunk in sample_chunks(B, module.weight.numel()):
            x, g = a[chunk], gs[0, chunk]  # [b, c, H, W], [b, S, out]
            b = x.shape[0]
            if weight is not None:  # per-sample weight gradients [b·out, c, kh, kw], the batch as the groups
                per = conv2d_weight(x.reshape(1, b * c, H, W), (b * out, c, kh, kw),
                                    g.transpose(1, 2).reshape(1, b * out, Ho, Wo), module.stride, module.padding,
                                    module.dilation, groups=b)
                weight += ws[0] * (per.view(b, *weight.shape) ** 2).sum(0)
            if bias is not None:
                bias += ws[0] * (g.sum(1) ** 2).sum(0)
        return None


def conv_output_size(module: nn.Conv2d, H: int, W: int) -> tuple[int, int]:
    """``(H', W')`` of ``module``'s output for an ``H × W`` input: ``⌊(H + 2p − d(k − 1) − 1) / s⌋ + 1`` per axis."""
    assert not isinstance(module.padding, str)
    return tuple((n + 2 * p - d * (k - 1) - 1) // s + 1  # type: ignore[return-value]
                 for n, p, d, k, s in zip((H, W), module.padding, module.dilation, module.kernel_size, module.stride))
