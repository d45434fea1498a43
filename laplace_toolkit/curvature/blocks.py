"""Curvature blocks: the posterior of one group of parameters under the precision ``N·F + τ·R``.

A block owns a piece of the Fisher (a diagonal, or Kronecker factors with their eigenbases) and
answers everything that depends on N (``scale``) and τ (``prior``) in closed form, without touching
the data again. Deviations from θ_MAP are ``scale_noise(noise(n), N, τ)``, so the same standard-normal
draws can be re-scaled for any (N, τ) (common random numbers for tuning).

``R = diag(ρ)`` holds fixed per-parameter prior ratios (one per layer, :mod:`laplace_toolkit.layer_prior`),
``I`` unless the block was made by ``with_prior_ratios({name: ρ})``; ``log_det_layer_prior(N, {name: τ_p})``
is ``log det(N·F + diag(τ_p))`` for any per-parameter precisions, differentiable in N and every τ_p.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from .lowrank import LowRankBlock


@dataclass
class DiagonalBlock:
    """Parameters with a diagonal Fisher ``f`` (shaped like each parameter): ``Σ = 1 / (N·f + τ·ρ)``."""

    fisher: dict[str, Tensor]
    prior_ratio: dict[str, float] | None = None  # ρ per parameter name (None: 1)

    @property
    def names(self) -> list[str]:
        return list(self.fisher)

    def fisher_diagonal(self) -> dict[str, Tensor]:
        """``{name: f}``, each shaped like its parameter."""
        return dict(self.fisher)

    def precision_of(self, name: str, scale: float, prior: float) -> Tensor:
        """``N·f + τ·ρ`` of parameter ``name``, shaped like it."""
        ratio = 1.0 if self.prior_ratio is None else self.prior_ratio[name]
        return scale * self.fisher[name] + prior * ratio

    def variance(self, scale: float, prior: float) -> dict[str, Tensor]:
        """``{name: 1 / (N·f + τ·ρ)}``, each shaped like its parameter."""
        return {n: 1.0 / self.precision_of(n, scale, prior) for n in self.fisher}

    def noise(self, n: int, generator: torch.Generator) -> dict[str, Tensor]:
        """Standard-normal draws ``[n, *shape]`` per parameter."""
        return {k: torch.randn((n, *f.shape), generator=generator, dtype=f.dtype).to(f.device)
                for k, f in self.fisher.items()}

    def scale_noise(self, z: dict[str, Tensor], scale: float, prior: float) -> dict[str, Tensor]:
        """``Δθ = z / sqrt(N·f + τ·ρ)``: a draw from ``N(0, (N·F + τR)⁻¹)``."""
        return {k: z[k] * torch.rsqrt(self.precision_of(k, scale, prior)) for k in self.fisher}

    def jacobian_variance(self, jac: dict[str, Tensor], scale: float, prior: float) -> Tensor:
        """``J Σ Jᵀ`` for rows ``jac`` ({name: [C, *shape]}) → [C]: ``Σ_p J_p² / (N·f_p + τ·ρ_p)``."""
        return torch.stack([(jac[k] ** 2 / self.precision_of(k, scale, prior)).flatten(1).sum(1)
                            for k in self.fisher]).sum(0)

    def log_det_precision(self, scale: float, prior: float) -> Tensor:
        """``log det(N·F + τR)`` over this block."""
        return torch.stack([torch.log(self.precision_of(k, scale, prior)).sum() for k in self.fisher]).sum()

    def log_det_layer_prior(self, scale: Tensor, priors: dict[str, Tensor]) -> Tensor:
        """``log det(N·F + diag(τ_p))`` (``priors``: τ per parameter name, 0-d tensors), O(P)."""
        return torch.stack([torch.log(scale * f.double() + priors[k]).sum() for k, f in self.fisher.items()]).sum()

    def with_prior_ratios(self, ratios: dict[str, float]) -> "DiagonalBlock":
        """This block with the precision ``N·F + τ·diag(ρ)``, ρ per parameter name (no new decomposition)."""
        return replace(self, prior_ratio={n: float(ratios[n]) for n in self.fisher})

    def state_dict(self) -> dict:
        """The Fisher diagonal, for :func:`~laplace_toolkit.persistence.save_posterior`."""
        return {"kind": "diag", "fisher": dict(self.fisher)}

    @classmethod
    def from_state(cls, s: dict) -> "DiagonalBlock":
        """Rebuild from :meth:`state_dict`."""
        return cls(dict(s["fisher"]))


class EigendecompositionError(RuntimeError):
    """A Kronecker factor could not be eigendecomposed, even in float64."""


def _eigh(M: Tensor, label: str) -> tuple[Tensor, Tensor]:
    """Eigendecomposition of a symmetric PSD factor, retried in float64; eigenvalues clamped at 0."""
    M = 0.5 * (M + M.T)
    for dtype in (M.dtype, torch.float64):
        try:
            lam, Q = torch.linalg.eigh(M.to(dtype))
        except RuntimeError:
            continue
        if torch.isfinite(lam).all() and torch.isfinite(Q).all():
            return lam.clamp_min(0).to(M.dtype), Q.to(M.dtype)
    raise EigendecompositionError(
        f"eigendecomposition of a Kronecker factor of layer '{label}' failed in float32 and float64 "
        f"(factor of shape {tuple(M.shape)}, finite entries: {bool(torch.isfinite(M).all())})"
    )


@dataclass
class KroneckerBlock:
    """One Linear / Conv2d layer with ``F ≈ G ⊗ A`` for the row-major flattening of ``[W, b]``.

    ``A``: ``[in(+1), in(+1)]`` input second moment (bias folded in as a constant-1 input);
    ``G``: ``[out, out]`` output-gradient second moment. Each is eigendecomposed once (at construction),
    after which ``(N·G⊗A + τI)⁻¹`` is exact in that eigenbasis for any N and τ.
    """

    label: str
    weight: str
    bias: str | None
    weight_shape: torch.Size
    A: Tensor
    G: Tensor
    prior_ratio: float = 1.0  # ρ of the layer: the precision is N·G⊗A + τ·ρ·I

    def __post_init__(self) -> None:
        self.lam_A, self.Q_A = _eigh(self.A, self.label)
        self.lam_G, self.Q_G = _eigh(self.G, self.label)

    @property
    def names(self) -> list[str]:
        return [self.weight] + ([self.bias] if self.bias else [])

    def _split(self, M: Tensor) -> dict[str, Tensor]:
        """``[..., out, in(+1)]`` → {weight: [..., *weight_shape], bias: [..., out]}."""
        lead = M.shape[:-2]
        if self.bias is None:
            return {self.weight: M.reshape(*lead, *self.weight_shape)}
        return {self.weight: M[..., :-1].reshape(*lead, *self.weight_shape), self.bias: M[..., -1]}

    def _eig_precision(self, scale: float, prior: float) -> Tensor:
        """The precision's eigenvalues ``[out, in(+1)]`` in the basis ``Q_G ⊗ Q_A``: ``N·λ_G λ_Aᵀ + τ·ρ``."""
        return scale * self.lam_G[:, None] * self.lam_A[None, :] + prior * self.prior_ratio

    def rotated(self, a: Tensor, g: Tensor) -> tuple[Tensor, Tensor]:
        """A layer's inputs ``a`` ``[B, S, in]`` (the bias's constant 1 appended) and output gradients ``g``
        ``[K, B, S, out]`` in the eigenbases, ``(ã Q_A, g Q_G)``: then ``Σ_s g̃_s ã_sᵀ = Q_Gᵀ ĝ Q_A`` is the
        per-sample gradient ``ĝ`` of ``[W, b]`` in the Kronecker eigenbasis."""
        if self.bias is not None:
            a = torch.cat([a, a.new_ones(*a.shape[:-1], 1)], -1)
        return a.to(self.Q_A) @ self.Q_A, g.to(self.Q_A) @ self.Q_G

    def fisher_diagonal(self) -> dict[str, Tensor]:
        """Diagonal of ``G ⊗ A``: ``diag(G)_i · diag(A)_j``."""
        return self._split(torch.outer(torch.diagonal(self.G), torch.diagonal(self.A)))

    def variance(self, scale: float, prior: float) -> dict[str, Tensor]:
        """Exact diagonal of ``(N·G⊗A + τI)⁻¹ = (Q_G⊗Q_A) D⁻¹ (Q_G⊗Q_A)ᵀ``: ``(Q_G∘Q_G) D⁻¹ (Q_A∘Q_A)ᵀ``."""
        inv = 1.0 / self._eig_precision(scale, prior)
        return self._split((self.Q_G ** 2) @ inv @ (self.Q_A ** 2).T)

    def noise(self, n: int, generator: torch.Generator) -> dict[str, Tensor]:
        """Standard-normal draws ``[n, out, in(+1)]`` for the weight and the bias together (the bias the last
        column, as in ``A``), under the weight's name."""
        shape = (n, self.G.shape[0], self.A.shape[0])
        return {self.weight: torch.randn(shape, generator=generator, dtype=self.A.dtype).to(self.A.device)}

    def scale_noise(self, z: dict[str, Tensor], scale: float, prior: float) -> dict[str, Tensor]:
        """``ΔW = Q_G (Z ⊘ sqrt(N·λ_G λ_Aᵀ + τ)) Q_Aᵀ``: a draw from ``N(0, (N·G⊗A + τI)⁻¹)``."""
        Z = z[self.weight] * torch.rsqrt(self._eig_precision(scale, prior))
        return self._split(self.Q_G @ Z @ self.Q_A.T)

    def jacobian_variance(self, jac: dict[str, Tensor], scale: float, prior: float) -> Tensor:
        """``J Σ Jᵀ`` for rows ``jac`` → [C]: ``Σ (Q_Gᵀ [J_W, J_b] Q_A)² ⊘ (N·λ_G λ_Aᵀ + τ)``."""
        c = jac[self.weight].shape[0]
        M = jac[self.weight].reshape(c, self.G.shape[0], -1)
        if self.bias is not None:
            M = torch.cat([M, jac[self.bias].unsqueeze(-1)], dim=-1)
        R = self.Q_G.T @ M.to(self.Q_A) @ self.Q_A
        return (R ** 2 / self._eig_precision(scale, prior)).flatten(1).sum(1).to(jac[self.weight])

    def log_det_precision(self, scale: float, prior: float) -> Tensor:
        """``log det(N·(A ⊗ G) + τR) = Σ_ij log(N·λ_G,i λ_A,j + τ·ρ_ij)`` from the factors' eigenvalues."""
        return torch.log(self._eig_precision(scale, prior)).sum()

    def log_det_layer_prior(self, scale: Tensor, priors: dict[str, Tensor]) -> Tensor:
        """``log det(N·G⊗A + τ_l I)``, τ_l the weight's (the bias shares its layer's), O(out·in)."""
        lam = self.lam_G.double()[:, None] * self.lam_A.double()[None, :]
        return torch.log(scale * lam + priors[self.weight]).sum()

    def with_prior_ratios(self, ratios: dict[str, float]) -> "KroneckerBlock":
        """This block with the precision ``N·G⊗A + τ·ρ·I``, ρ the layer's (weight and bias must share it)."""
        rho = {float(ratios[n]) for n in self.names}
        if len(rho) != 1:
            raise ValueError(f"the Kronecker layer '{self.label}' needs one prior ratio for its weight and bias, "
                             f"got {sorted(rho)}")
        block = copy.copy(self)
        block.prior_ratio = rho.pop()
        return block

    def state_dict(self) -> dict:
        """The factors and their eigendecompositions, so that loading decomposes nothing."""
        return {"kind": "kfac", "label": self.label, "weight": self.weight, "bias": self.bias,
                "weight_shape": list(self.weight_shape), "A": self.A, "G": self.G,
                "lam_A": self.lam_A, "Q_A": self.Q_A, "lam_G": self.lam_G, "Q_G": self.Q_G}

    @classmethod
    def from_state(cls, s: dict) -> "KroneckerBlock":
        """Rebuild from :meth:`state_dict` without a new eigendecomposition."""
        block = cls.__new__(cls)
        block.label, block.weight, block.bias = s["label"], s["weight"], s["bias"]
        block.weight_shape = torch.Size(s["weight_shape"])
        block.prior_ratio = 1.0
        for k in ("A", "G", "lam_A", "Q_A", "lam_G", "Q_G"):
            setattr(block, k, s[k])
        return block


class FullBlock:
    """Every Bayesian parameter in one dense Fisher ``F`` ``[P, P]`` (the concatenated flattened parameters).

    ``F = Q diag(λ) Qᵀ`` is eigendecomposed once; then ``(N·F + τI)⁻¹ = Q diag(1 / (N·λ + τ)) Qᵀ`` is exact
    for any N and τ: sampling, marginal variances, ``J Σ Jᵀ`` and ``log det`` are O(P²) or less.
    With prior ratios ``R = diag(ρ)`` (:meth:`with_prior_ratios`, one O(P³) eigendecomposition per ratio vector)
    ``Q`` is ``R^{-1/2} U`` and ``λ`` the eigenvalues of ``R^{-1/2} F R^{-1/2} = U diag(λ) Uᵀ``, so the same
    formulas hold for ``N·F + τR`` and ``log det`` gains ``Σ_p log ρ_p`` (``log_det_offset``).
    """

    def __init__(self, names: list[str], shapes: list[torch.Size], F: Tensor,
                 eig: tuple[Tensor, Tensor] | None = None):
        self._names = list(names)
        self.shapes = [torch.Size(s) for s in shapes]
        self.F = F
        self.lam, self.Q = eig if eig is not None else _eigh(F, "full")
        self.base_eig = (self.lam, self.Q)  # the eigendecomposition of F itself, which is saved
        self.log_det_offset = 0.0

    @property
    def names(self) -> list[str]:
        return list(self._names)

    def _split(self, flat: Tensor) -> dict[str, Tensor]:
        """``[..., P]`` → {name: [..., *shape]}."""
        out, start = {}, 0
        lead = flat.shape[:-1]
        for n, s in zip(self._names, self.shapes):
            k = s.numel()
            out[n] = flat[..., start:start + k].reshape(*lead, *s)
            start += k
        return out

    def _flat(self, d: dict[str, Tensor]) -> Tensor:
        """{name: [C, *shape]} → ``[C, P]``."""
        return torch.cat([d[n].reshape(d[n].shape[0], -1) for n in self._names], dim=1)

    def fisher_diagonal(self) -> dict[str, Tensor]:
        """``{name: diag F}`` split back into the parameters' shapes."""
        return self._split(torch.diagonal(self.F).clone())

    def variance(self, scale: float, prior: float) -> dict[str, Tensor]:
        """``diag((N·F + τI)⁻¹) = (Q∘Q) (1 / (N·λ + τ))``."""
        return self._split((self.Q ** 2) @ (1.0 / (scale * self.lam + prior)))

    def noise(self, n: int, generator: torch.Generator) -> dict[str, Tensor]:
        """Standard-normal draws ``[n, P]`` over the block's flattened parameters."""
        return {"__full__": torch.randn((n, self.F.shape[0]), generator=generator, dtype=self.F.dtype
                                        ).to(self.F.device)}

    def scale_noise(self, z: dict[str, Tensor], scale: float, prior: float) -> dict[str, Tensor]:
        """``Δθ = Q (z ⊘ sqrt(N·λ + τ))``: a draw from ``N(0, (N·F + τI)⁻¹)``."""
        return self._split((z["__full__"] * torch.rsqrt(scale * self.lam + prior)) @ self.Q.T)

    def jacobian_variance(self, jac: dict[str, Tensor], scale: float, prior: float) -> Tensor:
        """``J Σ Jᵀ`` for rows ``jac`` → [C]: ``Σ_i (J Q)²_i / (N·λ_i + τ)``."""
        JQ = self._flat(jac).to(self.Q) @ self.Q
        return (JQ ** 2 / (scale * self.lam + prior)).sum(1).to(next(iter(jac.values())))

    def log_det_precision(self, scale: float, prior: float) -> Tensor:
        """``log det(N·F + τR) = Σ_i log(N·λ_i + τ)`` (plus the prior ratios' offset) from ``F``'s eigenvalues."""
        return torch.log(scale * self.lam + prior).sum() + self.log_det_offset

    def _ratio_vector(self, ratios: dict[str, float]) -> Tensor:
        """``[P]`` float64: each parameter's ratio repeated over its elements."""
        return torch.cat([torch.full((s.numel(),), float(ratios[n]), dtype=torch.float64)
                          for n, s in zip(self._names, self.shapes)]).to(self.F.device)

    def log_det_layer_prior(self, scale: Tensor, priors: dict[str, Tensor]) -> Tensor:
        """``log det(N·F + diag(τ_p))`` by a float64 Cholesky factor, O(P³) per call (differentiable)."""
        tau = torch.cat([priors[n].expand(s.numel()) for n, s in zip(self._names, self.shapes)])
        F = self.F.double()
        L, info = torch.linalg.cholesky_ex(scale * 0.5 * (F + F.T) + torch.diag(tau.to(F.device)))
        if int(info) != 0:
            raise EigendecompositionError(f"the full precision N·F + diag(tau) is not positive definite "
                                          f"(Cholesky failed at column {int(info)})")
        return 2.0 * torch.log(torch.diagonal(L)).sum()

    def with_prior_ratios(self, ratios: dict[str, float]) -> "FullBlock":
        """This block with the precision ``N·F + τ·diag(ρ)``, ρ per parameter name: one float64 eigendecomposition
        of ``R^{-1/2} F R^{-1/2}`` (O(P³))."""
        rho = self._ratio_vector(ratios)
        s = torch.rsqrt(rho)
        lam, U = _eigh(s[:, None] * self.F.double() * s[None, :], "full (prior ratios)")
        block = FullBlock(self._names, self.shapes, self.F, (lam.to(self.F.dtype), (s[:, None] * U).to(self.F.dtype)))
        block.base_eig = self.base_eig
        block.log_det_offset = float(torch.log(rho).sum())
        return block

    def state_dict(self) -> dict:
        """``F`` and its eigendecomposition, so that loading decomposes nothing."""
        lam, Q = self.base_eig
        return {"kind": "full", "names": list(self._names), "shapes": [list(s) for s in self.shapes],
                "F": self.F, "lam": lam, "Q": Q}

    @classmethod
    def from_state(cls, s: dict) -> "FullBlock":
        """Rebuild from :meth:`state_dict` without a new eigendecomposition."""
        return cls(s["names"], s["shapes"], s["F"], (s["lam"], s["Q"]))


Block = DiagonalBlock | KroneckerBlock | FullBlock | LowRankBlock
