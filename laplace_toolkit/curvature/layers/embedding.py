"""``nn.Embedding`` (without ``max_norm``): ``y_s = E[i_s]``, a row lookup at every position s.

The rule records the indices ``i`` ``[B, S]``; a sample's gradient of row r is the sum of ``g_s`` over its
positions with ``i_s = r``, so only the (sample, row) pairs that occur are ever formed. The padding row gets
no gradient.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from .base import JacobianCovariancePiece, JacobianPiece, LayerRule, ToPositions, weighted_gram


def _row_sums(module: nn.Embedding, idx: Tensor, g: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The (sample, row) pairs present: their rows ``[U]``, samples ``[U]`` and summed gradients ``[K, U, D]``."""
    B, S = idx.shape
    V = module.num_embeddings
    keys = (torch.arange(B, device=idx.device)[:, None] * V + idx).reshape(-1)
    uniq, inv = torch.unique(keys, return_inverse=True)
    K, D = g.shape[0], g.shape[-1]
    summed = g.new_zeros(K, uniq.numel(), D).index_add_(1, inv, g.reshape(K, B * S, D))
    return uniq % V, uniq // V, summed


class EmbeddingRule(LayerRule):
    """The table ``E`` ``[V, D]`` (role ``"weight"``) of an ``nn.Embedding``."""

    roles = ("weight",)

    def accepts(self, module: nn.Module) -> bool:
        return getattr(module, "max_norm", None) is None

    def record(self, module: nn.Module, args: tuple, output: Tensor) -> tuple[Tensor, ToPositions]:
        idx = args[0]
        return idx.reshape(idx.shape[0], -1), lambda g: g.reshape(g.shape[0], -1, g.shape[-1])

    def _padding_zeroed(self, module: nn.Module, rows: Tensor, values: Tensor) -> Tensor:
        pad = getattr(module, "padding_idx", None)
        return values if pad is None else values * (rows != pad).to(values)[..., None]

    def per_sample_gradients(self, module: nn.Module, a: Tensor, g: Tensor) -> dict[str, Tensor]:
        assert isinstance(module, nn.Embedding)
        rows, samples, summed = _row_sums(module, a, g)
        out = g.new_zeros(g.shape[0], a.shape[0], module.num_embeddings, g.shape[-1])
        out[:, samples, rows] = self._padding_zeroed(module, rows, summed)
        return {"weight": out}

    def add_squared_gradients(self, module: nn.Module, a: Tensor, gs: Tensor, ws: Sequence[float],
                              sums: dict[str, Tensor]) -> None:
        assert isinstance(module, nn.Embedding)
        rows, _, summed = _row_sums(module, a, gs)
        acc = sums["weight"].view(module.num_embeddings, -1)
        for s, w in zip(summed, ws):
            acc.index_add_(0, rows, w * self._padding_zeroed(module, rows, s) ** 2)

    def jacobian_piece(self, module: nn.Module, a: Tensor, g: Tensor, roles: Sequence[str]) -> JacobianPiece:
        assert isinstance(module, nn.Embedding)
        rows, samples, summed = _row_sums(module, a, g)
        sq = self._padding_zeroed(module, rows, summed) ** 2  # [K, U, D]
        K, B = g.shape[:2]

        def piece(variances: dict[str, Tensor]) -> Tensor:
            per_pair = (sq * variances["weight"].reshape(module.num_embeddings, -1)[rows]).sum(-1)  # [K, U]
            return g.new_zeros(K, B).index_add_(1, samples, per_pair)
        return piece

    def jacobian_covariance_piece(self, module: nn.Module, a: Tensor, g: Tensor,
                                  roles: Sequence[str]) -> JacobianCovariancePiece:
        assert isinstance(module, nn.Embedding)
        rows, samples, summed = _row_sums(module, a, g)
        rows_grad = self._padding_zeroed(module, rows, summed)  # [K, U, D]
        K, B = g.shape[:2]

        def piece(variances: dict[str, Tensor]) -> Tensor:
            per_pair = weighted_gram(rows_grad, variances["weight"].reshape(module.num_embeddings, -1)[rows])
            return g.new_zeros(B, K, K).index_add_(0, samples, per_pair)  # [U, K, K] summed per sample
        return piece
