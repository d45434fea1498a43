"""One accumulator per curvature structure: what a batch adds, how ranks combine, which blocks come out.

Each batch reaches an accumulator in two steps, so that the model's graph is freed between them:
``add_taps`` while the forward graph is alive (the taps' backward pass and their closed-form kernels),
then ``add_rest`` (``torch.func`` per-sample gradients for what no tap covers); an accumulator with an
``add_residuals(vectors, residual, ws, output, targets)`` method is also given each batch's training
residuals (the likelihood's ``working_residuals``, else ``y − mean(f)``; ``"lowrank"`` keeps one per gradient
row). All sums run over samples;
``blocks(count)`` divides by the sample count. The Fisher of every structure is
``F = mean_n Σ_k w_k ĝ_nk ĝ_nkᵀ`` with ``ĝ_nk`` the per-sample gradient of ``v_kᵀ f(x_n)``:

- :class:`DiagonalAccumulator` (``"diag"``): ``diag F`` from the layer rules' squared gradients;
- :class:`KroneckerAccumulator` (``"kfac"``): Kronecker factors ``A ⊗ G`` for every layer whose rule is a linear map,
  the diagonal for the rest;
- ``"ekfac"``: the Kronecker accumulator, then a second pass for the corrected eigenvalues
  (:class:`.eigencorrected.EigenvalueAccumulator`);
- :class:`DenseAccumulator` (``"full"``): the dense ``F`` from ``torch.func`` per-sample gradients;
- :class:`.lowrank.RowAccumulator` (``"lowrank"``): those gradients themselves, ``F = Uᵀ U``.
"""

from __future__ import annotations

from typing import Collection, Sequence

import torch
from torch import Tensor, nn

from ..batches import Inputs
from . import fallback, kernels
from .blocks import Block, DiagonalBlock, FullBlock, KroneckerBlock
from .lowrank import RowAccumulator
from .taps import Tap, TapSet

#: the largest Bayesian parameter count ``structure="full"`` accepts (a dense float32 P×P Fisher of 256 MB)
FULL_MAX_PARAMS = 8192


def _all_reduce(tensors: Sequence[Tensor]) -> None:
    for t in tensors:
        torch.distributed.all_reduce(t)


def _finite(F: Tensor, message: str) -> Tensor:
    if not torch.isfinite(F).all():
        raise FloatingPointError(message)
    return F


class DiagonalAccumulator:
    """``Σ_n Σ_k w_k ĝ²`` per parameter: the taps' rules, and ``torch.func`` for parameters no tap covers
    or whose layer ran through a forward no tap sees."""

    def __init__(self, model: nn.Module, names: list[str], taps: TapSet):
        params = dict(model.named_parameters())
        self.model, self.names = model, names
        self.sums = {n: torch.zeros_like(params[n]).detach() for n in names}
        self.leftover = [n for n in names if n not in taps.covered]
        self.bypassed: set[str] = set()

    def add_tap(self, tap: Tap, ws: Sequence[float]) -> None:
        """Add ``Σ_k w_k Σ_n ĝ²`` of one tap's parameters (its rule's closed form) to their sums."""
        kernels.add_squared_gradients(tap, ws, self.sums)

    def add_taps(self, taps: TapSet, output: Tensor, vectors: Tensor, ws: Sequence[float]) -> None:
        """One batch's taps: the backward pass of ``vectors`` ``[K, B, ...]`` through ``output``, then each used
        tap's squared gradients."""
        taps.backward(output, vectors)
        for tap in taps.taps:
            if tap.inputs:  # an op not used in this forward has no curvature
                self.add_tap(tap, ws)

    def add_rest(self, taps: TapSet, inputs: Inputs, vectors: Tensor, ws: Sequence[float]) -> None:
        """The squared per-sample gradients of the parameters no tap covers (and of bypassed taps), by
        ``torch.func``."""
        bypassed = [n for n in taps.bypassed_names() if n not in self.leftover]
        self.bypassed.update(bypassed)
        names = self.leftover + bypassed
        if names:
            wt = torch.tensor(ws, dtype=vectors.dtype, device=vectors.device)
            for n, s in fallback.squared_gradients(self.model, names, inputs, vectors, wt).items():
                self.sums[n] += s

    def all_reduce(self) -> None:
        """Sum the squared-gradient sums over the ranks of ``torch.distributed``."""
        _all_reduce(list(self.sums.values()))

    def blocks(self, count: int, exclude: Collection[str] = ()) -> list[Block]:
        """One :class:`~.blocks.DiagonalBlock`, ``f = sums / count``, of every parameter not in ``exclude``."""
        rest = {n: self.sums[n].div_(count) for n in self.names if n not in exclude}
        for n, f in rest.items():
            _finite(f, f"the Fisher of parameter '{n}' contains NaN or inf (are the inputs finite?)")
        return [DiagonalBlock(rest)] if rest else []


class KroneckerAccumulator(DiagonalAccumulator):
    """Kronecker factor sums (:class:`.kernels.KroneckerSums`) for every tap whose rule is a linear map with
    a Bayesian weight; the diagonal for every other parameter."""

    def __init__(self, model: nn.Module, names: list[str], taps: TapSet):
        super().__init__(model, names, taps)
        self.kfac_taps = [t for t in taps.taps if t.kfac]
        self.factors: dict[int, kernels.KroneckerSums] = {}

    def add_tap(self, tap: Tap, ws: Sequence[float]) -> None:
        """Add a linear-map tap's Kronecker factors ``Σ aᵀa`` and ``Σ_k w_k gᵀg``; any other tap's squared
        gradients."""
        if tap.kfac:
            self.factors[id(tap)] = kernels.add_kronecker_factors(tap, ws, self.factors.get(id(tap)))
        else:
            super().add_tap(tap, ws)

    def all_reduce(self) -> None:
        """Sum the diagonal sums and every layer's factors (with their row counts) over the ranks; every rank must
        have run every factored layer."""
        super().all_reduce()
        rank = torch.distributed.get_rank()
        for tap in self.kfac_taps:
            if id(tap) not in self.factors:
                raise ValueError(f"layer '{tap.label}' was not used on rank {rank}; under torch.distributed "
                                 "every rank must run every Kronecker-factored layer")
            sums = self.factors[id(tap)]
            _all_reduce([sums.aa, sums.G] + ([sums.a_sum] if sums.a_sum is not None else []))
            rows = torch.tensor([sums.rows], dtype=torch.float64, device=sums.aa.device)
            torch.distributed.all_reduce(rows)
            sums.rows = float(rows)

    def blocks(self, count: int, exclude: Collection[str] = ()) -> list[Block]:
        """A :class:`~.blocks.KroneckerBlock` ``A ⊗ G`` per factored layer, one diagonal block for the rest."""
        shapes = {n: p.shape for n, p in self.model.named_parameters()}
        kron: list[Block] = []
        in_kfac: set[str] = set()
        for tap in self.kfac_taps:
            if id(tap) not in self.factors:
                continue  # not used by any batch: its parameters get the (zero) diagonal
            A, G = self.factors[id(tap)].factors()
            if not (torch.isfinite(A).all() and torch.isfinite(G).all()):
                raise FloatingPointError(f"the Kronecker factors of layer '{tap.label}' contain NaN or inf "
                                         "(are the inputs finite?)")
            if self.bypassed & set(tap.names.values()):
                raise ValueError(f"layer '{tap.label}' ran both through its tapped forward and PyTorch's (e.g. "
                                 "self- and cross-attention in one model); use structure='diag' or 'full' for it")
            w = tap.names["weight"]
            kron.append(KroneckerBlock(tap.label, w, tap.names.get("bias"), shapes[w], A / count, G / count))
            in_kfac.update(tap.names.values())
        return super().blocks(count, in_kfac | set(exclude)) + kron


class DenseAccumulator:
    """The dense ``Σ_n Σ_k w_k ĝ ĝᵀ`` over all Bayesian parameters (flattened in the order of ``names``)."""

    def __init__(self, model: nn.Module, names: list[str], taps: TapSet):
        params = dict(model.named_parameters())
        self.model, self.names = model, names
        self.shapes = [params[n].shape for n in names]
        total = sum(s.numel() for s in self.shapes)
        if total > FULL_MAX_PARAMS:
            raise ValueError(
                f"structure='full' holds a dense {total}×{total} Fisher; it accepts at most {FULL_MAX_PARAMS} "
                f"Bayesian parameters. Use structure='kfac' (or 'diag'), or choose fewer parameters with "
                f"subset= (for example the last layer)")
        self.F = torch.zeros(total, total, dtype=params[names[0]].dtype, device=params[names[0]].device)

    def add_taps(self, taps: TapSet, output: Tensor, vectors: Tensor, ws: Sequence[float]) -> None:
        """Nothing: the dense Fisher takes every gradient in :meth:`add_rest`."""
        pass  # every gradient comes from torch.func, after the forward graph is freed

    def add_rest(self, taps: TapSet, inputs: Inputs, vectors: Tensor, ws: Sequence[float]) -> None:
        """``F += Σ_k w_k Σ_n ĝ_nk ĝ_nkᵀ`` ``[P, P]`` from ``torch.func`` per-sample gradients ``[K, B, P]``."""
        wt = torch.tensor(ws, dtype=vectors.dtype, device=vectors.device)
        g = fallback.per_sample_gradients(self.model, self.names, inputs, vectors)  # [K, B, P]
        g = (g * wt.sqrt().view(-1, 1, 1)).reshape(-1, g.shape[-1])
        self.F.addmm_(g.T, g)

    def all_reduce(self) -> None:
        """Sum ``F`` over the ranks of ``torch.distributed``."""
        torch.distributed.all_reduce(self.F)

    def blocks(self, count: int) -> list[Block]:
        """One :class:`~.blocks.FullBlock` of ``F / count``."""
        return [FullBlock(self.names, self.shapes, _finite(self.F / count, "the dense Fisher contains NaN or inf"))]


#: the accumulator of each structure
ACCUMULATORS: dict[str, type[DiagonalAccumulator] | type[DenseAccumulator] | type[RowAccumulator]] = {
    "diag": DiagonalAccumulator, "kfac": KroneckerAccumulator, "ekfac": KroneckerAccumulator, "full": DenseAccumulator,
    "lowrank": RowAccumulator}
