"""``nn.MultiheadAttention`` forward built from plain linear ops, so its projections get closed-form curvature.

PyTorch's attention calls ``F.linear`` on its packed ``in_proj_weight`` ``[3E, E]`` and ``out_proj.weight``
``[E, E]`` internally, out of reach of module hooks. For *self*-attention (query, key and value the same tensor,
the common case in sequence regressors) the in-projection is one linear map ``[q, k, v] = x W_inᵀ + b_in`` shared
over the T positions, and the out-projection another; this forward records both through
:meth:`~laplace_toolkit.curvature.taps.TapSet.linear`, so the diagonal, KFAC (expand convention over positions)
and the linearised predictive treat them like any ``nn.Linear``. It computes the same function as PyTorch's
(eval mode: no dropout). Cross-attention, ``bias_k`` / ``bias_v``, ``add_zero_attn`` and separate ``kdim`` /
``vdim`` keep PyTorch's forward (their parameters go through the ``torch.func`` fallback). Used only while
curvature or a linearised prediction is computed.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable

import torch
from torch import Tensor, nn

if TYPE_CHECKING:
    from .taps import Tap, TapSet


def unrollable_attention(m: nn.Module) -> bool:
    """Attention layers whose forward :func:`attention_forward` reproduces."""
    return (type(m) is nn.MultiheadAttention and "forward" not in m.__dict__ and m._qkv_same_embed_dim
            and m.bias_k is None and m.bias_v is None and not m.add_zero_attn and m.in_proj_weight is not None)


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


def attention_forward(m: nn.MultiheadAttention, taps: "TapSet", tap_in: "Tap | None",
                      tap_out: "Tap | None", fallback: Callable) -> Callable:
    """A forward with the signature of ``m.forward`` that records the in- and out-projections."""

    def forward(query: Tensor, key: Tensor, value: Tensor, key_padding_mask: Tensor | None = None,
                need_weights: bool = True, attn_mask: Tensor | None = None, average_attn_weights: bool = True,
                is_causal: bool = False):
        if not (query is key and key is value) or query.dim() != 3:
            for tap in (tap_in, tap_out):
                if tap is not None and taps.recording:
                    tap.bypassed = True  # cross-attention: PyTorch's forward, the torch.func fallback
            return fallback(query, key, value, key_padding_mask=key_padding_mask, need_weights=need_weights,
                            attn_mask=attn_mask, average_attn_weights=average_attn_weights, is_causal=is_causal)
        x = query if m.batch_first else query.transpose(0, 1)  # [B, T, E]
        B, T, E = x.shape
        H = m.num_heads
        d = E // H
        qkv = taps.linear(tap_in, x, m.in_proj_weight, m.in_proj_bias)  # [B, T, 3E]
        q, k, v = (t.reshape(B, T, H, d).transpose(1, 2) for t in qkv.chunk(3, -1))  # [B, H, T, d]
        if is_causal and attn_mask is None:
            attn_mask = torch.ones(T, T, dtype=torch.bool, device=x.device).triu(1)
        mask = _merged_mask(attn_mask, key_padding_mask, B, H, T, T, q.dtype)
        scores = q @ k.transpose(-2, -1) / math.sqrt(d)
        if mask is not None:
            scores = scores + mask
        weights = torch.softmax(scores, -1)  # [B, H, T, T]
        ctx = (weights @ v).transpose(1, 2).reshape(B, T, E)
        out = taps.linear(tap_out, ctx, m.out_proj.weight, m.out_proj.bias)
        out = out if m.batch_first else out.transpose(0, 1)
        if not need_weights:
            return out, None
        return out, weights.mean(1) if average_attn_weights else weights

    return forward

