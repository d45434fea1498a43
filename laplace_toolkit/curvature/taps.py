"""Taps: record what a parameterised op saw in the forward pass and the gradient of its output.

Every fast curvature kernel needs the same two things per sample: the op's input (an activation, an
unfolded image patch, a normalised input, an index) and the gradient of the model's output vector
``vᵀ f`` with respect to the op's output. A tap stores both, as ``[B, S, ·]`` tensors where ``S`` counts
the positions that share the weight (time steps, image locations, repeated calls).

Gradients are caught with tensor hooks, which see the gradient of the value *before* any later in-place
change (``ReLU(inplace=True)`` after a BatchNorm is fine).
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Callable, Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..batches import Inputs, call
from .attention import attention_forward, unrollable_attention
from .recurrent import RECURRENT_TYPES, recurrent_forward

NORM_TYPES = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.LayerNorm)


class Tap:
    """One parameterised op. ``kind``: "linear" (also unfolded Conv2d), "norm" or "embedding".

    ``names`` maps the op's roles ("weight", "bias") to full parameter names; ``kfac`` tells whether the
    op may take Kronecker factors (linear maps: ``nn.Linear``, ``nn.Conv2d``, the weights of unrolled
    ``nn.LSTM`` / ``nn.GRU`` and the projections of ``nn.MultiheadAttention``).
    """

    def __init__(self, kind: str, names: dict[str, str], label: str, kfac: bool = False,
                 num_embeddings: int = 0, padding_idx: int | None = None):
        self.kind, self.names, self.label, self.kfac = kind, names, label, kfac
        self.num_embeddings, self.padding_idx = num_embeddings, padding_idx
        self.inputs: list[Tensor] = []       # one [B, S_call, in] per call
        self.outputs: list[Tensor] = []      # the raw outputs, for anchoring the backward pass
        self.versions: list[int] = []
        self.transforms: list[Callable[[Tensor], Tensor]] = []
        self.muted = False  # set while a batched backward fills ``batched`` directly
        self.batched: dict[int, Tensor] | None = None  # call index -> [K, B, S, out]
        self.grads: list[dict[int, Tensor]] = []  # per backward vector: call index -> [B, S_call, out]
        self.anchor: Tensor | None = None    # a parameter upstream of the output (in-place fallback)
        self.bypassed = False  # the op ran through a forward no tap sees (its parameters need the fallback)

    def clear(self) -> None:
        self.inputs, self.outputs, self.versions, self.grads = [], [], [], []
        self.transforms = []
        self.batched = None
        self.bypassed = False

    def record(self, a: Tensor, out: Tensor, to_bso: Callable[[Tensor], Tensor]) -> None:
        """Store the input ``a`` ([B, S, in]) and hook ``out``; ``to_bso`` maps its gradient to [B, S, out]."""
        i = len(self.inputs)
        self.inputs.append(a.detach())
        self.outputs.append(out)
        self.versions.append(out._version)
        self.transforms.append(to_bso)

        def hook(g: Tensor) -> None:
            if self.grads and not self.muted:
                self.grads[-1][i] = to_bso(g.detach())

        out.register_hook(hook)

    def input(self) -> Tensor:
        """All calls' inputs, ``[B, S, in]``."""
        return self.inputs[0] if len(self.inputs) == 1 else torch.cat(self.inputs, 1)

    def output_grads(self) -> Tensor:
        """Output gradients ``[K, B, S, out]`` of the K backward vectors (zero where nothing flowed)."""
        if self.batched is not None:
            parts = [self.batched.get(i) for i in range(len(self.inputs))]
            K = next(p.shape[0] for p in parts if p is not None)
        else:
            K = len(self.grads)
            parts = []
            for i in range(len(self.inputs)):
                got = [per_call.get(i) for per_call in self.grads]
                if K == 1:  # one vector (the MC and empirical Fishers): a view, no copy
                    parts.append(None if got[0] is None else got[0][None])
                    continue
                parts.append(None if all(g is None for g in got) else torch.stack(
                    [g if g is not None else torch.zeros_like(next(x for x in got if x is not None))
                     for g in got]))
        width = next((p.shape[-1] for p in parts if p is not None), 1)
        full = [p if p is not None else a.new_zeros(K, a.shape[0], a.shape[1], width)
                for p, a in zip(parts, self.inputs)]
        return full[0] if len(full) == 1 else torch.cat(full, 2)


class TapSet:
    """The taps of one model; ``attach`` installs them, ``recording`` switches them on."""

    def __init__(self) -> None:
        self.taps: list[Tap] = []
        self.recording = False
        self.covered: set[str] = set()

    def clear(self) -> None:
        for t in self.taps:
            t.clear()

    def forward(self, model: nn.Module, inputs: Inputs) -> Tensor:
        """Run ``model`` on ``inputs`` with every tap recording (cleared first); the output must be one tensor."""
        self.clear()
        self.recording = True
        try:
            output = call(model, inputs)
        finally:
            self.recording = False
        if not isinstance(output, Tensor):
            raise TypeError(f"the model must return one tensor, got {type(output).__name__}")
        return output

    def bypassed_names(self) -> list[str]:
        """Parameters of taps whose op ran through a forward no tap sees, in this forward pass."""
        return [n for t in self.taps if t.bypassed for n in t.names.values()]

    def new_vector(self) -> None:
        for t in self.taps:
            t.grads.append({})

    def backward(self, output: Tensor, vectors: Tensor) -> None:
        """Fill every tap's ``grads`` with the output gradients of ``vᵀ f`` for each ``v`` in ``vectors``.

        ``vectors``: ``[K, *output.shape]``. When no hooked output was changed in place, all K backward
        passes run at once (``is_grads_batched``); otherwise one pass per vector, caught by the hooks.
        """
        K = vectors.shape[0]
        calls = [(t, i, o) for t in self.taps for i, o in enumerate(t.outputs)]
        if not calls:
            return
        if K > 1 and all(o._version == t.versions[i] for t, i, o in calls):
            for t in self.taps:
                t.muted = True
            try:
                grads = torch.autograd.grad(output, [o for _, _, o in calls], vectors, retain_graph=True,
                                            allow_unused=True, is_grads_batched=True)
            except RuntimeError:
                grads = None  # an op without a batching rule for its backward: one pass per vector
            finally:
                for t in self.taps:
                    t.muted = False
            if grads is not None:
                batched: dict[int, dict[int, Tensor]] = {id(t): {} for t in self.taps}
                for (t, i, _), g in zip(calls, grads):
                    if g is not None:
                        batched[id(t)][i] = t.transforms[i](g.flatten(0, 1)).unflatten(0, (K, -1))
                for t in self.taps:
                    t.batched = batched[id(t)]
                return
        candidates = [o if o._version == t.versions[i] else t.anchor for t, i, o in calls]
        anchors = [a for a in candidates if a is not None]
        for k in range(K):
            self.new_vector()
            torch.autograd.grad(output, anchors, vectors[k], retain_graph=True, allow_unused=True)

    def linear(self, tap: Tap | None, x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        """``F.linear`` that records into ``tap`` when recording (used inside recurrent layers)."""
        out = F.linear(x, weight, bias)
        if tap is not None and self.recording:
            tap.record(x.reshape(x.shape[0], -1, x.shape[-1]), out,
                       lambda g: g.reshape(g.shape[0], -1, g.shape[-1]))
        return out


def _unrollable(m: nn.Module) -> bool:
    """Recurrent layers whose forward can be swapped for the unrolled one of ``recurrent.py``."""
    return (type(m) in RECURRENT_TYPES and "forward" not in m.__dict__
            and getattr(m, "proj_size", 0) == 0)


def _padding_ok(m: nn.Conv2d) -> bool:
    return m.groups == 1 and m.padding_mode == "zeros" and not isinstance(m.padding, str)


def _conv_record(m: nn.Conv2d) -> Callable[[Tap, Tensor, Tensor], None]:
    def rec(tap: Tap, x: Tensor, out: Tensor) -> None:
        if x.dim() == 3:
            raise ValueError(f"{tap.label}: unbatched Conv2d input is not supported")
        padding = m.padding if not isinstance(m.padding, str) else 0  # a string padding is refused by _padding_ok
        a = F.unfold(x, m.kernel_size, m.dilation, padding, m.stride).transpose(1, 2)
        tap.record(a, out, lambda g: g.flatten(2).transpose(1, 2))
    return rec


def _norm_input(m: nn.Module, x: Tensor) -> tuple[Tensor, Callable[[Tensor], Tensor]]:
    """Normalised input ``x̂`` as [B, S, C] and the map of an output gradient to the same layout."""
    if isinstance(m, nn.LayerNorm):
        k = len(m.normalized_shape)
        xhat = F.layer_norm(x, m.normalized_shape, eps=m.eps)
        flat = lambda t: t.reshape(t.shape[0], -1, *t.shape[t.dim() - k:]).flatten(2)  # noqa: E731
        return flat(xhat), flat
    shape = [1, -1] + [1] * (x.dim() - 2)
    assert isinstance(m, nn.modules.batchnorm._BatchNorm)
    if m.track_running_stats and not m.training and m.running_mean is not None and m.running_var is not None:
        mean, var = m.running_mean.view(shape), m.running_var.view(shape)
    else:  # batch statistics: samples interact; the diagonal treats the statistics as constants
        dims = [0] + list(range(2, x.dim()))
        mean, var = x.mean(dims, keepdim=True), x.var(dims, unbiased=False, keepdim=True)
    xhat = (x - mean) / torch.sqrt(var + m.eps)
    chan_last = lambda t: t.reshape(t.shape[0], t.shape[1], -1).transpose(1, 2)  # noqa: E731
    return chan_last(xhat), chan_last


def _make_module_tap(name: str, m: nn.Module, selected: set[str]) -> tuple[Tap, Callable] | None:
    """A tap and its forward hook for a module with a fast kernel, or None."""
    pname = lambda p: f"{name}.{p}" if name else p  # noqa: E731
    names = {r: pname(r) for r, p in m.named_parameters(recurse=False) if pname(r) in selected}
    if not names:
        return None
    t = type(m)
    if t is nn.Linear:
        tap = Tap("linear", names, name, kfac=True)

        def hook(mod, args, out):
            x = args[0]
            tap.record(x.reshape(x.shape[0], -1, x.shape[-1]) if x.dim() > 1 else x[:, None, None],
                       out, lambda g: g.reshape(g.shape[0], -1, g.shape[-1]))
    elif isinstance(m, nn.Conv2d) and t is nn.Conv2d and _padding_ok(m):
        tap = Tap("linear", names, name, kfac=True)
        rec = _conv_record(m)

        def hook(mod, args, out):
            rec(tap, args[0], out)
    elif t in NORM_TYPES and getattr(m, "elementwise_affine", getattr(m, "affine", True)):
        tap = Tap("norm", names, name)

        def hook(mod, args, out):
            xhat, to_bsc = _norm_input(mod, args[0])
            tap.record(xhat, out, to_bsc)
    elif t is nn.Embedding and m.max_norm is None:
        tap = Tap("embedding", names, name, num_embeddings=m.num_embeddings,
                  padding_idx=m.padding_idx)

        def hook(mod, args, out):
            idx = args[0]
            tap.record(idx.reshape(idx.shape[0], -1), out,
                       lambda g: g.reshape(g.shape[0], -1, g.shape[-1]))
    else:
        return None
    anchor = m.weight if "weight" in names else m.bias
    tap.anchor = anchor if isinstance(anchor, Tensor) else None
    return tap, hook


def _projection_tap(label: str, mod: nn.Module, stem: str, prefix: str, selected: set[str],
                    taps: TapSet) -> Tap | None:
    """A Kronecker-capable linear tap for ``mod``'s ``{stem}weight`` / ``{stem}bias`` if any is selected."""
    names = {role: prefix + stem + role for role in ("weight", "bias")
             if getattr(mod, stem + role, None) is not None and prefix + stem + role in selected}
    if not names:
        return None
    tap = Tap("linear", names, label, kfac="weight" in names)
    tap.anchor = getattr(mod, stem + ("weight" if "weight" in names else "bias"))
    taps.taps.append(tap)
    taps.covered.update(names.values())
    return tap


@contextmanager
def attach(model: nn.Module, selected: set[str]) -> Iterator[TapSet]:
    """Install taps on every module of ``model`` that has a fast kernel; remove them on exit.

    Recurrent layers (``nn.LSTM``, ``nn.GRU``) get an equivalent unrolled forward for the duration, so
    that their weights are seen as ordinary linear ops. The model's parameters are never touched.
    """
    taps = TapSet()
    handles, overridden = [], []
    try:
        for name, m in model.named_modules():
            made = _make_module_tap(name, m, selected)
            if made is not None:
                tap, hook = made

                def guarded(mod, args, out, _hook=hook):
                    if taps.recording:
                        _hook(mod, args, out)

                handles.append(m.register_forward_hook(guarded))
                taps.taps.append(tap)
                taps.covered.update(tap.names.values())
            elif _unrollable(m):
                inner = {}
                for pn, p in m.named_parameters(recurse=False):
                    full = f"{name}.{pn}" if name else pn
                    if full in selected and pn.startswith("weight_"):
                        role_b = pn.replace("weight_", "bias_")
                        names = {"weight": full}
                        bfull = f"{name}.{role_b}" if name else role_b
                        if bfull in selected:
                            names["bias"] = bfull
                        tap = Tap("linear", names, f"{name}.{pn}", kfac=True)
                        tap.anchor = p
                        inner[pn] = tap
                        taps.taps.append(tap)
                        taps.covered.update(names.values())
                m.forward = recurrent_forward(m, taps, inner)  # instance attribute, removed below
                overridden.append(m)
            elif unrollable_attention(m):
                prefix = f"{name}." if name else ""
                tap_in = _projection_tap(f"{prefix}in_proj", m, "in_proj_", prefix, selected, taps)
                tap_out = _projection_tap(f"{prefix}out_proj", m.out_proj, "", f"{prefix}out_proj.", selected, taps)
                if tap_in is not None or tap_out is not None:
                    m.forward = attention_forward(m, taps, tap_in, tap_out, nn.MultiheadAttention.forward.__get__(m))
                    overridden.append(m)
        yield taps
    finally:
        for h in handles:
            h.remove()
        for m in overridden:
            del m.forward
        taps.recording = False
        taps.clear()
