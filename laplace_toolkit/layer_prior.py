"""A prior precision per layer: the grouping of parameters into layers, the prior's share of the evidence and the
Laplace evidence at any per-layer precisions τ_l (differentiable, for :func:`~.evidence.maximise_layer_evidence`).

A *layer* is one module's own parameters (``"0.weight"`` and ``"0.bias"`` are layer ``"0"``; a parameter of the
model itself is layer ``""``). With ``P_l`` parameters and ``θ*_l`` the MAP of layer l,

``log Z = (N/n)·log p(D|θ*; σ²) + Σ_l [(P_l/2) log τ_l − (τ_l/2)‖θ*_l‖²] − ½ log det(N·c·F + diag(τ))``.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import torch
from torch import Tensor

from .curvature.blocks import Block
from .hyperparameters import Hyperparameters

#: a :class:`~laplace_toolkit.Posterior` (not imported: the posterior module imports this one)
Posterior = Any


def layer_of(name: str) -> str:
    """The layer of parameter ``name``: the path of the module that owns it (``""`` for the model's own)."""
    return name.rpartition(".")[0]


def layer_groups(names: list[str]) -> dict[str, list[str]]:
    """``{layer: [parameter names]}`` in the order of ``names``."""
    groups: dict[str, list[str]] = {}
    for n in names:
        groups.setdefault(layer_of(n), []).append(n)
    return groups


def parameter_ratios(hp: Hyperparameters, names: list[str]) -> dict[str, float] | None:
    """``{name: ρ of its layer}`` (None without ratios); a layer of ``names`` the ratios do not name is refused."""
    if hp.prior_ratios is None:
        return None
    return {n: hp.layer_prior(layer_of(n)) / hp.prior_precision for n in names}


def with_prior_ratios(blocks: list[Block], ratios: dict[str, float]) -> list[Block]:
    """Each block with the precision ``N·F + τ·diag(ρ)`` (a block type without per-layer priors is refused)."""
    out = []
    for b in blocks:
        if not hasattr(b, "with_prior_ratios"):
            raise NotImplementedError(f"{type(b).__name__} does not support a prior precision per layer")
        out.append(b.with_prior_ratios({n: ratios[n] for n in b.names}))
    return out


def prior_terms(hp: Hyperparameters, sizes: Mapping[str, int], norms: Mapping[str, float]) -> float:
    """``Σ_l [(P_l/2) log τ_l − (τ_l/2)‖θ*_l‖²]`` for the layers' sizes ``P_l`` and squared MAP norms."""
    total = 0.0
    for layer, size in sizes.items():
        tau = hp.layer_prior(layer)
        total += 0.5 * size * math.log(tau) - 0.5 * tau * norms[layer]
    return total


def layer_statistics(post: Posterior) -> tuple[dict[str, int], dict[str, float]]:
    """``({layer: P_l}, {layer: ‖θ*_l‖²})`` over the posterior's Bayesian parameters."""
    groups = layer_groups(post.names)
    sizes = {k: sum(post.map_params[n].numel() for n in v) for k, v in groups.items()}
    norms = {k: sum(float((post.map_params[n].double() ** 2).sum()) for n in v) for k, v in groups.items()}
    return sizes, norms


def largest_supported_prior(post: Posterior) -> float:
    """``P / Σ_l ρ_l ‖θ*_l‖²``: the τ at which the prior's expected ``Σ_l τ_l ‖θ_l‖²`` equals the MAP's, the largest
    at which the evidence can be stationary (there ``τ = γ / Σ_l ρ_l ‖θ*_l‖²`` with γ ≤ P well-determined
    directions; ρ_l = 1 without per-layer priors)."""
    hp = post.hyperparameters
    sizes, norms = layer_statistics(post)
    weighted = sum(hp.layer_prior(layer) / hp.prior_precision * norms[layer] for layer in sizes)
    return sum(sizes.values()) / weighted if weighted > 0 else math.inf


def log_det_layer_prior(blocks: list[Block], curvature_scale: Tensor, priors: dict[str, Tensor]) -> Tensor:
    """``log det(N·c·F + diag(τ_p))`` over the blocks, ``priors`` τ per parameter name (0-d tensors)."""
    parts = []
    for b in blocks:
        if not hasattr(b, "log_det_layer_prior"):
            raise NotImplementedError(f"{type(b).__name__} does not support a prior precision per layer")
        parts.append(b.log_det_layer_prior(curvature_scale, {n: priors[n] for n in b.names}))
    return torch.stack(parts).sum()


def layer_evidence(post: Posterior, log_priors: Tensor, curvature_scale: Tensor, scale: float,
                   noise_scale: float) -> Tensor:
    """``log Z`` (float64, differentiable in ``log_priors`` ``[L]``, ln τ_l in the order of
    ``layer_groups(post.names)``, and in ``curvature_scale`` N·c) at (N, σ²) = (``scale``, ``noise_scale``)."""
    groups = layer_groups(post.names)
    sizes, norms = layer_statistics(post)
    taus = log_priors.exp()
    priors = {n: taus[i] for i, names in enumerate(groups.values()) for n in names}
    P = torch.tensor([sizes[k] for k in groups], dtype=torch.float64)
    M = torch.tensor([norms[k] for k in groups], dtype=torch.float64)
    ll = (scale / post.num_train) * post.likelihood.log_likelihood(post.residuals, noise_scale)
    return ll + (0.5 * P * log_priors - 0.5 * taus * M).sum() \
        - 0.5 * log_det_layer_prior(post.base_blocks, curvature_scale, priors)


def layer_log_evidence(post: Posterior, priors: Mapping[str, float], scale: float | None = None,
                       noise_scale: float | None = None) -> float:
    """``log Z`` at the per-layer precisions ``priors`` (``{layer: τ_l}``, every layer of the posterior) and
    (N, σ²) (default: the posterior's). A full block costs one O(P³) Cholesky factorisation."""
    hp = post.hyperparameters.replace(scale=scale, noise_scale=noise_scale)
    groups = layer_groups(post.names)
    missing = [k for k in groups if k not in priors]
    if missing:
        raise ValueError(f"priors must give every layer a precision; missing {missing} (layers: {list(groups)})")
    log_priors = torch.tensor([math.log(float(priors[k])) for k in groups], dtype=torch.float64)
    Nc = torch.tensor(post.curvature_scale(hp.scale, hp.noise_scale), dtype=torch.float64)
    with torch.no_grad():
        return float(layer_evidence(post, log_priors, Nc, hp.scale, hp.noise_scale))
