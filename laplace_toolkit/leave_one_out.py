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

A model that predicts its own noise (:class:`~laplace_toolkit.HeteroscedasticGaussianLikelihood`, or any
likelihood with ``learns_noise`` false, a diagonal output Fisher and ``working_residuals``) is the same linear
model with the likelihood's Laplace approximation in every output element: each row k of sample i has the target
``sqrt(Λ_k) (f_k(x_i; θ*) + r_k) `` with ``r = Λ⁻¹ ∂ log p(y_i | f)/∂f`` the working residual (for a mean and a
log-variance output ``(y − μ, (y − μ)² e^{−s} − 1)``), and noise s = n/N. The left-out rows' latent moments in the
units of the output,

    E[f_I | D_−i] = f_I(θ*) + r_I − Λ_I^{-1/2} e_I,      Var[f_k | D_−i] = ([K⁻¹]_II⁻¹ − s·I)_kk / Λ_k,

with ``e_I = [K⁻¹]_II⁻¹ (K⁻¹ z)_I``, go through the likelihood's ``glm_prediction`` (for the heteroscedastic one,
mean μ and variance ``Var μ + exp(E s + ½ Var s)``), and sample i scores ``log N(y_i; mean, total variance)`` per
target element: the linearised predictive of a test point, at a training point the fit did not see.

This is what ``tune(post, objective="loo")`` maximises: unlike the evidence it scores each training point by how
well the others predict it, which an interpolating MAP cannot game by explaining its error as noise.

**Leaving out clusters** (``folds``, ``objective="cluster_loo"``): the same closed form with the rows I of a whole
fold of samples at once, ``[K⁻¹]_II`` one ``m × m`` block per fold (m its rows), each sample scored by its own
``k × k`` block of the fold's conditional covariance, so the value is again ``Σ_i log p(y_i | D_−fold(i))`` per
sample. The folds are clusters of samples the kernel puts close together (:mod:`.kernel_folds`): a left-out
sample then has no near-twin left among the others, as a new input has none among the training data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from .curvature.lowrank import LinearisationPoint, LowRankBlock
from .gaussian import GaussianLikelihood
from .kernel_folds import kernel_folds

if TYPE_CHECKING:
    from .posterior import Posterior

__all__ = ["LeaveOneOut", "leave_one_out", "leave_one_out_unavailable"]


def leave_one_out_unavailable(post: "Posterior") -> str | None:
    """Why the leave-one-out likelihood cannot be computed for ``post``, or None when it can: it needs one
    ``"lowrank"`` block that kept its residuals, the ``"exact"`` Fisher, and a :class:`GaussianLikelihood` or a
    likelihood whose model predicts its noise, with ``working_residuals`` and a diagonal output Fisher."""
    blocks = post.blocks
    if len(blocks) != 1 or not isinstance(blocks[0], LowRankBlock):
        return f"it needs structure='lowrank' (the posterior's is {str(post.structure)!r})"
    if str(post.fisher) != "exact":
        return f"it needs fisher='exact' (the posterior's is {str(post.fisher)!r}), whose rows are the Jacobian's"
    name = type(post.likelihood).__name__
    gaussian = type(post.likelihood) is GaussianLikelihood
    if not gaussian and (post.likelihood.learns_noise or not hasattr(post.likelihood, "working_residuals")):
        return (f"it needs a GaussianLikelihood, or a likelihood whose model predicts its own noise and that "
                f"defines working_residuals (the posterior's is {name})")
    if blocks[0].residuals is None:
        return "the low-rank block holds no training residuals (a posterior saved by an older version, or each " \
               "output's noise combined)"
    if not gaussian and blocks[0].linearisation is None:
        return (f"the low-rank block holds no linearisation point for {name} (its output Fisher is not "
                f"diagonal, its samples' outputs differ in shape, or the posterior was saved by an older version)")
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
    density of y); ``point``: the block's :class:`~laplace_toolkit.curvature.lowrank.LinearisationPoint` where the
    likelihood is not a :class:`GaussianLikelihood` (the module docstring's second case), else None, and then
    ``residuals`` ``[n·k]``, the rows' whitened working residuals ``z − J̃ θ*``; ``folds``: the groups of samples
    left out together (index tensors, :func:`~laplace_toolkit.kernel_folds.kernel_folds`), None for one sample at a
    time, and ``fold_null``: per fold, ``(I − V_F V_Fᵀ)`` over its rows ``[m, m]`` (None where ``null`` is zero).
    """

    posterior: "Posterior"
    V: Tensor
    lam: Tensor
    Vz: Tensor
    z_null: Tensor
    null: Tensor
    log_whitening: float
    point: LinearisationPoint | None = None
    residuals: Tensor | None = None
    folds: list[Tensor] | None = None
    fold_null: list[Tensor] | None = None
    _squares: Tensor | None = field(default=None, repr=False)  # V², made on the first call with k = 1

    def log_likelihood(self, prior_precision: float, noise_scale: float, scale: float | None = None) -> float:
        """``Σ_i log p(y_i | D_−i)`` at τ, σ² and N (default the posterior's)."""
        return float(self.log_likelihoods([prior_precision], [noise_scale], scale)[0])

    def log_likelihoods(self, prior_precisions, noise_scales, scale: float | None = None) -> Tensor:
        """``Σ_i log p(y_i | D_−i)`` (with folds: ``D_−fold(i)``) at each pair ``(τ_j, σ²_j)`` ``[J]`` (N: default
        the posterior's), ``−inf`` where a covariance is not positive definite. With one output row per sample and
        no folds the J values share two matrix products, ``[J, r] @ [r, n]``; otherwise they are computed one by
        one."""
        post = self.posterior
        n, k, _ = self.V.shape
        N = post.scale if scale is None else scale
        taus = torch.as_tensor(prior_precisions, dtype=torch.float64, device=self.V.device).reshape(-1)
        s2 = torch.as_tensor(noise_scales, dtype=torch.float64, device=self.V.device).reshape(-1)
        s = torch.tensor([n / (N * post.likelihood.fisher_scale(float(v), post.fisher)) for v in s2.tolist()],
                         dtype=torch.float64, device=self.V.device)  # [J]: the tempered noise
        g = 1.0 / (n * self.lam[None] / taus[:, None] + s[:, None])  # [J, r]: K⁻¹ = V diag(g) Vᵀ + (I − V Vᵀ) / s
        if self.point is not None:
            return torch.stack([self._predicted(g[j], float(s[j]), float(s2[j])) for j in range(len(taus))])
        if k == 1 and self.folds is None:
            return self._one_row_per_sample(g, s, s2)
        return torch.stack([self._blocks(g[j], float(s[j]), float(s2[j])) for j in range(len(taus))])

    def _one_row_per_sample(self, g: Tensor, s: Tensor, s2: Tensor) -> Tensor:
        """:meth:`log_likelihoods` with k = 1: ``[K⁻¹]_ii`` and ``(K⁻¹ z)_i`` for every pair at once, ``[J, n]``."""
        if self._squares is None:
            self._squares = self.V[:, 0].square()  # [n, r], kept for the next call
        V = self.V[:, 0]
        alpha = (g * self.Vz) @ V.T + self.z_null[None, :, 0] / s[:, None]  # (K⁻¹ z)_i
        M = g @ self._squares.T + self.null[None, :, 0, 0] / s[:, None]  # [K⁻¹]_ii
        C = 1.0 / M  # Var[z_i | z_−i] with the noise s
        var = C + (s2 - s)[:, None]  # ... with its own noise σ²
        e = C * alpha
        n = self.V.shape[0]
        ll = -0.5 * (n * math.log(2 * math.pi) + torch.log(var).sum(1) + (e.square() / var).sum(1))
        ll = torch.where(((M > 0) & (var > 0)).all(1), ll, torch.full_like(ll, -math.inf))
        return torch.nan_to_num(ll, nan=-math.inf) + self.log_whitening

    def _blocks(self, g: Tensor, s: float, noise_scale: float) -> Tensor:
        """:meth:`log_likelihoods` at one pair with k rows per sample: k × k blocks of ``K⁻¹``."""
        n, k, _ = self.V.shape
        left = self._left_out(g, s)
        if left is None:
            return torch.tensor(-math.inf, dtype=torch.float64)
        e, C = left
        C = C + (noise_scale - s) * torch.eye(k, dtype=torch.float64, device=C.device)  # its own noise σ²
        L, info = torch.linalg.cholesky_ex(0.5 * (C + C.transpose(1, 2)))
        if bool((info != 0).any()):
            return torch.tensor(-math.inf, dtype=torch.float64)
        w = torch.linalg.solve_triangular(L, e[..., None], upper=False)[..., 0]
        logdet = 2.0 * torch.log(torch.diagonal(L, dim1=1, dim2=2)).sum()
        return (-0.5 * (n * k * math.log(2 * math.pi) + logdet + (w ** 2).sum())).cpu() + self.log_whitening


    def _left_out(self, g: Tensor, s: float) -> tuple[Tensor, Tensor] | None:
        """Per sample, ``e_I = [K⁻¹]_II⁻¹ (K⁻¹ z)_I`` ``[n, k]`` and ``[K⁻¹]_II⁻¹`` ``[n, k, k]`` (None where a block
        of ``K⁻¹`` is not positive definite); with folds, I the rows of the sample's whole fold and each sample's
        own ``k × k`` block of the fold's ``[K⁻¹]_II⁻¹``."""
        if self.folds is not None:
            return self._folds_left_out(g, s)
        alpha = torch.einsum("nkr,r->nk", self.V, g * self.Vz) + self.z_null / s
        M = torch.einsum("nkr,r,njr->nkj", self.V, g, self.V) + self.null / s  # [K⁻¹]_II
        L, info = torch.linalg.cholesky_ex(0.5 * (M + M.transpose(1, 2)))
        if bool((info != 0).any()):
            return None
        C = torch.cholesky_inverse(L)  # [n, k, k]: Cov[z_I | z_−I] with the noise s
        return torch.einsum("nkj,nj->nk", C, alpha), C

    def _folds_left_out(self, g: Tensor, s: float) -> tuple[Tensor, Tensor] | None:
        """:meth:`_left_out` one fold at a time: ``[K⁻¹]_FF = V_F diag(g) V_Fᵀ + (I − V_F V_Fᵀ) / s`` over the
        fold's m rows, ``O(m² r)``."""
        assert self.folds is not None
        n, k, r = self.V.shape
        e = torch.empty(n, k, dtype=torch.float64, device=self.V.device)
        C = torch.empty(n, k, k, dtype=torch.float64, device=self.V.device)
        gz = g * self.Vz
        for f, idx in enumerate(self.folds):
            Vf = self.V[idx].reshape(-1, r)  # [m, r]
            M = (Vf * g) @ Vf.T
            alpha = Vf @ gz
            if self.fold_null is not None:
                M = M + self.fold_null[f] / s
                alpha = alpha + self.z_null[idx].reshape(-1) / s
            L, info = torch.linalg.cholesky_ex(0.5 * (M + M.T))
            if int(info) != 0:
                return None
            # Cov[z_F | z_−F] = L⁻ᵀ L⁻¹ with the noise s: only e and each sample's own k × k block of it
            Linv = torch.linalg.solve_triangular(L, torch.eye(L.shape[0], dtype=L.dtype, device=L.device), upper=False)
            m = len(idx)
            e[idx] = (Linv.T @ (Linv @ alpha)).reshape(m, k)
            rows = Linv.reshape(-1, m, k)
            C[idx] = torch.einsum("rik,rij->ikj", rows, rows)
        return e, C

    def _predicted(self, g: Tensor, s: float, noise_scale: float) -> Tensor:
        """:meth:`log_likelihoods` at one pair for a likelihood with a :class:`LinearisationPoint`: each sample's
        left-out latent moments (module docstring) through ``likelihood.glm_prediction``, scored per element."""
        point, likelihood, residuals = self.point, self.posterior.likelihood, self.residuals
        assert point is not None and residuals is not None
        left = self._left_out(g, s)
        if left is None:
            return torch.tensor(-math.inf, dtype=torch.float64)
        e, C = left
        shape = (self.V.shape[0], *point.sample_shape)
        mean = (point.outputs + (residuals - e.reshape(-1)) / point.weights).reshape(shape)
        latent = (torch.diagonal(C, dim1=1, dim2=2) - s).clamp_min(0.0)  # ≥ 0 but for rounding
        variance = (latent.reshape(-1) / point.weights.square()).reshape(shape)
        noise = likelihood.noise_variance(noise_scale, torch.zeros(point.targets.shape[-1], dtype=torch.float64,
                                                                    device=mean.device))
        pred = likelihood.glm_prediction(mean, variance, noise)
        var = pred.total_variance
        if not bool((var > 0).all()):
            return torch.tensor(-math.inf, dtype=torch.float64)
        ll = -0.5 * (math.log(2 * math.pi) * var.numel() + torch.log(var).sum()
                     + ((point.targets - pred.mean).square() / var).sum())
        return torch.nan_to_num(ll, nan=-math.inf).cpu()


def leave_one_out(post: "Posterior", folds: int | None = None) -> LeaveOneOut:
    """The leave-one-out likelihood of ``post``'s training data as a function of (τ, σ², N); with ``folds``, the
    likelihood of each sample with its whole fold left out, ``folds`` clusters of samples the kernel puts close
    together (:func:`~laplace_toolkit.kernel_folds.kernel_folds`). ``ValueError`` when
    :func:`leave_one_out_unavailable` gives a reason. One pass over the rows, O(R·P·r), kept on the posterior
    (per ``folds``) until its block changes (new prior ratios)."""
    reason = leave_one_out_unavailable(post)
    if reason is not None:
        raise ValueError(f"the leave-one-out likelihood is not available: {reason}")
    block = post.blocks[0]
    assert isinstance(block, LowRankBlock) and block.residuals is not None
    cached = getattr(post, "_leave_one_out", None)  # (block, {folds: LeaveOneOut}): valid while the block is the same
    if cached is not None and cached[0] is block and folds in cached[1]:
        return cached[1][folds]
    n = post.num_train
    rows = block.U.double() if block.d is None else block.U.double() * block.d
    V = (rows @ block.W) * torch.rsqrt(block.lam)  # [R, r]: the Gram matrix's eigenvectors (U D)(U D)ᵀ = V λ Vᵀ
    theta = torch.cat([post.map_params[name].reshape(-1) for name in block.names]).to(block.U).double()
    z = block.residuals.double() + (block.U.double() @ theta) * math.sqrt(n)  # Λ^{1/2}(y − f) + J̃ θ*
    k = z.numel() // n
    point = None if type(post.likelihood) is GaussianLikelihood else block.linearisation
    if point is None:
        assert isinstance(post.likelihood, GaussianLikelihood)
        ratios = post.likelihood.ratios(post.residual_variance)  # λ_d [D], the rows of a sample cycle through them
        log_whitening = 0.5 * n * float(torch.log(ratios).repeat(k // ratios.numel() + 1)[:k].sum())
    else:
        log_whitening = 0.0  # the densities are computed in the units of y
    Vz = V.T @ z
    Vb = V.reshape(n, k, -1)
    if V.shape[1] == V.shape[0]:  # V is square and orthogonal: nothing lies outside its span
        z_null = torch.zeros(n, k, dtype=torch.float64, device=V.device)
        null = torch.zeros(n, k, k, dtype=torch.float64, device=V.device)
    else:
        z_null = (z - V @ Vz).reshape(n, k)
        null = torch.eye(k, dtype=torch.float64, device=V.device) - torch.einsum("nkr,njr->nkj", Vb, Vb)
    groups = fold_null = None
    if folds is not None:
        groups = kernel_folds(Vb, block.lam, folds)
        if V.shape[1] != V.shape[0]:
            fold_null = [torch.eye(len(i) * k, dtype=torch.float64, device=V.device)
                         - Vb[i].reshape(len(i) * k, -1) @ Vb[i].reshape(len(i) * k, -1).T for i in groups]
    loo = LeaveOneOut(post, Vb, block.lam, Vz, z_null, null, log_whitening, point,
                      None if point is None else block.residuals.double(), groups, fold_null)
    store = cached[1] if cached is not None and cached[0] is block else {}
    store[folds] = loo
    setattr(post, "_leave_one_out", (block, store))  # noqa: B010 (a cache the posterior class does not declare)
    return loo
