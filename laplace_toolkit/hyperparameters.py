"""The posterior's hyperparameters as one frozen value: N (``scale``), τ (``prior_precision``), σ²
(``noise_scale``) and, for a prior precision per layer, the fixed ratios ρ_l with ``τ_l = τ·ρ_l``."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Iterable, Mapping


def _positive(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a positive number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be positive and finite, got {value!r}")
    return v


def _ratios(value: Mapping[str, float] | Iterable[tuple[str, float]] | None) -> tuple[tuple[str, float], ...] | None:
    if value is None:
        return None
    pairs = value.items() if isinstance(value, Mapping) else value
    out = tuple(sorted((str(k), _positive(f"prior ratio of layer {k!r}", v)) for k, v in pairs))
    return out or None


@dataclass(frozen=True)
class Hyperparameters:
    """``scale`` N (the Fisher's multiplier), ``prior_precision`` τ, ``noise_scale`` σ²: each positive and finite;
    ``prior_ratios``: None (one τ for every parameter) or ``((layer, ρ_l), ...)``, the prior precision of layer
    ``l`` (a module's parameters, :func:`laplace_toolkit.layer_prior.layer_of`) being ``τ·ρ_l``."""

    scale: float
    prior_precision: float = 1.0
    noise_scale: float = 1.0
    prior_ratios: tuple[tuple[str, float], ...] | Mapping[str, float] | None = None  # stored as sorted pairs

    def __post_init__(self) -> None:
        object.__setattr__(self, "scale", _positive("scale (N)", self.scale))
        object.__setattr__(self, "prior_precision", _positive("prior_precision (tau)", self.prior_precision))
        object.__setattr__(self, "noise_scale", _positive("noise_scale (sigma^2)", self.noise_scale))
        object.__setattr__(self, "prior_ratios", _ratios(self.prior_ratios))

    def replace(self, scale: float | None = None, prior_precision: float | None = None,
                noise_scale: float | None = None) -> "Hyperparameters":
        """A copy with the given values changed (``None`` keeps a value; the prior ratios stay)."""
        if scale is None and prior_precision is None and noise_scale is None:
            return self
        return Hyperparameters(self.scale if scale is None else scale,
                               self.prior_precision if prior_precision is None else prior_precision,
                               self.noise_scale if noise_scale is None else noise_scale, self.prior_ratios)

    def with_layer_priors(self, priors: Mapping[str, float] | None) -> "Hyperparameters":
        """A copy with ``τ_l = priors[l]`` per layer: τ their geometric mean, ``ρ_l = τ_l / τ``; None: one τ
        (the ratios dropped, τ kept)."""
        if priors is None:
            return dataclasses.replace(self, prior_ratios=None)
        taus = {k: _positive(f"prior precision of layer {k!r}", v) for k, v in priors.items()}
        if not taus:
            raise ValueError("priors must name at least one layer")
        level = math.exp(sum(math.log(v) for v in taus.values()) / len(taus))
        return dataclasses.replace(self, prior_precision=level, prior_ratios={k: v / level for k, v in taus.items()})

    def layer_prior(self, layer: str) -> float:
        """τ_l = τ·ρ_l of ``layer`` (τ without ratios); a layer the ratios do not name is refused."""
        if self.prior_ratios is None:
            return self.prior_precision
        ratios = dict(self.prior_ratios)
        if layer not in ratios:
            raise ValueError(f"the prior ratios name no layer {layer!r} (they name {sorted(ratios)})")
        return self.prior_precision * ratios[layer]
