"""KFAC with eigenvalue correction (EKFAC; George et al., 2018): KFAC's eigenbasis, the Fisher's own eigenvalues.

KFAC approximates a layer's Fisher by ``G ⊗ A = (Q_G ⊗ Q_A) diag(λ_G ⊗ λ_A) (Q_G ⊗ Q_A)ᵀ``. EKFAC keeps the basis
and replaces the eigenvalues ``λ_G λ_Aᵀ`` by the Fisher's exact second moments in it,

    ``Λ_ij = mean_n Σ_k w_k (Q_Gᵀ ĝ_nk Q_A)²_ij``,  ``ĝ_nk = Σ_s g_nks ã_nsᵀ``  (``[out, in(+1)]``),

the diagonal of ``(Q_G ⊗ Q_A)ᵀ F (Q_G ⊗ Q_A)``: of all matrices diagonal in that basis, the one closest to the
layer's Fisher ``F`` in Frobenius norm (so never farther than KFAC's). ``ĝ_nk`` is the per-sample gradient of
``[W, b]`` for the backward vector ``v_k`` with weight ``w_k`` (notation of :mod:`.kernels`), summed over the
positions ``s`` that share the weight (image locations, time steps, attention positions) as the Fisher requires;
the taps record ``ã`` and ``g`` at every position, so ``Λ`` is exact for every layer that has Kronecker factors
(Linear, Conv2d, the LSTM / GRU and attention maps, a registered linear rule).

The eigenbases come from the Kronecker factors, so ``Λ`` takes a second pass over the data once they are known
(:class:`EigenvalueAccumulator`): one forward and one backward per batch, nothing stored per sample. Every other
parameter keeps KFAC's diagonal.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from .blocks import Block, KroneckerBlock
from .layers.linear import linear_squared
from .taps import TapSet


class EigenCorrectedBlock(KroneckerBlock):
    """A Kronecker-factored layer whose eigenvalues are corrected: precision ``(Q_G⊗Q_A) diag(N·Λ + τ) (Q_G⊗Q_A)ᵀ``.

    ``eigenvalues`` ``Λ`` ``[out, in(+1)]`` replaces ``λ_G λ_Aᵀ``; everything a :class:`KroneckerBlock` answers
    (variance, samples, ``J Σ Jᵀ``, ``log det``) follows in the same eigenbasis. Build it with
    :meth:`from_kronecker`.
    """

    eigenvalues: Tensor

    @classmethod
    def from_kronecker(cls, block: KroneckerBlock, eigenvalues: Tensor) -> "EigenCorrectedBlock":
        """``block``'s factors and eigenbases with ``eigenvalues`` ``[out, in(+1)]`` (no new eigendecomposition)."""
        expected = (block.Q_G.shape[0], block.Q_A.shape[0])
        if tuple(eigenvalues.shape) != expected:
            raise ValueError(f"eigenvalues of layer '{block.label}' have shape {tuple(eigenvalues.shape)}, expected "
                             f"{expected} (out, in(+1))")
        return cls.from_state({**block.state_dict(), "eigenvalues": eigenvalues})

    def _eig_precision(self, scale: float, prior: float) -> Tensor:
        """``N·Λ + τ·ρ`` ``[out, in(+1)]`` (ρ the layer's prior ratio)."""
        return scale * self.eigenvalues + prior * self.prior_ratio

    def log_det_layer_prior(self, scale: Tensor, priors: dict[str, Tensor]) -> Tensor:
        """``log det(N·Λ + τ_l)``, τ_l the weight's (the bias shares its layer's)."""
        return torch.log(scale * self.eigenvalues.double() + priors[self.weight]).sum()

    def fisher_diagonal(self) -> dict[str, Tensor]:
        """Diagonal of ``(Q_G⊗Q_A) diag(Λ) (Q_G⊗Q_A)ᵀ``: ``(Q_G∘Q_G) Λ (Q_A∘Q_A)ᵀ``."""
        return self._split((self.Q_G ** 2) @ self.eigenvalues @ (self.Q_A ** 2).T)

    def state_dict(self) -> dict:
        """The Kronecker block's state and the corrected eigenvalues ``[out, in]``."""
        return {**super().state_dict(), "kind": "ekfac", "eigenvalues": self.eigenvalues}

    @classmethod
    def from_state(cls, s: dict) -> "EigenCorrectedBlock":
        """Rebuild from :meth:`state_dict` without a new eigendecomposition."""
        block = super().from_state(s)
        assert isinstance(block, EigenCorrectedBlock)
        block.eigenvalues = s["eigenvalues"]
        return block


class EigenvalueAccumulator:
    """EKFAC's second pass: ``Σ_n Σ_k w_k (Q_Gᵀ ĝ_nk Q_A)²`` for every Kronecker block of the first pass.

    ``blocks`` are the first pass's blocks, ``taps`` the attached taps (the same as in the first pass). The
    interface is the other accumulators' (:mod:`.accumulators`); nothing goes through ``torch.func``.
    """

    def __init__(self, blocks: list[Block], taps: TapSet):
        self.first = blocks
        kron = {b.weight: b for b in blocks if isinstance(b, KroneckerBlock)}
        self.layers = [(t, kron[t.names["weight"]]) for t in taps.taps if t.kfac and t.names["weight"] in kron]
        self.sums = {b.weight: b.Q_G.new_zeros(b.Q_G.shape[0], b.Q_A.shape[0]) for b in kron.values()}

    def add_taps(self, taps: TapSet, output: Tensor, vectors: Tensor, ws: Sequence[float]) -> None:
        """One batch: ``Σ_k w_k Σ_n (Q_Gᵀ ĝ_nk Q_A)²`` of every Kronecker layer, from the taps' rotated inputs and
        output gradients."""
        taps.backward(output, vectors)
        for tap, block in self.layers:
            if tap.inputs and not tap.bypassed:
                a, g = block.rotated(tap.input(), tap.output_grads())
                linear_squared(a, g, ws, self.sums[block.weight], None)  # Σ_k w_k Σ_n (Σ_s g̃_s ã_sᵀ)²

    def add_rest(self, *args: object) -> None:
        """Nothing: the parameters outside the Kronecker blocks keep the first pass's diagonal."""
        pass  # the diagonal parameters keep the first pass's curvature

    def all_reduce(self) -> None:
        """Sum the corrected eigenvalue sums over the ranks of ``torch.distributed``."""
        for t in self.sums.values():
            torch.distributed.all_reduce(t)

    def blocks(self, count: int) -> list[Block]:
        """The first pass's blocks, each Kronecker block replaced by its :class:`EigenCorrectedBlock`."""
        out: list[Block] = []
        for b in self.first:
            if not isinstance(b, KroneckerBlock):
                out.append(b)
                continue
            lam = self.sums[b.weight] / count
            if not torch.isfinite(lam).all():
                raise FloatingPointError(f"the corrected eigenvalues of layer '{b.label}' contain NaN or inf "
                                         "(are the inputs finite?)")
            out.append(EigenCorrectedBlock.from_kronecker(b, lam))
        return out
