"""Which parameters are Bayesian: ``subset=`` of :func:`laplace_toolkit.fit_laplace`."""

from __future__ import annotations

from typing import Callable, Sequence

from torch import Tensor, nn

Subset = None | str | Sequence[str] | Callable[[str, Tensor], bool]


def select_parameters(model: nn.Module, subset: Subset = None) -> list[str]:
    """Names of the parameters that require grad and are selected, in the model's order.

    ``subset``: None (all), a name or prefix (``"head"`` selects ``head.weight`` and ``head.bias``), a
    sequence of them, or a predicate ``(name, parameter) -> bool``.
    """
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if subset is None:
        chosen = [n for n, _ in named]
    elif callable(subset):
        chosen = [n for n, p in named if subset(n, p)]
    else:
        keys = [subset] if isinstance(subset, str) else list(subset)
        if not keys or not all(isinstance(k, str) for k in keys):
            raise TypeError(f"subset must be None, names / prefixes or a predicate, got {subset!r}")
        for k in keys:
            if not any(n == k or n.startswith(k + ".") for n, _ in named):
                raise ValueError(
                    f"subset entry {k!r} matches no trainable parameter; names look like "
                    f"{[n for n, _ in named[:4]]}"
                )
        chosen = [n for n, _ in named if any(n == k or n.startswith(k + ".") for k in keys)]
    if not chosen:
        raise ValueError("no trainable parameter is selected: nothing to make Bayesian")
    return chosen
