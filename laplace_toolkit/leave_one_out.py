"""The exact leave-one-out likelihood of the training data under the linearised network, from a low-rank posterior.

With the exact Fisher of a Gaussian likelihood, the posterior is that of the linear model
``z = J̃ θ + ε`` in whitened coordinates: ``J̃`` ``[R, P]`` the Jacobian rows ``Λ^{1/2} ∂f/∂θ`` at θ*,
``z = Λ^{1/2}(y − f(x; θ*)) + J̃ θ*`` its targets, the prior ``θ ~ N(0, D²/τ)`` (``D = diag(ρ^{-1/2})``, the
per-layer ratios) and the noise ``ε ~ N(0, s·I)`` with ``s = n / (N·c(σ²))`` (``s = σ²`` at N = n). As a
Gaussian process its kernel is ``K = J̃ D² J̃ᵀ / τ + s·I``, and leaving sample i (its rows I) out gives the
closed form (Rasmussen & Williams 2006, §5.4.2)

    z_I − E[z_I | z_−I] = [K⁻¹]_II⁻¹ (K⁻¹ z)_I,      Cov[z_I | z_−I] = [K⁻¹]_II⁻¹,

the second with the tempered noise s, replaced by σ² for the held-out prediction. ``"lowrank"`` keeps the rows
``U = J̃ / sqrt(n)`` with their residuals, and its eigenpairs give ``K⁻¹`` for every (τ, σ²) in O(R·r)
(R rows, r their rank). The value is ``Σ_i log p(y_i | D_−i)`` in the units of y.

This is what ``tune(post, objective="loo")`` maximises: unlike the evidence it scores each training point by how
well the others predict it, which an interpolating MAP cannot game by explaining its error as noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from .curvature.lowrank import LowRankBlock
from .gaussian import GaussianLikelihood

if TYPE_CHECKING:
    from .posterior import Posterior

__all__ = ["LeaveOneOut", "leave_one_out", "leave_one_out_unavailable"]


def leave_one_out_unavailable(post: "Posterior") -> str | None:
    """Why the leave-one-out likelihood cannot be computed for ``post``, or None when it can: it needs one
    ``"lowrank"`` block that kept its residuals, the ``"exact"`` Fisher and a :class:`GaussianLikelihood`."""
    blocks = post.blocks
    if len(blocks) != 1 or not isinstance(blocks[0], LowRankBlock):
        return f"it needs structure='lowrank' (the posterior's is {post.structure!r})"
    if blocks[0].residuals is None:
        return "the low-rank block holds no training residuals (a posterior saved by an older version, or each " \
               "output's noise combined)"
    if str(post.fisher) != "exact":
        return f"it needs fisher='exact' (the posterior's is {str(post.fisher)!r}), whose rows are the Jacobian's"
    if type(post.likelihood) is not GaussianLikelihood:
        return f"it needs a GaussianLikelihood (the posterior's is {type(post.likelihood).__name__})"
    if blocks[0].U.shape[0] % post.num_train:
        return f"its {blocks[0].U.shape[0]} rows are not a whole number per sample of {post.num_train}"
    return None


@dataclass
class LeaveOneOut:
    """The parts of ``K⁻¹`` that do not depend on (τ, σ², N): ``K = n·V diag(λ) Vᵀ / τ + s·I``.

    ``V`` ``[n, k, r]``: the eigenvectors of the rows' Gram matrix per sample (k rows each); ``lam`` ``[r]``;
    ``Vz`` ``[r]``: the targets' coordinates; ``z_null`` ``[n, k]`` and ``null`` ``[n, k, k]``: the targets' part
    outside V's span, ``(I − V Vᵀ) z``, and the blocks of that projector (zero when V spans every row, so that
    ``K⁻¹`` never subtracts terms of order 1/s); ``log_whitening``: ``½ Σ_rows log Λ_row`` (whitened density →
    density of y).
    """

    posterior: "Posterior"
    V: Tensor
    lam: Tensor
    Vz: Tensor
    z_null: Tensor
    null: Tensor
    log_whitening: float

    def log_likelihood(self, prior_precision: float, noise_scale: float, scale: float | None = None) -> float:
        """``Σ_i log p(y_i | D_−i)`` at τ, σ² and N (default the posterior's)."""
        post = self.posterior
        n, k, _ = self.V.shape
        N = post.scale if scale is None else scale
        s = n / (N * post.likelihood.fisher_scale(noise_scale, post.fisher))
        g = 1.0 / (n * self.lam / prior_precision + s)  # K⁻¹ = V diag(g) Vᵀ + (I − V Vᵀ) / s
        alpha = torch.einsum("nkr,r->nk", self.V, g * self.Vz) + self.z_null / s
        M = torch.einsum("nkr,r,njr->nkj", self.V, g, self.V) + self.null / s  # [K⁻¹]_II
        L, info = torch.linalg.cholesky_ex(0.5 * (M + M.transpose(1, 2)))
        if bool((info != 0).any()):
            return -math.inf
        C = torch.cholesky_inverse(L)  # [n, k, k]: Cov[z_I | z_−I] with the noise s
        e = torch.einsum("nkj,nj->nk", C, alpha)
        C = C + (noise_scale - s) * torch.eye(k, dtype=torch.float64, device=C.device)  # its own noise σ²
        L, info = torch.linalg.cholesky_ex(0.5 * (C + C.transpose(1, 2)))
        if bool((info != 0).any()):
            return -math.inf
        w = torch.linalg.solve_triangular(L, e[..., None], upper=False)[..., 0]
        logdet = 2.0 * torch.log(torch.diagonal(L, dim1=1, dim2=2)).sum()
        return float(-0.5 * (n * k * math.log(2 * math.pi) + logdet + (w ** 2).sum())) + self.log_whitening


def leave_one_out(post: "Posterior") -> LeaveOneOut:
    """The leave-one-out likelihood of ``post``'s training data as a function of (τ, σ², N); ``ValueError`` when
    :func:`leave_one_out_unavailable` gives a reason. One pass over the rows, O(R·P·r), kept on the posterior
    until its block changes (new prior ratios)."""
    reason = leave_one_out_unavailable(post)
    if reason is not None:
        raise ValueError(f"the leave-one-out likelihood is not available: {reason}")
    block = post.blocks[0]
    assert isinstance(block, LowRankBlock) and block.residuals is not None
    cached = getattr(post, "_leave_one_out", None)  # (block, LeaveOneOut): valid while the block is the same
    if cached is not None and cached[0] is block:
        return cached[1]
    n = post.num_train
    rows = block.U.double() if block.d is None else block.U.double() * block.d
    V = (rows @ block.W) * torch.rsqrt(block.lam)  # [R, r]: the Gram matrix's eigenvectors (U D)(U D)ᵀ = V λ Vᵀ
    theta = torch.cat([post.map_params[name].reshape(-1) for name in block.names]).to(block.U).double()
    z = block.residuals.double() + (block.U.double() @ theta) * math.sqrt(n)  # Λ^{1/2}(y − f) + J̃ θ*
    k = z.numel() // n
    assert isinstance(post.likelihood, GaussianLikelihood)
    ratios = post.likelihood.ratios(post.residual_variance)  # λ_d [D], the rows of a sample cycle through them
    log_whitening = 0.5 * n * float(torch.log(ratios).repeat(k // ratios.numel() + 1)[:k].sum())
    Vz = V.T @ z
    Vb = V.reshape(n, k, -1)
    if V.shape[1] == V.shape[0]:  # V is square and orthogonal: nothing lies outside its span
        z_null = torch.zeros(n, k, dtype=torch.float64, device=V.device)
        null = torch.zeros(n, k, k, dtype=torch.float64, device=V.device)
    else:
        z_null = (z - V @ Vz).reshape(n, k)
        null = torch.eye(k, dtype=torch.float64, device=V.device) - torch.einsum("nkr,njr->nkj", Vb, Vb)
    loo = LeaveOneOut(post, Vb, block.lam, Vz, z_null, null, log_whitening)
    setattr(post, "_leave_one_out", (block, loo))  # noqa: B010 (a cache the posterior class does not declare)
    return loo
