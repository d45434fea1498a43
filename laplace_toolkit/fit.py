"""``fit_laplace``: the one call from a trained model and its training data to a posterior."""

from __future__ import annotations

from typing import Iterable

from torch import nn

from .curvature.estimate import FISHER_TYPES, STRUCTURES, estimate
from .likelihood import GaussianLikelihood
from .posterior import Posterior
from .predictive import eval_mode
from .subset import Subset, select_parameters


def fit_laplace(model: nn.Module, train_loader: Iterable,
                likelihood: GaussianLikelihood | None = None, structure: str = "diag",
                fisher: str = "mc", subset: Subset = None, mc_samples: int = 1, seed: int = 0,
                progress: bool = True, scale: float | None = None,
                prior_precision: float = 1.0) -> Posterior:
    """Laplace posterior ``N(θ_MAP, (N·F + τI)⁻¹)`` of a trained regressor, from one pass over the data.

    Args:
        model: the trained model (left exactly as it was; run in eval mode during the pass).
        train_loader: yields ``(inputs, targets)``; targets shaped like the output ``[B, ...]``.
        likelihood: ``GaussianLikelihood`` (default: unit precision).
        structure: ``"diag"`` or ``"kfac"`` (Kronecker factors for Linear / Conv2d, diagonal elsewhere).
        fisher: ``"mc"`` (sampled targets, the true Fisher), ``"empirical"`` or ``"exact"`` (GGN).
        subset: Bayesian parameters: None (all), names / prefixes or a predicate ``(name, p) -> bool``.
        mc_samples: target draws per sample for ``fisher="mc"``.
        seed: seeds the MC targets.
        progress: show a progress bar over batches.
        scale, prior_precision: N (default: number of training samples) and τ (default 1).

    Under ``torch.distributed`` (a process group initialised, e.g. by ``torchrun``), each rank passes its
    own shard of the data (a ``DistributedSampler`` or any sharding); the sufficient statistics are
    all-reduced once at the end, so every rank holds the posterior of the whole data, and N counts all
    ranks' samples. MC draws are seeded per rank. A ``DistributedDataParallel`` model is unwrapped (the
    posterior's names are those of ``model.module``).
    """
    likelihood = GaussianLikelihood() if likelihood is None else likelihood
    if not isinstance(likelihood, GaussianLikelihood):
        raise TypeError(f"likelihood must be a GaussianLikelihood, got {type(likelihood).__name__}")
    if structure not in STRUCTURES:
        raise ValueError(f"structure={structure!r} is not one of {STRUCTURES}")
    if fisher not in FISHER_TYPES:
        raise ValueError(f"fisher={fisher!r} is not one of {FISHER_TYPES}")
    if not isinstance(mc_samples, int) or mc_samples < 1:
        raise ValueError(f"mc_samples must be a positive integer, got {mc_samples!r}")
    if not isinstance(model, nn.Module):
        raise TypeError(f"model must be a torch.nn.Module, got {type(model).__name__}")
    if isinstance(model, nn.parallel.DistributedDataParallel):
        model = model.module
    names = select_parameters(model, subset)
    with eval_mode(model):
        est = estimate(model, train_loader, likelihood, names, structure, fisher, mc_samples, seed,
                       progress)
    return Posterior(model, est.blocks, likelihood, est.num_samples, est.noise_variance, structure,
                     fisher, scale=scale, prior_precision=prior_precision, num_rows=est.num_rows)
