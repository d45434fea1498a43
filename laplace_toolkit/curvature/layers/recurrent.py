"""Unrolled ``nn.LSTM`` / ``nn.GRU`` forward built from plain linear ops.

PyTorch's fused recurrent kernels hide the per-time-step gate gradients that per-sample curvature
needs, and ``torch.func.vmap`` has no batching rule for them. This forward computes the same function
(PyTorch's gate equations and ordering: LSTM ``i, f, g, o``; GRU ``r, z, n``) with one linear op per
weight, so every weight's per-sample gradient is a sum over time steps of outer products, and the
layer is ``vmap``-friendly. Used only while curvature is being estimated.
"""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import Tensor, nn

from .base import LinearOp, UnrolledRule


def _cell_lstm(gates: Tensor, state: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
    i, f, g, o = gates.chunk(4, -1)
    c = torch.sigmoid(f) * state[1] + torch.sigmoid(i) * torch.tanh(g)
    return torch.sigmoid(o) * torch.tanh(c), c


def recurrent_forward(m: nn.LSTM | nn.GRU, linear: LinearOp) -> Callable:
    """A forward with the signature of ``m.forward`` whose linear ops go through ``linear`` (key: the weight's
    name, ``"weight_ih_l0"``)."""
    is_lstm = isinstance(m, nn.LSTM)
    dirs = 2 if m.bidirectional else 1

    def forward(input: Tensor, hx: Any = None) -> Any:
        if not isinstance(input, Tensor):
            raise NotImplementedError(
                f"curvature of {type(m).__name__} with a {type(input).__name__} input (e.g. a "
                "PackedSequence) is not supported; pad the sequences instead"
            )
        unbatched = input.dim() == 2
        x = input.unsqueeze(0 if m.batch_first else 1) if unbatched else input
        if not m.batch_first:
            x = x.transpose(0, 1)  # [B, T, in]
        B, T = x.shape[0], x.shape[1]
        if hx is None:
            z = x.new_zeros(m.num_layers * dirs, B, m.hidden_size)
            hx = (z, z) if is_lstm else z
        elif unbatched:
            hx = tuple(h.unsqueeze(1) for h in hx) if is_lstm else hx.unsqueeze(1)
        h_n, c_n = [], []
        layer_in = x
        for layer in range(m.num_layers):
            outs = []
            for d in range(dirs):
                sfx = f"_l{layer}" + ("_reverse" if d else "")
                k = layer * dirs + d
                w_ih, w_hh = getattr(m, "weight_ih" + sfx), getattr(m, "weight_hh" + sfx)
                b_ih = getattr(m, "bias_ih" + sfx) if m.bias else None
                b_hh = getattr(m, "bias_hh" + sfx) if m.bias else None
                seq = layer_in.flip(1) if d else layer_in
                gi = linear("weight_ih" + sfx, seq, w_ih, b_ih)  # [B, T, G·H]
                h: Tensor = hx[0][k] if is_lstm else hx[k]
                c: Tensor = hx[1][k] if is_lstm else h
                hs = []
                for t in range(T):
                    gh = linear("weight_hh" + sfx, h, w_hh, b_hh)
                    if is_lstm:
                        h, c = _cell_lstm(gi[:, t] + gh, (h, c))
                    else:
                        ri, zi, ni = gi[:, t].chunk(3, -1)
                        rh, zh, nh = gh.chunk(3, -1)
                        r, zg = torch.sigmoid(ri + rh), torch.sigmoid(zi + zh)
                        n = torch.tanh(ni + r * nh)
                        h = (1 - zg) * n + zg * h
                    hs.append(h)
                out = torch.stack(hs, 1)
                outs.append(out.flip(1) if d else out)
                h_n.append(h)
                if is_lstm:
                    c_n.append(c)
            layer_in = outs[0] if dirs == 1 else torch.cat(outs, -1)
        out = layer_in if m.batch_first else layer_in.transpose(0, 1)
        hn = torch.stack(h_n, 0)
        if unbatched:
            out = out.squeeze(0 if m.batch_first else 1)
            hn = hn.squeeze(1)
        if is_lstm:
            cn = torch.stack(c_n, 0)
            return out, (hn, cn.squeeze(1) if unbatched else cn)
        return out, hn

    return forward


class RecurrentRule(UnrolledRule):
    """``nn.LSTM`` / ``nn.GRU`` (no ``proj_size``): every ``weight_ih_l*`` / ``weight_hh_l*`` with its bias is a
    linear map, recorded once per time step; the unrolled forward replaces PyTorch's fused one even when
    none of the layer's parameters is Bayesian, since ``torch.func`` cannot batch the fused kernel."""

    replace_unselected = True

    def accepts(self, module: nn.Module) -> bool:
        return "forward" not in module.__dict__ and getattr(module, "proj_size", 0) == 0

    def linear_maps(self, module: nn.Module) -> dict[str, tuple[str, str | None]]:
        return {n: (n, n.replace("weight_", "bias_") if getattr(module, "bias", False) else None)
                for n, _ in module.named_parameters(recurse=False) if n.startswith("weight_")}

    def unrolled_forward(self, module: nn.Module, linear: LinearOp, bypass: Callable[[], None]) -> Callable:
        assert isinstance(module, (nn.LSTM, nn.GRU))
        return recurrent_forward(module, linear)
