"""Affine normalisation layers (``nn.BatchNorm1d/2d/3d``, ``nn.LayerNorm``): ``y = x̂ ⊙ γ + β`` elementwise.

The rule records the normalised input ``x̂`` ``[B, S, C]``; the per-sample gradients are ``ĝ_γ = Σ_s g_s ⊙ x̂_s``
and ``ĝ_β = Σ_s g_s`` ``[C]``. A BatchNorm in training mode normalises with the batch statistics, which couple
the samples; the diagonal treats those statistics as constants.
"""

from __future__ import annotations

from typing import Sequence

import torch.nn.functional as F
from torch import Tensor, nn

from .base import JacobianPiece, LayerRule, ToPositions


def normalised_input(m: nn.Module, x: Tensor) -> tuple[Tensor, ToPositions]:
    """Normalised input ``x̂`` as ``[B, S, C]`` and the map of an output gradient to the same layout."""
    if isinstance(m, nn.LayerNorm):
        k = len(m.normalized_shape)
        xhat = F.layer_norm(x, m.normalized_shape, eps=m.eps)

        def flat(t: Tensor) -> Tensor:
            return t.reshape(t.shape[0], -1, *t.shape[t.dim() - k:]).flatten(2)
        return flat(xhat), flat
    shape = [1, -1] + [1] * (x.dim() - 2)
    assert isinstance(m, nn.modules.batchnorm._BatchNorm)
    if m.track_running_stats and not m.training and m.running_mean is not None and m.running_var is not None:
        mean, var = m.running_mean.view(shape), m.running_var.view(shape)
    else:  # batch statistics: samples interact; the diagonal treats the statistics as constants
        dims = [0] + list(range(2, x.dim()))
        mean, var = x.mean(dims, keepdim=True), x.var(dims, unbiased=False, keepdim=True)
    xhat = (x - mean) / (var + m.eps).sqrt()

    def channel_last(t: Tensor) -> Tensor:
        return t.reshape(t.shape[0], t.shape[1], -1).transpose(1, 2)
    return channel_last(xhat), channel_last


class NormRule(LayerRule):
    """Scale ``γ`` (role ``"weight"``) and shift ``β`` (``"bias"``) of an affine normalisation layer."""

    def accepts(self, module: nn.Module) -> bool:
        return bool(getattr(module, "elementwise_affine", getattr(module, "affine", True)))

    def record(self, module: nn.Module, args: tuple, output: Tensor) -> tuple[Tensor, ToPositions]:
        return normalised_input(module, args[0])

    def per_sample_gradients(self, module: nn.Module, a: Tensor, g: Tensor) -> dict[str, Tensor]:
        return {"weight": (g * a).sum(2), "bias": g.sum(2)}

    def add_squared_gradients(self, module: nn.Module, a: Tensor, gs: Tensor, ws: Sequence[float],
                              sums: dict[str, Tensor]) -> None:
        for g, w in zip(gs, ws):
            if "weight" in sums:
                sums["weight"] += (w * ((g * a).sum(1) ** 2).sum(0)).reshape(sums["weight"].shape)
            if "bias" in sums:
                sums["bias"] += (w * (g.sum(1) ** 2).sum(0)).reshape(sums["bias"].shape)

    def jacobian_piece(self, module: nn.Module, a: Tensor, g: Tensor, roles: Sequence[str]) -> JacobianPiece:
        squares = {r: t ** 2 for r, t in self.per_sample_gradients(module, a, g).items() if r in roles}

        def piece(variances: dict[str, Tensor]) -> Tensor:
            out = g.new_zeros(g.shape[:2])
            for r, sq in squares.items():
                out = out + sq @ variances[r].reshape(-1)
            return out
        return piece
