"""The options of the library as ``str`` enums: each member compares equal to its string, so
``fisher="mc"`` and ``fisher=FisherType.MC`` are the same argument, and each is checked in one place
(:meth:`Option.check`), with an error that names the argument, the value and the accepted values.
"""

from __future__ import annotations

from enum import Enum
from typing import Sequence, TypeVar

OptionT = TypeVar("OptionT", bound="Option")


class Option(str, Enum):
    """A string option; ``str(member)`` is its value."""

    def __str__(self) -> str:
        return self.value

    @classmethod
    def check(cls: type[OptionT], value: object, argument: str, extra: Sequence[str] = ()) -> OptionT:
        """``value`` as a member of this enum, or a ``ValueError`` naming ``argument``, ``value`` and the accepted
        values (with ``extra``: the values the caller takes before this check, e.g. ``"auto"``)."""
        try:
            return cls(value)
        except ValueError:
            accepted = [m.value for m in cls] + list(extra)
            raise ValueError(f"{argument}={value!r}: {argument} must be one of {accepted}") from None


class Structure(Option):
    """The structure of the Fisher (and so of the posterior precision ``N·c·F + τ·I``)."""

    DIAG = "diag"
    """One variance per parameter: ``F`` diagonal (the paper's)."""
    KFAC = "kfac"
    """``F ≈ G ⊗ A`` per Linear / Conv2d layer (Kronecker factors), diagonal for every other parameter."""
    EKFAC = "ekfac"
    """KFAC's eigenbasis ``Q_G ⊗ Q_A`` with the eigenvalues replaced by the Fisher's exact second moments in that
    basis (George et al., 2018), ``Λ_ij = mean_n Σ_k w_k (Q_Gᵀ ĝ_nk Q_A)²_ij`` over the per-sample gradients
    ``ĝ_nk`` of ``[W, b]`` for the backward vectors of the Fisher; every other parameter diagonal as in KFAC.
    A second pass over the data; never farther from the layer's Fisher (Frobenius) than KFAC."""
    FULL = "full"
    """The dense ``P × P`` Fisher of all Bayesian parameters (small models or a subset)."""
    LOWRANK = "lowrank"
    """The same Fisher held as its R per-sample gradient rows, ``F = Uᵀ U`` (R = samples × backward vectors):
    the full posterior exactly, in O(R·P) memory and O(R²·P) time, for any number of parameters while R is
    small (an over-parameterised network on little data)."""


class FisherType(Option):
    """Which Fisher the curvature pass estimates; they differ in the backward vectors of the likelihood."""

    MC = "mc"
    """Targets sampled from the model's own predictive: an unbiased estimate of the true Fisher."""
    EMPIRICAL = "empirical"
    """The data's targets: the outer product of the score of the training loss."""
    EXACT = "exact"
    """The true Fisher in closed form, ``Jᵀ Λ J`` (the GGN), one backward vector per output element."""


class PredictiveMethod(Option):
    """How a posterior predicts."""

    GLM = "glm"
    """The linearised predictive: mean ``f(x; θ*)``, variance ``diag(J Σ Jᵀ)``, no sampling."""
    MC = "mc"
    """Monte-Carlo model averaging over parameter sets drawn from the posterior."""


class GLMVariance(Option):
    """How the linearised predictive computes its variance ``diag(J Σ Jᵀ)``."""

    EXACT = "exact"
    """In closed form from each block, one backward vector per output element (cost grows with their number)."""
    SAMPLED = "sampled"
    """``(1/S) Σ_s (J δ_s)²`` over S posterior deviations, one JVP each: unbiased, relative error ``sqrt(2/S)``."""
