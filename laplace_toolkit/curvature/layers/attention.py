"""``nn.MultiheadAttention`` forward built from plain linear ops, so its projections get closed-form curvature.

PyTorch's attention calls ``F.linear`` on its packed ``in_proj_weight`` ``[3E, E]`` and ``out_proj.weight``
``[E, E]`` internally, out of reach of module hooks. For *self*-attention (query, key and value the same tensor,
the common case in sequence regressors) the in-projection is one linear map ``[q, k, v] = x W_inᵀ + b_in`` shared
over the T positions, and the out-projection another; this forward records both through
the tapped ``linear`` op, so the diagonal, KFAC (expand convention over positions)
and the linearised predictive treat them like any ``nn.Linear``. It computes the same function as PyTorch's
(eval mode: no dropout). Cross-attention, ``bias_k`` / ``bias_v``, ``add_zero_attn`` and separate ``kdim`` /
``vdim`` keep PyTorch's forward (their parameters go through the ``torch.func`` fallback). Used only while
curvature or a linearised prediction is computed.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import Tensor, nn

from .base import LinearOp, UnrolledRule


def _merged_mask(attn_mask: Tensor | None, key_padding_mask: Tensor | None, B: int, H: int, T: int, S: int,
                 dtype: torch.dtype) -> Tensor | None:
    """One additive float mask ``[B, H, T, S]`` (or None) from PyTorch's boolean / float masks."""
    def additive(mask: Tensor) -> Tensor:
        if mask.dtype == torch.bool:
            return torch.zeros(mask.shape, dtype=dtype, device=mask.device).masked_fill(mask, float("-inf"))
        return mask.to(dtype)

    out = None
    if attn_mask is not None:
        a = additive(attn_mask)
        out = a.view(1, 1, T, S) if a.dim() == 2 else a.view(B, H, T, S)
    if key_padding_mask is not None:
        k = additive(key_padding_mask).view(B, 1, 1, S)
        out = k if out is None else out + k
    return out


def attention_forward(m: nn.MultiheadAttention, linear: LinearOp, bypass: Callable[[], None]) -> Callable:
    """A forward with the signature of ``m.forward`` whose projections go through ``linear`` (keys
    ``"in_proj"``, ``"out_proj"``); cross-attention calls ``bypass()`` and PyTorch's forward."""
    fallback = nn.MultiheadAttention.forward.__get__(m)

    def forward(query: Tensor, key: Tensor, value: Tensor, key_padding_mask: Tensor | None = None,
                need_weights: bool = True, attn_mask: Tensor | None = None, average_attn_weights: bool = True,
                is_causal: bool = False):
        if not (query is key and key is value) or query.dim() != 3:
            bypass()  # cross-attention: PyTorch's forward, the torch.func fallback
            return fallback(query, key, value, key_padding_mask=key_padding_mask, need_weights=need_weights,
                            attn_mask=attn_mask, average_attn_weights=average_attn_weights, is_causal=is_causal)
        x = query if m.batch_first else query.transpose(0, 1)  # [B, T, E]
        B, T, E = x.shape
        H = m.num_heads
        d = E // H
        qkv = linear("in_proj", x, m.in_proj_weight, m.in_proj_bias)  # [B, T, 3E]
        q, k, v = (t.reshape(B, T, H, d).transpose(1, 2) for t in qkv.chunk(3, -1))  # [B, H, T, d]
        if is_causal and attn_mask is None:
            attn_mask = torch.ones(T, T, dtype=torch.bool, device=x.device).triu(1)
        mask = _merged_mask(attn_mask, key_padding_mask, B, H, T, T, q.dtype)
        scores = q @ k.transpose(-2, -1) / math.sqrt(d)
        if mask is not None:
            scores = scores + mask
        weights = torch.softmax(scores, -1)  # [B, H, T, T]
        ctx = (weights @ v).transpose(1, 2).reshape(B, T, E)
        out = linear("out_proj", ctx, m.out_proj.weight, m.out_proj.bias)
        out = out if m.batch_first else out.transpose(0, 1)
        if not need_weights:
            return out, None
        return out, weights.mean(1) if average_attn_weights else weights

    return forward



class AttentionRule(UnrolledRule):
    """``nn.MultiheadAttention`` with one embedding size for query, key and value and no ``bias_k`` / ``bias_v``
    / ``add_zero_attn``: the packed in-projection and the out-projection are linear maps over the positions."""

    def accepts(self, module: nn.Module) -> bool:
        m = module
        assert isinstance(m, nn.MultiheadAttention)
        return ("forward" not in m.__dict__ and m._qkv_same_embed_dim and m.bias_k is None and m.bias_v is None
                and not m.add_zero_attn and m.in_proj_weight is not None)

    def linear_maps(self, module: nn.Module) -> dict[str, tuple[str, str | None]]:
        return {"in_proj": ("in_proj_weight", "in_proj_bias"), "out_proj": ("out_proj.weight", "out_proj.bias")}

    def unrolled_forward(self, module: nn.Module, linear: LinearOp, bypass: Callable[[], None]) -> Callable:
        assert isinstance(module, nn.MultiheadAttention)
        return attention_forward(module, linear, bypass)
