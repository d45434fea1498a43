"""Curvature blocks: the posterior of one group of parameters under the precision ``N·F + τ·I``.

A block owns a piece of the Fisher (a diagonal, or Kronecker factors with their eigenbases) and
answers everything that depends on N (``scale``) and τ (``prior``) in closed form, without touching
the data again. Deviations from θ_MAP are ``scale_noise(noise(n), N, τ)``, so the same standard-normal
draws can be re-scaled for any (N, τ) (common random numbers for tuning).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class DiagonalBlock:
    """Parameters with a diagonal Fisher ``f`` (shaped like each parameter): ``Σ = 1 / (N·f + τ)``."""

    fisher: dict[str, Tensor]

    @property
    def names(self) -> list[str]:
        return list(self.fisher)

    def fisher_diagonal(self) -> dict[str, Tensor]:
        return dict(self.fisher)

    def variance(self, scale: float, prior: float) -> dict[str, Tensor]:
        return {n: 1.0 / (scale * f + prior) for n, f in self.fisher.items()}

    def noise(self, n: int, generator: torch.Generator) -> dict[str, Tensor]:
        """Standard-normal draws ``[n, *shape]`` per parameter."""
        return {k: torch.randn((n, *f.shape), generator=generator, dtype=f.dtype).to(f.device)
                for k, f in self.fisher.items()}

    def scale_noise(self, z: dict[str, Tensor], scale: float, prior: float) -> dict[str, Tensor]:
        """``Δθ = z / sqrt(N·f + τ)``: a draw from ``N(0, (N·F + τI)⁻¹)``."""
        return {k: z[k] * torch.rsqrt(scale * f + prior) for k, f in self.fisher.items()}

    def jacobian_variance(self, jac: dict[str, Tensor], scale: float, prior: float) -> Tensor:
        """``J Σ Jᵀ`` for rows ``jac`` ({name: [C, *shape]}) → [C]: ``Σ_p J_p² / (N·f_p + τ)``."""
        return torch.stack([(jac[k] ** 2 / (scale * f + prior)).flatten(1).sum(1)
                            for k, f in self.fisher.items()]).sum(0)

    def log_det_precision(self, scale: float, prior: float) -> Tensor:
        """``log det(N·F + τI)`` over this block."""
        return torch.stack([torch.log(scale * f + prior).sum() for f in self.fisher.values()]).sum()

    def state_dict(self) -> dict:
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
        """The precision's eigenvalues ``[out, in(+1)]`` in the basis ``Q_G ⊗ Q_A``: ``N·λ_G λ_Aᵀ + τ``."""
        return scale * self.lam_G[:, None] * self.lam_A[None, :] + prior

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
        return torch.log(self._eig_precision(scale, prior)).sum()

    def state_dict(self) -> dict:
        return {"kind": "kfac", "label": self.label, "weight": self.weight, "bias": self.bias,
                "weight_shape": list(self.weight_shape), "A": self.A, "G": self.G,
                "lam_A": self.lam_A, "Q_A": self.Q_A, "lam_G": self.lam_G, "Q_G": self.Q_G}

    @classmethod
    def from_state(cls, s: dict) -> "KroneckerBlock":
        """Rebuild from :meth:`state_dict` without a new eigendecomposition."""
        block = cls.__new__(cls)
        block.label, block.weight, block.bias = s["label"], s["weight"], s["bias"]
        block.weight_shape = torch.Size(s["weight_shape"])
        for k in ("A", "G", "lam_A", "Q_A", "lam_G", "Q_G"):
            setattr(block, k, s[k])
        return block


class FullBlock:
    """Every Bayesian parameter in one dense Fisher ``F`` ``[P, P]`` (the concatenated flattened parameters).

    ``F = Q diag(λ) Qᵀ`` is eigendecomposed once; then ``(N·F + τI)⁻¹ = Q diag(1 / (N·λ + τ)) Qᵀ`` is exact
    for any N and τ: sampling, marginal variances, ``J Σ Jᵀ`` and ``log det`` are O(P²) or less.
    """

    def __init__(self, names: list[str], shapes: list[torch.Size], F: Tensor,
                 eig: tuple[Tensor, Tensor] | None = None):
        self._names = list(names)
        self.shapes = [torch.Size(s) for s in shapes]
        self.F = F
        self.lam, self.Q = eig if eig is not None else _eigh(F, "full")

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
        return self._split(torch.diagonal(self.F).clone())

    def variance(self, scale: float, prior: float) -> dict[str, Tensor]:
        """``diag((N·F + τI)⁻¹) = (Q∘Q) (1 / (N·λ + τ))``."""
        return self._split((self.Q ** 2) @ (1.0 / (scale * self.lam + prior)))

    def noise(self, n: int, generator: torch.Generator) -> dict[str, Tensor]:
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
        return torch.log(scale * self.lam + prior).sum()

    def state_dict(self) -> dict:
        return {"kind": "full", "names": list(self._names), "shapes": [list(s) for s in self.shapes],
                "F": self.F, "lam": self.lam, "Q": self.Q}

    @classmethod
    def from_state(cls, s: dict) -> "FullBlock":
        """Rebuild from :meth:`state_dict` without a new eigendecomposition."""
        return cls(s["names"], s["shapes"], s["F"], (s["lam"], s["Q"]))


Block = DiagonalBlock | KroneckerBlock | FullBlock
