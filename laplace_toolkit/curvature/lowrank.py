"""``structure="lowrank"``: the dense Fisher kept as its per-sample gradient rows, for any number of parameters.

The Fisher of every structure is ``F = mean_n Σ_k w_k ĝ_nk ĝ_nkᵀ`` (:mod:`.accumulators`). Stacking the R rows
``u = sqrt(w_k / n) ĝ_nk`` gives ``F = Uᵀ U`` with ``U`` ``[R, P]``, of rank at most R (samples × backward
vectors). Where R is below P — an over-parameterised network on a few hundred points — the R × R Gram
matrix ``U Uᵀ = V diag(λ) Vᵀ`` gives F's non-zero eigenpairs ``(λ, W = Uᵀ V λ^{-1/2})`` in O(R²P) (where R > P,
``Uᵀ U`` itself, as ``"full"`` does), and with them the full posterior exactly:

    Σ = (N·F + τI)⁻¹ = W diag(1 / (N·λ + τ)) Wᵀ + (I − W Wᵀ) / τ,
    log det(N·F + τI) = Σ_i log(N·λ_i + τ) + (P − r) log τ.

So this is ``"full"`` past its parameter limit, in memory R·P instead of P². With prior ratios ``R = diag(ρ)``
the same holds for ``D F D`` with ``D = diag(ρ^{-1/2})`` (rows ``U D``) and ``Σ = D Σ̃ D``.

The rows are sample-major (the K rows of sample i are rows ``iK … iK + K − 1``), and each keeps the training
residual it was computed at, ``sqrt(w_k) v_nkᵀ r_n`` with ``r`` the likelihood's working residual
``Λ⁻¹ ∂ log p(y | f)/∂f`` at θ* (``y − f`` for a Gaussian): with the exact Fisher these are the whitened Jacobian
rows and residuals of the linearised network. Where the output Fisher is diagonal (each backward vector one
output element), :class:`LinearisationPoint` keeps what turns them back into the units of y. Together they are
all the leave-one-out likelihood of :mod:`laplace_toolkit.leave_one_out` needs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor, nn

from ..batches import Inputs
from . import fallback
from .taps import TapSet

#: ``structure="lowrank"`` holds at most this many gradient rows (an R × R float64 eigendecomposition)
LOWRANK_MAX_ROWS = 8192
#: ... and at most this many row elements R·P (256 MB in float32, the memory of ``"full"``'s largest Fisher)
LOWRANK_MAX_ELEMENTS = 8192 * 8192
#: eigenvalues of the Gram matrix below this fraction of the largest are F's null space
RELATIVE_RANK_TOLERANCE = 1e-10


class RowLimitError(ValueError):
    """The data give more gradient rows than :data:`LOWRANK_MAX_ROWS` or :data:`LOWRANK_MAX_ELEMENTS` allow."""


def thin_eigenpairs(U: Tensor) -> tuple[Tensor, Tensor]:
    """The non-zero eigenpairs of ``Uᵀ U``: ``λ`` ``[r]``, ``W`` ``[P, r]`` with orthonormal columns, both float64;
    ``U`` ``[R, P]``. From the R × R Gram matrix ``U Uᵀ = V diag(λ) Vᵀ`` (``W = Uᵀ V λ^{-1/2}``) when R ≤ P, else
    from ``Uᵀ U`` itself: O(min(R, P)³)."""
    U64 = U.double()
    gram = U64.shape[0] <= U64.shape[1]
    lam, V = torch.linalg.eigh(U64 @ U64.T if gram else U64.T @ U64)
    keep = lam > RELATIVE_RANK_TOLERANCE * lam.max().clamp_min(torch.finfo(torch.float64).tiny)
    lam, V = lam[keep], V[:, keep]
    return (lam, (U64.T @ V) * torch.rsqrt(lam)) if gram else (lam, V)


@dataclass
class LinearisationPoint:
    """Where each gradient row of a diagonal output Fisher was taken, in the units of the output: ``outputs``
    ``[R]`` the MAP's output element ``f_k(x_n; θ*)`` of each row, ``weights`` ``[R]`` the row's whitening
    ``sqrt(w_k Λ_k)`` (row = weight · ``∂f_k/∂θ``), ``targets`` ``[n, *target]`` the training targets, and
    ``sample_shape`` the shape of one sample's output. Rows are sample-major, as the block's."""

    outputs: Tensor
    weights: Tensor
    targets: Tensor
    sample_shape: tuple[int, ...]

    def state_dict(self) -> dict:
        """The MAP's outputs, weights and targets per row, for
        :func:`~laplace_toolkit.persistence.save_posterior`."""
        return {"outputs": self.outputs, "weights": self.weights, "targets": self.targets,
                "sample_shape": list(self.sample_shape)}

    @classmethod
    def from_state(cls, s: dict) -> "LinearisationPoint":
        return cls(s["outputs"], s["weights"], s["targets"], tuple(s["sample_shape"]))


class LowRankBlock:
    """Every Bayesian parameter in one Fisher ``F = Uᵀ U`` held as its rows ``U`` ``[R, P]`` (the concatenated
    flattened parameters), with its non-zero eigenpairs ``(λ, W)``: the full posterior in O(R·P) memory."""

    def __init__(self, names: list[str], shapes: list[torch.Size], U: Tensor,
                 eig: tuple[Tensor, Tensor] | None = None, ratio_root: Tensor | None = None,
                 residuals: Tensor | None = None, linearisation: LinearisationPoint | None = None):
        self._names = list(names)
        self.shapes = [torch.Size(s) for s in shapes]
        self.U = U
        self.residuals = residuals  # [R]: each row's training residual (module docstring), None when unknown
        self.linearisation = linearisation  # None when the output Fisher is not diagonal, or unknown
        self.d = ratio_root  # ρ^{-1/2} [P] float64, None without prior ratios
        if eig is None:
            eig = thin_eigenpairs(U if ratio_root is None else U.double() * ratio_root)
        self.lam, self.W = eig  # float64
        self.base_eig = eig if ratio_root is None else None

    @property
    def names(self) -> list[str]:
        return list(self._names)

    @property
    def num_params(self) -> int:
        return self.U.shape[1]

    @property
    def rank(self) -> int:
        return self.lam.numel()

    def _split(self, flat: Tensor) -> dict[str, Tensor]:
        """``[..., P]`` → {name: [..., *shape]} in the rows' dtype."""
        out, start = {}, 0
        lead = flat.shape[:-1]
        flat = flat.to(self.U.dtype)
        for n, s in zip(self._names, self.shapes):
            k = s.numel()
            out[n] = flat[..., start:start + k].reshape(*lead, *s)
            start += k
        return out

    def flat(self, d: dict[str, Tensor]) -> Tensor:
        """{name: [C, *shape]} → ``[C, P]`` float64."""
        return torch.cat([d[n].reshape(d[n].shape[0], -1) for n in self._names], dim=1).double()

    def rotated(self, rows: Tensor) -> tuple[Tensor, Tensor]:
        """For Jacobian rows ``[..., P]`` (float64): their coordinates ``(J D) W`` ``[..., r]`` and what lies
        outside W's span, ``‖J D‖² − ‖(J D) W‖²`` ``[...]``: ``J Σ Jᵀ = Σ_i a_i² / (N·λ_i + τ) + rest / τ``."""
        if self.d is not None:
            rows = rows * self.d
        a = rows @ self.W
        return a, ((rows ** 2).sum(-1) - (a ** 2).sum(-1)).clamp_min(0.0)

    def fisher_diagonal(self) -> dict[str, Tensor]:
        """``{name: diag(UᵀU)}``, the column sums of ``U²`` split into the parameters' shapes."""
        return self._split((self.U.double() ** 2).sum(0))

    def variance(self, scale: float, prior: float) -> dict[str, Tensor]:
        """``diag Σ = D² [(W∘W) (1 / (N·λ + τ)) + (1 − Σ_i W_pi²) / τ]``."""
        w2 = self.W ** 2
        v = w2 @ (1.0 / (scale * self.lam + prior)) + (1.0 - w2.sum(1)).clamp_min(0.0) / prior
        return self._split(v if self.d is None else v * self.d ** 2)

    def noise(self, n: int, generator: torch.Generator) -> dict[str, Tensor]:
        """Standard-normal draws ``[n, P]`` over the block's flattened parameters."""
        return {"__lowrank__": torch.randn((n, self.num_params), generator=generator, dtype=self.U.dtype
                                           ).to(self.U.device)}

    def scale_noise(self, z: dict[str, Tensor], scale: float, prior: float) -> dict[str, Tensor]:
        """``Δθ = D [W (a ⊘ sqrt(N·λ + τ)) + (z − W a) / sqrt(τ)]``, ``a = Wᵀ z``: a draw from ``N(0, Σ)``."""
        z64 = z["__lowrank__"].double()
        a = z64 @ self.W
        out = (a * torch.rsqrt(scale * self.lam + prior)) @ self.W.T + (z64 - a @ self.W.T) / prior ** 0.5
        return self._split(out if self.d is None else out * self.d)

    def jacobian_variance(self, jac: dict[str, Tensor], scale: float, prior: float) -> Tensor:
        """``J Σ Jᵀ`` for rows ``jac`` ({name: [C, *shape]}) → [C]."""
        a, rest = self.rotated(self.flat(jac))
        return ((a ** 2) @ (1.0 / (scale * self.lam + prior)) + rest / prior).to(next(iter(jac.values())))

    def log_det_precision(self, scale: float, prior: float) -> Tensor:
        """``Σ_i log(N·λ_i + τ) + (P − r) log τ`` (``+ Σ_p log ρ_p`` with prior ratios)."""
        lam = torch.as_tensor(scale, dtype=torch.float64) * self.lam + prior
        prior_t = torch.as_tensor(prior, dtype=torch.float64)
        out = torch.log(lam).sum() + (self.num_params - self.rank) * torch.log(prior_t)
        return out if self.d is None else out - 2.0 * torch.log(self.d).sum()

    def log_det_layer_prior(self, scale: Tensor, priors: dict[str, Tensor]) -> Tensor:
        """``log det(N·Uᵀ U + T) = Σ_p log t_p + log det(I + N·U T⁻¹ Uᵀ)``, ``T = diag(τ_p)``: one float64
        Cholesky factor per call of the smaller of that R × R matrix and the P × P ``N·Uᵀ U + T``,
        O(min(R, P)²·max(R, P)) (differentiable)."""
        t = torch.cat([priors[n].expand(s.numel()) for n, s in zip(self._names, self.shapes)]).double()
        U = self.U.double()
        if U.shape[0] > U.shape[1]:
            M, rest = scale * U.T @ U + torch.diag(t), torch.zeros((), dtype=torch.float64, device=U.device)
        else:
            M = scale * (U / t) @ U.T + torch.eye(U.shape[0], dtype=torch.float64, device=U.device)
            rest = torch.log(t).sum()
        L, info = torch.linalg.cholesky_ex(0.5 * (M + M.T))
        if int(info) != 0:
            raise FloatingPointError(f"log det(N·Uᵀ U + T): Cholesky failed at column {int(info)}")
        return rest + 2.0 * torch.log(torch.diagonal(L)).sum()

    def with_prior_ratios(self, ratios: dict[str, float]) -> "LowRankBlock":
        """This block with the precision ``N·F + τ·diag(ρ)``, ρ per parameter name: the eigenpairs of the rows
        ``U D``, O(R²P)."""
        rho = torch.cat([torch.full((s.numel(),), float(ratios[n]), dtype=torch.float64)
                         for n, s in zip(self._names, self.shapes)]).to(self.U.device)
        block = LowRankBlock(self._names, self.shapes, self.U, ratio_root=torch.rsqrt(rho), residuals=self.residuals,
                             linearisation=self.linearisation)
        block.base_eig = self.base_eig
        return block

    def state_dict(self) -> dict:
        """``U``, its thin eigendecomposition, the residuals and the linearisation point."""
        base = self.base_eig if self.base_eig is not None else thin_eigenpairs(self.U)
        return {"kind": "lowrank", "names": list(self._names), "shapes": [list(s) for s in self.shapes],
                "U": self.U, "lam": base[0], "W": base[1], "residuals": self.residuals,
                "linearisation": None if self.linearisation is None else self.linearisation.state_dict()}

    @classmethod
    def from_state(cls, s: dict) -> "LowRankBlock":
        """Rebuild from :meth:`state_dict` without a new eigendecomposition."""
        point = s.get("linearisation")
        return cls(s["names"], s["shapes"], s["U"], (s["lam"], s["W"]), residuals=s.get("residuals"),
                   linearisation=None if point is None else LinearisationPoint.from_state(point))


class RowAccumulator:
    """The rows ``sqrt(w_k) ĝ_nk`` of every sample and backward vector, sample-major, from ``torch.func``
    per-sample gradients over all Bayesian parameters (flattened in the order of ``names``); divided by
    ``sqrt(n)`` at the end. :meth:`add_residuals` keeps each row's training residual beside it, and where each
    backward vector is one output element, the :class:`LinearisationPoint`."""

    def __init__(self, model: nn.Module, names: list[str], taps: TapSet):
        params = dict(model.named_parameters())
        self.model, self.names = model, names
        self.shapes = [params[n].shape for n in names]
        self.total = sum(s.numel() for s in self.shapes)
        self.rows: list[Tensor] = []
        self.residuals: list[Tensor] = []
        self.points: list[tuple[Tensor, Tensor, Tensor]] | None = []  # (outputs, weights, targets) per batch
        self.sample_shape: tuple[int, ...] = ()
        self.count = 0

    def add_taps(self, taps: TapSet, output: Tensor, vectors: Tensor, ws: Sequence[float]) -> None:
        """Nothing: the rows come from ``torch.func`` in :meth:`add_rest`."""
        pass  # every gradient comes from torch.func, after the forward graph is freed

    def add_rest(self, taps: TapSet, inputs: Inputs, vectors: Tensor, ws: Sequence[float]) -> None:
        """Append the rows ``sqrt(w_k) ĝ_nk`` ``[B·K, P]`` of one batch (refused past :data:`LOWRANK_MAX_ROWS` rows
        or :data:`LOWRANK_MAX_ELEMENTS` elements)."""
        new = vectors.shape[0] * vectors.shape[1]  # backward vectors × samples, checked before they are computed
        if self.count + new > LOWRANK_MAX_ROWS or (self.count + new) * self.total > LOWRANK_MAX_ELEMENTS:
            raise RowLimitError(
                f"structure='lowrank' holds one gradient row of {self.total} parameters per sample and backward "
                f"vector; this data gives more than {self.count + new} rows, past its limits of "
                f"{LOWRANK_MAX_ROWS} rows and {LOWRANK_MAX_ELEMENTS} row elements. Use fisher='mc' (one row per "
                f"sample), structure='kfac', or fewer parameters with subset=")
        self.count += new
        wt = torch.tensor(ws, dtype=vectors.dtype, device=vectors.device)
        g = fallback.per_sample_gradients(self.model, self.names, inputs, vectors)  # [K, B, P]
        self.rows.append((g * wt.sqrt().view(-1, 1, 1)).transpose(0, 1).reshape(-1, g.shape[-1]).detach())

    def add_residuals(self, vectors: Tensor, residual: Tensor, ws: Sequence[float], output: Tensor | None = None,
                      targets: Tensor | None = None) -> None:
        """Each row's ``sqrt(w_k) v_nkᵀ r_n`` for ``vectors`` ``[K, B, *out]`` and the working residuals ``r``
        ``[B, *out]``, in the order of the rows (none when ``r`` is not shaped like the output); with the batch's
        ``output`` ``[B, *out]`` and ``targets``, and every vector one output element, also the rows'
        :class:`LinearisationPoint` parts."""
        if residual.shape != vectors.shape[1:]:
            return
        K, B = vectors.shape[:2]
        wt = torch.tensor(ws, dtype=vectors.dtype, device=vectors.device).sqrt()[:, None]  # [K, 1]
        per_row = (vectors * residual.to(vectors)[None]).reshape(K, B, -1).sum(-1) * wt  # [K, B]
        self.residuals.append(per_row.T.reshape(-1).detach())
        picks = (vectors != 0).reshape(K, B, -1)  # [K, B, elements]
        if (output is None or targets is None or self.points is None or not bool((picks.sum(-1) == 1).all())
                or (self.points and tuple(output.shape[1:]) != self.sample_shape)):
            self.points = None  # the output Fisher is not diagonal, the samples' shapes differ, or no point given
            return
        outputs = (picks * output.detach().to(vectors).reshape(B, -1)[None]).sum(-1)  # [K, B]: f_k at θ*
        weights = vectors.abs().reshape(K, B, -1).sum(-1) * wt  # [K, B]: sqrt(w_k Λ_k)
        self.points.append((outputs.T.reshape(-1).double(), weights.T.reshape(-1).double(),
                            targets.detach().double()))
        self.sample_shape = tuple(output.shape[1:])

    def all_reduce(self) -> None:
        """Refused: the rows differ per rank and are not gathered."""
        raise NotImplementedError("structure='lowrank' under torch.distributed: its rows differ per rank and are "
                                  "not gathered; use structure='full' or 'kfac' there")

    def blocks(self, count: int) -> list[LowRankBlock]:
        """One :class:`LowRankBlock` of ``U = rows / sqrt(count)``, with the residuals and linearisation point when
        every batch gave them."""
        U = torch.cat(self.rows) / count ** 0.5
        if not torch.isfinite(U).all():
            raise FloatingPointError("the Fisher's gradient rows contain NaN or inf")
        residuals = torch.cat(self.residuals) if len(self.residuals) == len(self.rows) else None
        point = None
        if residuals is not None and self.points is not None and len(self.points) == len(self.rows):
            outputs, weights, targets = (torch.cat(parts) for parts in zip(*self.points))
            point = LinearisationPoint(outputs, weights, targets, self.sample_shape)
        return [LowRankBlock(self.names, self.shapes, U, residuals=residuals, linearisation=point)]
