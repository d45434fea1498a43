"""``diag(J Σ Jᵀ)`` and the whole ``J Σ Jᵀ`` of the linearised predictive from taps, without forming a per-sample
Jacobian of all parameters.

For every output element k of a sample n, the row ``J_nk`` of the Jacobian is the per-sample gradient of
``e_kᵀ f(x_n)``: one forward pass and one batched backward pass over the unit vectors ``e_k`` give every tap
its input ``a`` ``[B, S, in]`` and output gradients ``g`` ``[K, B, S, out]``, exactly as for the exact Fisher.
Each block's share of ``J Σ Jᵀ`` is then a small contraction (notation of :mod:`.kernels`):

- Kronecker block (``Σ = (Q_G⊗Q_A)(N·λ_G λ_Aᵀ + τ)⁻¹(Q_G⊗Q_A)ᵀ``): ``Σ_ij (Q_Gᵀ M Q_A)²_ij / (N·λ_Gi λ_Aj + τ)``,
  ``M = Σ_s g_s ãᵀ_s``; with one position, ``M`` is an outer product and this is ``g̃² (1/D) ã²ᵀ``; an
  eigenvalue-corrected block (EKFAC) is the same with its ``D = N·Λ + τ``;
- diagonal block: ``Σ_p σ²_p (∂_p e_kᵀ f)²`` from each tap's layer rule (:meth:`~.layers.LayerRule.jacobian_piece`),
  and from ``torch.func`` for the parameters no tap covers;
- full block: ``Σ_i (J Q)²_i / (N·λ_i + τ)`` with per-sample gradients from ``torch.func``; a low-rank block
  (:mod:`.lowrank`) adds what lies outside its eigenvectors' span, ``(‖J‖² − ‖J W‖²) / τ``.

The joint covariance of a sample's K output elements adds the cross terms of the same contractions,
``(J Σ Jᵀ)_kl = Σ_blocks J_bk Σ_b J_blᵀ`` ``[B, K, K]``:

- Kronecker: ``Σ_ij (Q_Gᵀ M_k Q_A)_ij (Q_Gᵀ M_l Q_A)_ij / (N·λ_Gi λ_Aj + τ)``, with one position
  ``Σ_i g̃_ki g̃_li (D⁻¹ ã²)_i``;
- diagonal: ``Σ_p σ²_p ĝ_kp ĝ_lp`` from each rule's :meth:`~.layers.LayerRule.jacobian_covariance_piece`;
- full: ``Σ_i (J Q)_ki (J Q)_li / (N·λ_i + τ)``;

formed only when asked (``linearise(..., covariance=True)``).

Everything that does not depend on (N, τ, σ²) — the layers' inputs and output gradients, rotated into the
Kronecker eigenbases — is computed once (:func:`linearise`), so a hyperparameter change costs one
contraction (:meth:`Linearisation.variance`); for weights shared over positions that contraction re-forms the
per-sample weight gradients in chunks rather than holding them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import Tensor, nn

from ..batches import Inputs, batch_size
from . import fallback
from .blocks import Block, DiagonalBlock, FullBlock, KroneckerBlock
from .layers.base import weighted_gram
from .layers.linear import gradient_gram, squared_weighted_sum
from .lowrank import LowRankBlock
from .taps import Tap, attach

Contraction = Callable[[float, float], Tensor]  # (N·c, τ) -> a share of J Σ Jᵀ


@dataclass
class Piece:
    """One group of parameters' share of ``J Σ Jᵀ``: ``variance(N·c, τ)`` its diagonal ``[K, B]``,
    ``covariance(N·c, τ)`` the whole ``[B, K, K]`` (None unless linearised with ``covariance=True``)."""

    variance: Contraction
    covariance: Contraction | None = None


@dataclass
class Linearisation:
    """The MAP outputs ``[B, *out]`` and the (N, τ)-free pieces of ``J Σ Jᵀ`` of one batch."""

    mean: Tensor
    pieces: list[Piece] = field(default_factory=list)

    def variance(self, curvature_scale: float, prior: float) -> Tensor:
        """``diag(J Σ Jᵀ)`` ``[B, *out]`` for the precision ``curvature_scale·F + prior·I``."""
        K = self.mean[0].numel()
        total = self.mean.new_zeros(K, self.mean.shape[0])
        for piece in self.pieces:
            total = total + piece.variance(curvature_scale, prior).to(total)
        return total.T.reshape(self.mean.shape)

    def covariance(self, curvature_scale: float, prior: float) -> Tensor:
        """``J Σ Jᵀ`` ``[B, K, K]`` over each sample's ``K = prod(out)`` output elements, flattened row-major."""
        B, K = self.mean.shape[0], self.mean[0].numel()
        total = self.mean.new_zeros(B, K, K)
        for piece in self.pieces:
            if piece.covariance is None:
                raise ValueError("this Linearisation holds no cross terms: linearise(..., covariance=True)")
            total = total + piece.covariance(curvature_scale, prior).to(total)
        return total


def _kronecker_piece(block: KroneckerBlock, tap: Tap, covariance: bool) -> Piece:
    a, g = block.rotated(tap.input(), tap.output_grads())  # rotated once: [B, S, in(+1)], [K, B, S, out]
    cross = (lambda Nc, tau: gradient_gram(a, g, 1.0 / block._eig_precision(Nc, tau))) if covariance else None
    if a.shape[1] == 1:  # M is an outer product: Σ_ij g̃²_i ã²_j / D_ij
        ga2, aa2 = g[:, :, 0] ** 2, a[:, 0] ** 2
        return Piece(lambda Nc, tau: torch.einsum("kbo,oi,bi->kb", ga2, 1.0 / block._eig_precision(Nc, tau), aa2),
                     cross)
    return Piece(lambda Nc, tau: squared_weighted_sum(a, g, 1.0 / block._eig_precision(Nc, tau)), cross)


def _diagonal_tap_piece(block: DiagonalBlock, tap: Tap, covariance: bool) -> Piece:
    """The tap's rule's share of ``J Σ Jᵀ``, weighted by the block's variances ``1 / (N·c·F + τ·ρ)``."""
    names, args = tap.names, (tap.module, tap.input(), tap.output_grads(), tuple(tap.names))
    piece = tap.rule.jacobian_piece(*args)
    cross = tap.rule.jacobian_covariance_piece(*args) if covariance else None

    def variances(Nc: float, tau: float) -> dict[str, Tensor]:
        return {role: 1.0 / block.precision_of(n, Nc, tau) for role, n in names.items()}
    return Piece(lambda Nc, tau: piece(variances(Nc, tau)),
                 None if cross is None else lambda Nc, tau: cross(variances(Nc, tau)))


def _lowrank_piece(block: LowRankBlock, grads: Tensor, covariance: bool) -> Piece:
    """From per-sample gradients ``[K, B, P]`` of every parameter: ``Σ_i a_i² / (N·λ_i + τ) + rest / τ``
    (:meth:`.lowrank.LowRankBlock.rotated`), in float64; the cross terms alike."""
    g = grads.double()
    a, rest = block.rotated(g)
    cross = None
    if covariance:
        gd = g if block.d is None else g * block.d
        rest_gram = weighted_gram(gd, torch.ones(gd.shape[-1], dtype=gd.dtype, device=gd.device)) \
            - weighted_gram(a, torch.ones(a.shape[-1], dtype=a.dtype, device=a.device))

        def cross(Nc: float, tau: float) -> Tensor:
            return (weighted_gram(a, 1.0 / (Nc * block.lam + tau)) + rest_gram / tau).to(grads)
    return Piece(lambda Nc, tau: ((a ** 2) @ (1.0 / (Nc * block.lam + tau)) + rest / tau).to(grads), cross)


def _gradient_piece(block: DiagonalBlock | FullBlock, names: list[str], grads: Tensor, covariance: bool) -> Piece:
    """From per-sample gradients ``[K, B, P]`` over ``names`` (flattened in that order)."""
    if isinstance(block, FullBlock):
        rows = grads.to(block.Q) @ block.Q

        def weights(Nc: float, tau: float) -> Tensor:
            return 1.0 / (Nc * block.lam + tau)
    else:
        rows = grads

        def weights(Nc: float, tau: float) -> Tensor:
            return torch.cat([(1.0 / block.precision_of(n, Nc, tau)).reshape(-1) for n in names])
    squares = rows ** 2
    return Piece(lambda Nc, tau: squares @ weights(Nc, tau),
                 (lambda Nc, tau: weighted_gram(rows, weights(Nc, tau))) if covariance else None)


def linearise(model: nn.Module, blocks: list[Block], names: list[str], inputs: Inputs,
              covariance: bool = False, differentiable: bool = False) -> Linearisation:
    """MAP outputs and the pieces of ``J Σ Jᵀ`` at ``inputs`` (model in eval mode, never written to); the cross
    terms only with ``covariance``; with ``differentiable`` the outputs and every piece keep their autograd graph
    to ``inputs`` (the taps' ``keep_graph``: the backward over the unit vectors runs with ``create_graph``)."""
    owner: dict[str, Block] = {n: b for b in blocks for n in b.names}
    full = [b for b in blocks if isinstance(b, (FullBlock, LowRankBlock))]
    tapped = set() if full else set(names)
    with attach(model, tapped, differentiable) as taps:
        output = taps.forward(model, inputs)
        B = batch_size(inputs)
        K = output[0].numel()
        eye = torch.eye(K, dtype=output.dtype, device=output.device).reshape(K, 1, *output.shape[1:])
        vectors = eye.expand(K, *output.shape)
        lin = Linearisation(output if differentiable else output.detach())
        covered: set[str] = set()
        if not full:
            taps.backward(output, vectors)
            for tap in taps.taps:
                if tap.bypassed:
                    continue
                if not tap.inputs:  # the op was not used: its parameters do not move the output
                    covered.update(tap.names.values())
                    continue
                block = owner[next(iter(tap.names.values()))]
                if isinstance(block, KroneckerBlock) and block.weight == tap.names.get("weight"):
                    lin.pieces.append(_kronecker_piece(block, tap, covariance))
                elif isinstance(block, DiagonalBlock):
                    lin.pieces.append(_diagonal_tap_piece(block, tap, covariance))
                else:
                    continue
                covered.update(tap.names.values())
        del output
        rest = [n for n in names if n not in covered]
        if rest:
            grads = fallback.per_sample_gradients(model, rest, inputs, vectors, differentiable)  # [K, B, P_rest]
            sizes = [dict(model.named_parameters())[n].numel() for n in rest]
            columns = dict(zip(rest, torch.arange(grads.shape[-1], device=grads.device).split(sizes)))
            for block in blocks:
                mine = [n for n in rest if owner[n] is block]
                if mine:
                    assert not isinstance(block, KroneckerBlock)  # every Kronecker layer is tapped
                    cols = torch.cat([columns[n] for n in mine])
                    if isinstance(block, LowRankBlock):
                        lin.pieces.append(_lowrank_piece(block, grads[..., cols], covariance))
                    else:
                        lin.pieces.append(_gradient_piece(block, mine, grads[..., cols], covariance))
    if lin.mean.shape[0] != B:
        raise ValueError(f"the model output has {lin.mean.shape[0]} samples for {B} inputs")
    return lin
