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
from .layers import LayerRule, LinearRule, UnrolledRule, rule_for

_LINEAR = LinearRule()  # the rule of the linear maps inside an unrolled layer


class Tap:
    """One parameterised op, covered by ``rule`` (a :class:`~.layers.LayerRule`) for ``module``.

    ``names`` maps the rule's roles ("weight", "bias") to full parameter names; ``kfac`` tells whether the
    op may take Kronecker factors (the rule is ``kronecker`` and the weight is among ``names``).
    """

    def __init__(self, names: dict[str, str], label: str, rule: LayerRule, module: nn.Module,
                 anchor: Tensor | None = None):
        self.names, self.label, self.rule, self.module = names, label, rule, module
        self.kfac = rule.kronecker and "weight" in names
        self.anchor = anchor                 # a parameter upstream of the output (in-place fallback)
        self.inputs: list[Tensor] = []       # one per call, as the rule recorded it (its rows: LayerRule.rows)
        self.positions: list[int] = []       # S_call of every call
        self._rows: Tensor | None = None     # input(), once formed
        self.outputs: list[Tensor] = []      # the raw outputs, for anchoring the backward pass
        self.versions: list[int] = []
        self.transforms: list[Callable[[Tensor], Tensor]] = []
        self.muted = False  # set while a batched backward fills ``batched`` directly
        self.batched: dict[int, Tensor] | None = None  # call index -> [K, B, S, out]
        self.grads: list[dict[int, Tensor]] = []  # per backward vector: call index -> [B, S_call, out]
        self.bypassed = False  # the op ran through a forward no tap sees (its parameters need the fallback)
        self.keep_graph = False  # record inputs and output gradients with their autograd graph (TapSet.keep_graph)

    def clear(self) -> None:
        """Forget every recorded forward call and gradient (before the next batch)."""
        self.inputs, self.positions, self.outputs, self.versions, self.grads = [], [], [], [], []
        self._rows = None
        self.transforms = []
        self.batched = None
        self.bypassed = False

    def record(self, a: Tensor, out: Tensor, to_bso: Callable[[Tensor], Tensor]) -> None:
        """Store the rule's record ``a`` of one call (``[B, S, in]``, or what the rule's
        :meth:`~.layers.LayerRule.rows` expands to it) and hook ``out``; ``to_bso`` maps its gradient to
        [B, S, out]."""
        i = len(self.inputs)
        self.inputs.append(a if self.keep_graph else a.detach())
        self._rows = None
        self.positions.append(to_bso(out.detach()).shape[1])
        self.outputs.append(out)
        self.versions.append(out._version)
        self.transforms.append(to_bso)

        def hook(g: Tensor) -> None:
            if self.grads and not self.muted:
                self.grads[-1][i] = to_bso(g if self.keep_graph else g.detach())

        out.register_hook(hook)

    def input(self) -> Tensor:
        """All calls' inputs as rows, ``[B, S, in]``."""
        if self._rows is None:  # formed once per forward, for however many consumers ask
            rows = [self.rule.rows(self.module, a) for a in self.inputs]
            self._rows = rows[0] if len(rows) == 1 else torch.cat(rows, 1)
        return self._rows

    def recorded(self) -> Tensor:
        """The record of the op's one call as the rule made it (a convolution's input image), or with several
        calls :meth:`input`: what a rule's ``add_squared_gradients`` receives."""
        return self.inputs[0] if len(self.inputs) == 1 else self.input()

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
        full = [p if p is not None else a.new_zeros(K, a.shape[0], S, width)
                for p, a, S in zip(parts, self.inputs, self.positions)]
        return full[0] if len(full) == 1 else torch.cat(full, 2)


class TapSet:
    """The taps of one model; ``attach`` installs them, ``recording`` switches them on. With ``keep_graph`` the
    taps keep the autograd graph of what they record and the backward passes build one (``create_graph``), so
    everything computed from them is differentiable in the model's inputs (the differentiable GLM predictive)."""

    def __init__(self, keep_graph: bool = False) -> None:
        self.taps: list[Tap] = []
        self.recording = False
        self.covered: set[str] = set()
        self.keep_graph = keep_graph

    def clear(self) -> None:
        """Clear every tap."""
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
        """Start a new backward vector: each tap gets an empty dict for its output gradients."""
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
                                            create_graph=self.keep_graph, allow_unused=True,
                                            is_grads_batched=True)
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
            torch.autograd.grad(output, anchors, vectors[k], retain_graph=True, create_graph=self.keep_graph,
                                allow_unused=True)

    def linear(self, inner: dict[str, Tap], key: str, x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        """``F.linear`` that records into ``inner[key]`` when recording (the linear maps of unrolled layers)."""
        out = F.linear(x, weight, bias)
        tap = inner.get(key)
        if tap is not None and self.recording:
            tap.record(x.reshape(x.shape[0], -1, x.shape[-1]), out,
                       lambda g: g.reshape(g.shape[0], -1, g.shape[-1]))
        return out

    def add(self, tap: Tap) -> Tap:
        """Register ``tap`` (and the parameters it covers); returns it."""
        tap.keep_graph = self.keep_graph
        self.taps.append(tap)
        self.covered.update(tap.names.values())
        return tap


def _selected(module: nn.Module, paths: dict[str, str | None], prefix: str, selected: set[str]) -> dict[str, str]:
    """``{role: full name}`` of the parameters at ``paths`` (relative to ``module``) that are Bayesian."""
    names = {}
    for role, path in paths.items():
        if path is None or prefix + path not in selected:
            continue
        # a Tensor, not only an nn.Parameter: under functional_call's reparametrisation (the predictives at
        # θ_MAP) the attribute is a plain tensor standing in for the parameter
        if isinstance(_attribute(module, path), Tensor):
            names[role] = prefix + path
    return names


def _attribute(module: nn.Module, path: str) -> object:
    """The attribute at the dotted ``path`` below ``module`` (None when absent)."""
    owner, _, attr = path.rpartition(".")
    return getattr(module.get_submodule(owner), attr, None)


def _anchor(model: nn.Module, names: dict[str, str]) -> Tensor:
    """The weight (else the first parameter) of a tap: upstream of its output, for the in-place fallback."""
    anchor = _attribute(model, names.get("weight") or next(iter(names.values())))
    assert isinstance(anchor, Tensor)
    return anchor


def _remover(m: nn.Module) -> Callable[[], None]:
    def remove() -> None:
        del m.forward
    return remove


@contextmanager
def attach(model: nn.Module, selected: set[str], keep_graph: bool = False) -> Iterator[TapSet]:
    """Install a tap on every module of ``model`` whose rule (:func:`~.layers.rule_for`) covers it; remove
    them on exit.

    A hook rule records through a forward hook; an unrolled rule (``nn.LSTM``, ``nn.GRU``,
    ``nn.MultiheadAttention``) gets its equivalent forward for the duration, one linear tap per map. The
    model's parameters are never touched. ``keep_graph``: see :class:`TapSet`.
    """
    taps = TapSet(keep_graph)
    undo: list[Callable[[], None]] = []
    try:
        for name, m in model.named_modules():
            rule = rule_for(m)
            if rule is None:
                continue
            prefix = f"{name}." if name else ""
            if isinstance(rule, UnrolledRule):
                inner = {}
                for key, (w, b) in rule.linear_maps(m).items():
                    names = _selected(m, {"weight": w, "bias": b}, prefix, selected)
                    if names:
                        inner[key] = taps.add(Tap(names, prefix + key, _LINEAR, m, _anchor(model, names)))
                if not inner and not rule.replace_unselected:
                    continue

                def bypass(_inner: dict[str, Tap] = inner) -> None:
                    if taps.recording:
                        for t in _inner.values():
                            t.bypassed = True

                def linear(key: str, x: Tensor, weight: Tensor, bias: Tensor | None,
                           _inner: dict[str, Tap] = inner) -> Tensor:
                    return taps.linear(_inner, key, x, weight, bias)

                m.forward = rule.unrolled_forward(m, linear, bypass)  # instance attribute, removed on exit
                undo.append(_remover(m))
                continue
            names = _selected(m, {r: r for r in rule.roles}, prefix, selected)
            if not names:
                continue
            tap = taps.add(Tap(names, name, rule, m, _anchor(model, names)))

            def hook(mod: nn.Module, args: tuple, out: Tensor, _tap: Tap = tap, _rule: LayerRule = rule) -> None:
                if taps.recording:
                    a, to_positions = _rule.record(mod, args, out)
                    _tap.record(a, out, to_positions)

            undo.append(m.register_forward_hook(hook).remove)
        yield taps
    finally:
        for u in undo:
            u()
        taps.recording = False
        taps.clear()
