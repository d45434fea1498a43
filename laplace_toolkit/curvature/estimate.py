"""The passes over the training data that estimate the Fisher: the only expensive step.

For every batch the model runs once with taps attached; then one backward pass per *backward vector*
``v`` (shape of the output) gives each tap its output gradients, and the per-sample gradient of
``vᵀ f(x_n)`` squared (diagonal) or its Kronecker factors (KFAC) are accumulated. The three Fisher
types differ only in their vectors, ``F = mean_n Σ_k w_k J_nᵀ v_nk v_nkᵀ J_n``, which the likelihood makes
(``likelihood.backward_vectors``; for the Gaussian with precision Λ):

- ``"empirical"``: ``v = Λ (f − y)`` with the data's targets, ``w = 1``;
- ``"mc"``: ``v = Λ^{1/2} ε``, ``ε ~ N(0, I)`` (targets from the model's predictive), ``w = 1/S``;
- ``"exact"``: ``v = Λ^{1/2} e_k`` for every output element ``k`` (the GGN ``Jᵀ Λ J``), ``w = 1``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Iterator

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from ..batches import batch_size, call, check_finite, input_tensors, loader_items, split_batch, to_device
from ..likelihood import Likelihood
from .accumulators import ACCUMULATORS, FULL_MAX_PARAMS, DenseAccumulator, DiagonalAccumulator
from .blocks import Block
from .eigencorrected import EigenvalueAccumulator
from .lowrank import RowAccumulator
from .taps import TapSet, attach

Accumulator = DiagonalAccumulator | DenseAccumulator | EigenvalueAccumulator | RowAccumulator

FISHER_TYPES = ("mc", "empirical", "exact")
STRUCTURES = ("diag", "kfac", "ekfac", "full", "lowrank")
#: a low-rank fit with at least this many gradient rows shows a bar while its Gram matrix is decomposed
LARGE_GRAM_ROWS = 2048

__all__ = ["FISHER_TYPES", "FULL_MAX_PARAMS", "STRUCTURES", "Estimate", "estimate", "residual_variance"]


@dataclass
class Estimate:
    """What the passes produce: the curvature blocks, the sample count and the residual variance."""

    blocks: list[Block]
    num_samples: int
    residual_variance: Tensor  # [D]: mean squared residual of the predicted mean per output
    num_rows: int = 0          # residual rows behind residual_variance (samples × positions)
    evidence_statistics: Tensor = field(default_factory=lambda: torch.zeros(0))  # [S]: Σ of the likelihood's
    fisher: str = "mc"         # the Fisher type the passes used (see ``exact_max_outputs``)


def _rank_world() -> tuple[int, int]:
    """(rank, world size) of the default process group, (0, 1) when torch.distributed is not in use."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def _batch_statistics(likelihood: Likelihood, output: Tensor, targets: Tensor, index: int,
                      inputs) -> tuple[Tensor, int, int]:
    """Per-output residual sums ``[D]`` then the likelihood's own evidence sums ``[S]`` (float64), the residual
    rows and ``D``, of one batch; a non-finite batch is refused naming its culprit."""
    resid = (likelihood.mean(output) - targets) ** 2
    resid = resid.reshape(-1, resid.shape[-1]) if resid.dim() > 1 else resid[:, None]
    stats = torch.cat([resid.sum(0).double(), likelihood.evidence_statistics(output, targets).double()])
    if not torch.isfinite(stats).all():  # one check per batch; the culprit is named only when it fails
        check_finite(input_tensors(inputs), "inputs", index)
        check_finite([targets], "targets", index)
        if not torch.isfinite(output).all():
            raise ValueError(f"the model output of batch {index} contains NaN or inf")
    return stats, resid.shape[0], resid.shape[1]


def _all_reduce_counts(count: int, n_elem: int, sq_sum: Tensor | None) -> tuple[int, int, Tensor]:
    """Sum the sample and residual-row counts and the residual sums over ranks (refusing an empty shard)."""
    import torch.distributed as dist

    counts = torch.tensor([float(count), float(n_elem)], dtype=torch.float64)
    dist.all_reduce(counts)
    if int(counts[0]) == 0:
        raise ValueError("the training loaders of all ranks yielded no batch")
    if count == 0 or sq_sum is None:
        raise ValueError(f"rank {dist.get_rank()}'s shard of the training loader yielded no batch; "
                         "every rank needs at least one")
    dist.all_reduce(sq_sum)
    return int(counts[0]), int(counts[1]), sq_sum


@dataclass
class _Pass:
    """What one pass over the data counted: samples, residual rows and the float64 sums of :func:`_batch_statistics`."""

    count: int = 0
    rows: int = 0
    sums: Tensor | None = None
    width: int = 1
    dtype: torch.dtype = torch.float32
    fisher: str = "mc"  # the Fisher type the pass ran (``"exact"`` may have become ``"mc"``)


def _run_pass(model: nn.Module, loader: Iterable, likelihood: Likelihood, names: list[str], taps: TapSet,
              acc: Accumulator, fisher: str, mc_samples: int, seed: int, rank: int, desc: str, progress: bool,
              exact_max_outputs: int | None = None) -> _Pass:
    """One pass: every batch's forward with the taps recording, its backward vectors, and the accumulator's two
    steps (:mod:`.accumulators`). MC draws are seeded per rank (rank 0 keeps the single-process stream). An
    ``"exact"`` Fisher becomes ``"mc"`` when the first batch's samples have over ``exact_max_outputs`` output
    elements."""
    device = dict(model.named_parameters())[names[0]].device
    generator = torch.Generator().manual_seed(seed + 1_000_003 * rank)
    done = _Pass()
    batches = tqdm(loader_items(loader), desc=desc, disable=not progress, unit="batch", leave=False)
    for index, item in enumerate(batches):
        inputs, targets = split_batch(item, index)
        inputs, targets = to_device(inputs, device), targets.to(device)
        output = taps.forward(model, inputs)
        if index == 0 and fisher == "exact" and exact_max_outputs is not None and output[0].numel() > exact_max_outputs:
            fisher = "mc"
        expected = likelihood.target_shape(output)
        if targets.shape != expected:
            raise ValueError(
                f"targets of batch {index} have shape {tuple(targets.shape)} but the model output "
                f"has shape {tuple(output.shape)}; {type(likelihood).__name__} expects targets of shape "
                f"{tuple(expected)}"
            )
        targets = targets.to(output.dtype)
        stats, rows, done.width = _batch_statistics(likelihood, output.detach(), targets, index, inputs)
        done.sums = stats if done.sums is None else done.sums + stats
        done.rows += rows
        done.dtype = output.dtype
        vectors, ws = likelihood.backward_vectors(output.detach(), targets, fisher, mc_samples, generator)
        keep_residuals = getattr(acc, "add_residuals", None)  # the accumulators that keep per-row residuals
        if keep_residuals is not None:
            fixed = output.detach()
            working = getattr(likelihood, "working_residuals", None)  # optional: Λ⁻¹ ∂ log p / ∂f
            keep_residuals(vectors, working(fixed, targets) if working is not None
                           else targets - likelihood.mean(fixed), ws, fixed, targets)
        acc.add_taps(taps, output, vectors, ws)
        del output  # the forward graph, before the fallback's own passes
        acc.add_rest(taps, inputs, vectors, ws)
        done.count += batch_size(inputs)
    done.fisher = str(fisher)
    return done


def estimate(model: nn.Module, loader: Iterable, likelihood: Likelihood, names: list[str],
             structure: str = "diag", fisher: str = "mc", mc_samples: int = 1, seed: int = 0,
             progress: bool = True, exact_max_outputs: int | None = None) -> Estimate:
    """Run the passes and return the curvature of the parameters ``names`` (model in eval mode), accumulated by
    the structure's accumulator (:data:`.accumulators.ACCUMULATORS`); an ``"exact"`` Fisher of a model with
    more than ``exact_max_outputs`` output elements per sample (read from the first batch) takes ``"mc"``
    instead, whose ``mc_samples`` backward vectors do not grow with them. ``"ekfac"`` takes a second pass (the
    same MC seed) once the Kronecker factors are known (:class:`.eigencorrected.EigenvalueAccumulator`)."""
    if structure == "ekfac" and isinstance(loader, Iterator):
        raise ValueError("structure='ekfac' reads the training data twice (Kronecker factors, then the corrected "
                         "eigenvalues), but train_loader is a one-shot iterator; pass a list or a DataLoader")
    rank, world = _rank_world()
    with attach(model, set(names)) as taps:
        acc = ACCUMULATORS[structure](model, names, taps)
        run = _run_pass(model, loader, likelihood, names, taps, acc, fisher, mc_samples, seed, rank,
                        f"Fisher ({structure}, {fisher})", progress, exact_max_outputs)
        if world > 1:
            run.count, run.rows, run.sums = _all_reduce_counts(run.count, run.rows, run.sums)
            acc.all_reduce()
        if run.count == 0 or run.sums is None:
            raise ValueError("the training loader yielded no batch")
        rows = getattr(acc, "count", 0) if structure == "lowrank" else 0
        # the low-rank rows' R × R eigendecomposition is one call (tens of seconds near the row limit): a
        # one-step bar says what runs meanwhile
        with tqdm(total=1, desc=f"eigendecomposition of the {rows} × {rows} Gram matrix", leave=False,
                  disable=not progress or rows < LARGE_GRAM_ROWS) as bar:
            blocks: list[Block] = [*acc.blocks(run.count)]
            bar.update()
        if structure == "ekfac":
            correct = EigenvalueAccumulator(blocks, taps)
            again = _run_pass(model, loader, likelihood, names, taps, correct, run.fisher, mc_samples, seed, rank,
                              f"EKFAC eigenvalues ({run.fisher})", progress)
            if world > 1:
                again.count = _all_reduce_counts(again.count, again.rows, again.sums)[0]
                correct.all_reduce()
            if again.count != run.count:
                raise ValueError(f"structure='ekfac': the training loader yielded {run.count} samples on the first "
                                 f"pass and {again.count} on the second; it must yield the same data every pass")
            blocks = correct.blocks(run.count)
    return Estimate(blocks, run.count, *_residuals(run.sums, run.rows, run.width, run.dtype),
                    fisher=str(run.fisher))


def residual_variance(model: nn.Module, loader: Iterable, progress: bool = True) -> Tensor:
    """Mean squared residual of the model per output (last dimension) ``[D]``, from one forward pass without
    gradients (model in eval mode); summed over ranks under ``torch.distributed``."""
    sums: Tensor | None = None
    rows = 0
    device = next(model.parameters()).device
    with torch.no_grad():
        for index, item in enumerate(tqdm(loader_items(loader), desc="residuals", disable=not progress, unit="batch",
                                          leave=False)):
            inputs, targets = split_batch(item, index)
            inputs = to_device(inputs, device)
            check_finite(input_tensors(inputs), "inputs", index)
            check_finite([targets], "targets", index)
            output = call(model, inputs)
            if not isinstance(output, Tensor):
                raise TypeError(f"the model must return one tensor, got {type(output).__name__} (batch {index})")
            if output.shape != targets.shape:
                raise ValueError(f"targets of batch {index} have shape {tuple(targets.shape)} but the model output "
                                 f"has shape {tuple(output.shape)}; they must match")
            r = (output - targets.to(output)) ** 2
            r = r.reshape(-1, r.shape[-1]) if r.dim() > 1 else r[:, None]
            sums = r.sum(0) if sums is None else sums + r.sum(0)
            rows += r.shape[0]
    if sums is None:
        raise ValueError("the training loader yielded no batch")
    if _rank_world()[1] > 1:
        import torch.distributed as dist

        stats = torch.cat([sums.double(), torch.tensor([float(rows)], dtype=torch.float64, device=sums.device)])
        dist.all_reduce(stats)
        sums, rows = stats[:-1].to(sums.dtype), int(stats[-1])
    return sums / rows


def _residuals(sums: Tensor, rows: int, width: int, dtype: torch.dtype) -> tuple[Tensor, int, Tensor]:
    """(residual variance [D] in ``dtype``, rows, the likelihood's evidence statistics [S]) from the float64 sums."""
    return (sums[:width] / rows).to(dtype), rows, sums[width:]
