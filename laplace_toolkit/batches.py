"""The one place that turns a loader item into ``(model inputs, targets)`` and calls a model on inputs.

A loader yields ``(inputs, targets)``. ``inputs`` is a tensor (``model(x)``), a tuple or list
(``model(*inputs)``) or a dict (``model(**inputs)``). One *sample* is one index of dimension 0 of every
tensor in ``inputs``.

:func:`loader_items` iterates a loader; a ``DataLoader`` over an in-memory ``TensorDataset`` (or a ``Subset`` of
one) is read by slicing its tensors, with the items the loader itself would yield.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Any, Callable, Iterable, Iterator

import torch
from torch import Tensor, nn
from torch.utils.data import (
    BatchSampler,
    DataLoader,
    RandomSampler,
    SequentialSampler,
    Subset,
    TensorDataset,
    default_collate,
)

Inputs = Any  # Tensor | tuple | list | dict


def split_batch(item: Any, index: int | None = None) -> tuple[Inputs, Tensor]:
    """Return ``(inputs, targets)`` from one loader item; raise a clear error for anything else."""
    where = "" if index is None else f" (batch {index})"
    if not isinstance(item, (tuple, list)) or len(item) != 2:
        raise TypeError(
            f"a loader must yield (inputs, targets) pairs; got {type(item).__name__}{where}"
        )
    inputs, targets = item
    if not isinstance(targets, Tensor):
        raise TypeError(f"targets must be a tensor, got {type(targets).__name__}{where}")
    return inputs, targets


def input_tensors(inputs: Inputs) -> list[Tensor]:
    """All tensors in ``inputs`` (a tensor, tuple / list or dict of them), in a fixed order."""
    if isinstance(inputs, Tensor):
        return [inputs]
    if isinstance(inputs, dict):
        return [v for v in inputs.values() if isinstance(v, Tensor)]
    if isinstance(inputs, (tuple, list)):
        return [v for v in inputs if isinstance(v, Tensor)]
    raise TypeError(
        f"inputs must be a tensor, a tuple / list or a dict of tensors, got {type(inputs).__name__}"
    )


def batch_size(inputs: Inputs) -> int:
    """Size of dimension 0 of the inputs; every input tensor must agree."""
    sizes = {t.shape[0] for t in input_tensors(inputs) if t.dim() > 0}
    if len(sizes) != 1:
        raise ValueError(
            f"every input tensor needs the same batch size in dimension 0, got sizes {sorted(sizes)}"
        )
    return sizes.pop()


def map_inputs(fn: Callable[[Tensor], Tensor], inputs: Inputs) -> Inputs:
    """Apply ``fn`` to every tensor of ``inputs``, keeping its structure."""
    if isinstance(inputs, Tensor):
        return fn(inputs)
    if isinstance(inputs, dict):
        return {k: fn(v) if isinstance(v, Tensor) else v for k, v in inputs.items()}
    if isinstance(inputs, (tuple, list)):
        return type(inputs)(fn(v) if isinstance(v, Tensor) else v for v in inputs)
    raise TypeError(f"unsupported inputs type {type(inputs).__name__}")


def call(fn: Callable[..., Any], inputs: Inputs) -> Any:
    """``fn(x)``, ``fn(*inputs)`` or ``fn(**inputs)`` according to the inputs' type."""
    if isinstance(inputs, dict):
        return fn(**inputs)
    if isinstance(inputs, (tuple, list)):
        return fn(*inputs)
    return fn(inputs)


def to_device(inputs: Inputs, device: torch.device) -> Inputs:
    """Move every tensor of ``inputs`` to ``device``."""
    return map_inputs(lambda t: t.to(device), inputs)


def concat_outputs(tensors: list[Tensor]) -> Tensor:
    """Concatenate per-batch outputs or targets along dimension 0.

    When their shapes beyond dimension 0 differ (sequence outputs of varying length, ``[B, T, D]``), each
    is flattened to ``[B·T, D]`` first, so every output element stays one row.
    """
    if len({t.shape[1:] for t in tensors}) <= 1:
        return torch.cat(tensors)
    if len({t.shape[-1] for t in tensors}) != 1:
        raise ValueError(f"outputs of the batches differ in their last dimension: {[tuple(t.shape) for t in tensors]}")
    return torch.cat([t.reshape(-1, t.shape[-1]) for t in tensors])


def check_finite(tensors: Iterable[Tensor], what: str, index: int) -> None:
    """Raise if a floating tensor holds NaN or inf (batch ``index``)."""
    for t in tensors:
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise ValueError(f"{what} of batch {index} contain NaN or inf")


@contextmanager
def parameters_at(model: nn.Module, params: dict[str, Tensor]) -> Iterator[None]:
    """Run ``model`` with ``params`` ({name: tensor}) in place of its parameters of those names, as
    ``torch.func.functional_call`` does for one call: the model's own tensors are back on exit, also after an
    exception, and none is written to. The stand-ins require grad, so autograd reaches them."""
    from torch.nn.utils.stateless import _reparametrize_module  # functional_call's own context

    own = dict(model.named_parameters())
    stand_ins = {n: p.detach().to(own[n]).requires_grad_(own[n].requires_grad) for n, p in params.items()}
    with _reparametrize_module(model, stand_ins):
        yield


def frozen_parameters(model: nn.Module, params: dict[str, Tensor]) -> dict[str, Tensor]:
    """``params`` ({name: tensor}) and detached stand-ins for every other parameter of ``model``: a graph built
    from a call with them never reaches the model's own parameters (their ``.grad`` stays untouched)."""
    return {**{n: p.detach() for n, p in model.named_parameters()}, **params}


@contextmanager
def eval_mode(model: nn.Module) -> Iterator[None]:
    """Put every module in eval mode and restore each module's own flag on exit."""
    flags = [(m, m.training) for m in model.modules()]
    model.eval()
    try:
        yield
    finally:
        for m, flag in flags:
            m.training = flag


class _TensorDatasetBatches:
    """The items of a ``DataLoader`` over a ``TensorDataset`` as ``[t[rows] for t in tensors]`` (the list
    ``default_collate`` makes of the dataset's tuples, each tensor a copy ``[b, *shape]``), the rows from the
    loader's own ``BatchSampler``, without collating ``b`` single-row items one by one. Each iteration draws the
    loader's per-iteration seed as iterating the loader does, so the sampler's shuffle and the random streams
    after it are the loader's."""

    def __init__(self, loader: DataLoader, tensors: tuple[Tensor, ...], rows: Tensor | None):
        assert loader.batch_sampler is not None
        self.loader, self.batch_sampler, self.tensors, self.rows = loader, loader.batch_sampler, tensors, rows

    def __len__(self) -> int:
        return len(self.loader)

    def __iter__(self) -> Iterator[list[Tensor]]:
        indices = iter(self.batch_sampler)  # lazy, as in the loader: a shuffle draws at the first batch
        torch.empty((), dtype=torch.int64).random_(generator=self.loader.generator)  # the loader's base seed
        return self._items(indices)

    def _items(self, indices: Iterator[list[int]]) -> Iterator[list[Tensor]]:
        for index in indices:
            first, count = index[0], len(index)
            if self.rows is None and index[-1] - first + 1 == count:
                yield [t[first:first + count].clone(memory_format=torch.contiguous_format) for t in self.tensors]
            else:
                at = torch.as_tensor(index) if self.rows is None else self.rows[torch.as_tensor(index)]
                yield [t[at] for t in self.tensors]


def _tensor_source(dataset: object) -> tuple[tuple[Tensor, ...], Tensor | None] | None:
    """``(tensors, rows)`` of a ``TensorDataset`` or a chain of ``Subset`` s of one (``rows`` the dataset's
    rows of each subset index, None for the dataset itself); None for any other dataset."""
    rows: Tensor | None = None
    while isinstance(dataset, Subset):
        here = torch.as_tensor(list(dataset.indices), dtype=torch.long)
        rows = here if rows is None else here[rows]
        dataset = dataset.dataset
    if type(dataset) is not TensorDataset:  # a subclass may override __getitem__
        return None
    return dataset.tensors, rows


def loader_items(loader: Iterable) -> Iterable:
    """What iterating ``loader`` yields, with a ``len`` where the loader has one. A ``DataLoader`` over a
    ``TensorDataset`` (or ``Subset`` s of one) with the default collation, a ``SequentialSampler`` or
    ``RandomSampler`` in a ``BatchSampler``, no pinned memory and no persistent workers is read by slicing its
    tensors: the same items (equal tensors, fresh copies, the loader's shuffle) and the same draws from the random
    generators, without the loader's per-sample fetch and collation or its worker processes. Every other loader is
    returned as it is."""
    if not (isinstance(loader, DataLoader) and loader.collate_fn is default_collate and not loader.pin_memory
            and not (loader.num_workers > 0 and loader.persistent_workers)
            and type(loader.batch_sampler) is BatchSampler
            and type(loader.sampler) in (SequentialSampler, RandomSampler)):
        return loader
    source = _tensor_source(loader.dataset)
    return loader if source is None else _TensorDatasetBatches(loader, *source)
