"""The model's tensors a posterior reads but does not hold: its parameters outside the Bayesian subset and its
buffers (BatchNorm's running statistics, for one). The posterior stores θ_MAP of its own parameters and swaps it in
for every prediction; these others are read from the model as it is, and the curvature was computed with the
values they had when the posterior was made. So they must not change afterwards: :func:`fingerprint` records
them then and :func:`check_unchanged` refuses a prediction once one has changed, rather than mixing the old
curvature with new weights without a word.

The check is cheap: each tensor's identity and autograd version counter (bumped by every in-place write: an
optimiser step, ``load_state_dict``, a BatchNorm update in training mode), and only where one of those moved, a
float64 sum and sum of squares against the recorded ones (so a write of the same values, or the tensor moved to
another device, passes).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Iterator

import torch
from torch import Tensor, nn

__all__ = ["TensorMark", "check_unchanged", "fingerprint"]

#: a recorded sum and the current one may differ by this fraction of Σ|t| (the order of a float64 reduction)
RELATIVE_TOLERANCE = 1e-9


@dataclass(frozen=True)
class TensorMark:
    """One tensor as it was: the tensor itself (a reference, not a copy), its version counter, ``Σ t``, ``Σ t²``
    and ``Σ |t|`` in float64."""

    tensor: Tensor
    version: int
    sums: tuple[float, float, float]


def _sums(t: Tensor) -> tuple[float, float, float]:
    x = t.detach().to(torch.float64)
    return float(x.sum()), float((x * x).sum()), float(x.abs().sum())


def unheld_tensors(model: nn.Module, names: Iterable[str]) -> Iterator[tuple[str, Tensor]]:
    """``(name, tensor)`` of the model's parameters not in ``names`` (the Bayesian ones), then of its buffers."""
    held = set(names)
    for name, p in model.named_parameters():
        if name not in held:
            yield name, p
    yield from model.named_buffers()


def fingerprint(model: nn.Module, names: Iterable[str]) -> dict[str, TensorMark]:
    """``{name: TensorMark}`` of :func:`unheld_tensors` as they are now."""
    return {name: TensorMark(t, t._version, _sums(t)) for name, t in unheld_tensors(model, names)}


def check_unchanged(model: nn.Module, names: Iterable[str], marks: dict[str, TensorMark]) -> None:
    """``ValueError`` naming the first of the recorded tensors that the model no longer has or whose values
    changed since :func:`fingerprint` (tensors added since are not checked)."""
    current = dict(unheld_tensors(model, names))
    for name, mark in marks.items():
        t = current.get(name)
        if t is None:
            raise ValueError(f"the model has no '{name}' any more; the posterior was made with it: refit the "
                             f"posterior for this model")
        if t is mark.tensor and t._version == mark.version:
            continue
        now = _sums(t)
        moved = (abs(now[0] - mark.sums[0]) > RELATIVE_TOLERANCE * max(now[2], mark.sums[2])
                 or abs(now[1] - mark.sums[1]) > RELATIVE_TOLERANCE * max(now[1], mark.sums[1]))
        if t.shape != mark.tensor.shape or moved:
            kind = "buffer" if name in dict(model.named_buffers()) else "parameter outside the posterior's subset"
            raise ValueError(f"the model's '{name}' ({kind}, read from the model by every prediction) changed "
                             f"since the posterior was made, and the posterior's curvature holds for its value "
                             f"then: restore it (e.g. load the state the posterior was fitted at) or refit")
