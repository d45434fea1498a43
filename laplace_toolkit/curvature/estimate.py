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
from typing import Iterable

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from ..batches import batch_size, call, check_finite, input_tensors, split_batch, to_device
from ..likelihood import Likelihood
from . import fallback, kernels
from .blocks import Block, DiagonalBlock, FullBlock, KroneckerBlock
from .taps import attach

FISHER_TYPES = ("mc", "empirical", "exact")
STRUCTURES = ("diag", "kfac", "full")
#: the largest Bayesian parameter count ``structure="full"`` accepts (a dense float32 P×P Fisher of 256 MB)
FULL_MAX_PARAMS = 8192


@dataclass
class Estimate:
    """What the passes produce: the curvature blocks, the sample count and the residual variance."""

    blocks: list[Block]
    num_samples: int
    residual_variance: Tensor  # [D]: mean squared residual of the predicted mean per output
    num_rows: int = 0          # residual rows behind residual_variance (samples × positions)
    evidence_statistics: Tensor = field(default_factory=lambda: torch.zeros(0))  # [S]: Σ of the likelihood's


def _rank_world() -> tuple[int, int]:
    """(rank, world size) of the default process group, (0, 1) when torch.distributed is not in use."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def _all_reduce_statistics(diag: dict[str, Tensor], factors: dict[int, kernels.KroneckerSums], kfac_taps: list,
                           count: int, n_elem: int, sq_sum: Tensor | None) -> tuple[int, int, Tensor]:
    """Sum the sufficient statistics of every rank's shard in place (one all-reduce per tensor):
    diagonal sums, Kronecker factor sums, sample and residual-row counts and residual sums."""
    import torch.distributed as dist

    counts = torch.tensor([float(count), float(n_elem)], dtype=torch.float64)
    dist.all_reduce(counts)
    if int(counts[0]) == 0:
        raise ValueError("the training loaders of all ranks yielded no batch")
    if count == 0:
        raise ValueError(f"rank {dist.get_rank()}'s shard of the training loader yielded no batch; "
                         "every rank needs at least one")
    for t in diag.values():
        dist.all_reduce(t)
    for tap in kfac_taps:
        if id(tap) not in factors:
            raise ValueError(f"layer '{tap.label}' was not used on rank {dist.get_rank()}; under torch.distributed "
                             "every rank must run every Kronecker-factored layer")
        sums = factors[id(tap)]
        for t in (sums.aa, sums.G) + ((sums.a_sum,) if sums.a_sum is not None else ()):
            dist.all_reduce(t)
        rows = torch.tensor([sums.rows], dtype=torch.float64, device=sums.aa.device)
        dist.all_reduce(rows)
        sums.rows = float(rows)
    assert sq_sum is not None  # this rank saw a batch
    dist.all_reduce(sq_sum)
    return int(counts[0]), int(counts[1]), sq_sum


def estimate(model: nn.Module, loader: Iterable, likelihood: Likelihood, names: list[str],
             structure: str = "diag", fisher: str = "mc", mc_samples: int = 1, seed: int = 0,
             progress: bool = True) -> Estimate:
    """Run the passes and return the curvature of the parameters ``names`` (model in eval mode)."""
    params = dict(model.named_parameters())
    device = params[names[0]].device
    shapes = {n: params[n].shape for n in names}
    rank, world = _rank_world()
    if structure == "full":
        total = sum(shapes[n].numel() for n in names)
        if total > FULL_MAX_PARAMS:
            raise ValueError(
                f"structure='full' holds a dense {total}×{total} Fisher; it accepts at most {FULL_MAX_PARAMS} "
                f"Bayesian parameters. Use structure='kfac' (or 'diag'), or choose fewer parameters with "
                f"subset= (for example the last layer)")
        full_F = torch.zeros(total, total, dtype=params[names[0]].dtype, device=device)
    # MC draws seeded per rank (rank 0 keeps the single-process stream): shards see independent draws
    generator = torch.Generator().manual_seed(seed + 1_000_003 * rank)
    diag = {n: torch.zeros_like(params[n], dtype=params[n].dtype).detach() for n in names}
    factors: dict[int, kernels.KroneckerSums] = {}
    count = 0
    sq_sum: Tensor | None = None
    n_elem = 0
    bypassed_ever: set[str] = set()
    with attach(model, set(names)) as taps:
        kfac_taps = [t for t in taps.taps if structure == "kfac" and t.kfac and "weight" in t.names]
        leftover = [n for n in names if n not in taps.covered]
        bar = tqdm(loader, desc=f"Fisher ({structure}, {fisher})", disable=not progress,
                   unit="batch", leave=False)
        for index, item in enumerate(bar):
            inputs, targets = split_batch(item, index)
            inputs, targets = to_device(inputs, device), targets.to(device)
            B = batch_size(inputs)
            output = taps.forward(model, inputs)
            expected = likelihood.target_shape(output)
            if targets.shape != expected:
                raise ValueError(
                    f"targets of batch {index} have shape {tuple(targets.shape)} but the model output "
                    f"has shape {tuple(output.shape)}; {type(likelihood).__name__} expects targets of shape "
                    f"{tuple(expected)}"
                )
            targets = targets.to(output.dtype)
            resid = (likelihood.mean(output.detach()) - targets) ** 2
            resid = resid.reshape(-1, resid.shape[-1]) if resid.dim() > 1 else resid[:, None]
            # per-output residual sums, then the likelihood's own sums for its evidence
            width = resid.shape[1]
            stats = torch.cat([resid.sum(0).double(),
                               likelihood.evidence_statistics(output.detach(), targets).double()])
            if not torch.isfinite(stats).all():  # one check per batch; the culprit is named only when it fails
                check_finite(input_tensors(inputs), "inputs", index)
                check_finite([targets], "targets", index)
                if not torch.isfinite(output).all():
                    raise ValueError(f"the model output of batch {index} contains NaN or inf")
            sq_sum = stats if sq_sum is None else sq_sum + stats
            n_elem += resid.shape[0]
            dtype = resid.dtype

            vectors, ws = likelihood.backward_vectors(output.detach(), targets, fisher, mc_samples, generator)
            if structure == "full":
                wt = torch.tensor(ws, dtype=vectors.dtype, device=device)
                del output
                g = fallback.per_sample_gradients(model, names, inputs, vectors)  # [K, B, P]
                g = (g * wt.sqrt().view(-1, 1, 1)).reshape(-1, g.shape[-1])
                full_F.addmm_(g.T, g)
                count += B
                continue
            taps.backward(output, vectors)
            for tap in taps.taps:
                if not tap.inputs:
                    continue  # the op was not used in this forward: no curvature
                if tap in kfac_taps:
                    factors[id(tap)] = kernels.add_kronecker_factors(tap, ws, factors.get(id(tap)))
                else:
                    kernels.add_squared_gradients(tap, ws, diag)
            del output
            bypassed = [n for n in taps.bypassed_names() if n not in leftover]
            bypassed_ever.update(bypassed)
            fallback_names = leftover + bypassed
            if fallback_names:
                wt = torch.tensor(ws, dtype=vectors.dtype, device=device)
                sq = fallback.squared_gradients(model, fallback_names, inputs, vectors, wt)
                for n, s in sq.items():
                    diag[n] += s
            count += B
        if world > 1:
            if structure == "full":
                torch.distributed.all_reduce(full_F)
            count, n_elem, sq_sum = _all_reduce_statistics(diag, factors, kfac_taps, count, n_elem, sq_sum)
        if count == 0 or sq_sum is None:
            raise ValueError("the training loader yielded no batch")
        if structure == "full":
            F = full_F / count
            if not torch.isfinite(F).all():
                raise FloatingPointError("the dense Fisher contains NaN or inf")
            return Estimate([FullBlock(names, [shapes[n] for n in names], F)], count, *_residuals(
                sq_sum, n_elem, width, dtype))
        blocks: list[Block] = []
        in_kfac: set[str] = set()
        for tap in kfac_taps:
            if id(tap) not in factors:
                continue
            A, G = factors[id(tap)].factors()
            if not (torch.isfinite(A).all() and torch.isfinite(G).all()):
                raise FloatingPointError(f"the Kronecker factors of layer '{tap.label}' contain NaN or inf "
                                         "(are the inputs finite?)")
            w = tap.names["weight"]
            if bypassed_ever & set(tap.names.values()):
                raise ValueError(f"layer '{tap.label}' ran both through its tapped forward and PyTorch's (e.g. "
                                 "self- and cross-attention in one model); use structure='diag' or 'full' for it")
            blocks.append(KroneckerBlock(tap.label, w, tap.names.get("bias"), shapes[w],
                                         A / count, G / count))
            in_kfac.update(tap.names.values())
    rest = {n: diag[n].div_(count) for n in names if n not in in_kfac}
    for n, f in rest.items():
        if not torch.isfinite(f).all():
            raise FloatingPointError(f"the Fisher of parameter '{n}' contains NaN or inf (are the inputs finite?)")
    if rest:
        blocks.insert(0, DiagonalBlock(rest))
    return Estimate(blocks, count, *_residuals(sq_sum, n_elem, width, dtype))


def residual_variance(model: nn.Module, loader: Iterable, progress: bool = True) -> Tensor:
    """Mean squared residual of the model per output (last dimension) ``[D]``, from one forward pass without
    gradients (model in eval mode); summed over ranks under ``torch.distributed``."""
    sums: Tensor | None = None
    rows = 0
    device = next(model.parameters()).device
    with torch.no_grad():
        for index, item in enumerate(tqdm(loader, desc="residuals", disable=not progress, unit="batch",
                                          leave=False)):
            inputs, targets = split_batch(item, index)
            inputs = to_device(inputs, device)
            check_finite(input_tensors(inputs), "inputs", index)
            check_finite([targets], "targets", index)
            output = call(model, inputs)
            if not isinstance(output, Tensor) or output.shape != targets.shape:
                raise ValueError(f"targets of batch {index} have shape {tuple(targets.shape)} but the model output "
                                 f"has shape {tuple(getattr(output, 'shape', ()))}; they must match")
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
