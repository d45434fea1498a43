"""``fit_laplace``: the one call from a trained model and its training data to a posterior."""

from __future__ import annotations

import warnings
from typing import Iterable, Iterator

import torch
from torch import nn

from .batches import eval_mode
from .curvature.estimate import Estimate, estimate, residual_variance
from .curvature.lowrank import RowLimitError
from .gaussian import GaussianLikelihood
from .likelihood import Likelihood, TrainingResiduals, check_likelihood
from .options import FisherType, Structure
from .output_noise import fit_output_curvature
from .posterior import Posterior
from .subset import Subset, select_parameters

#: ``structure="auto"`` takes the full posterior as ``"lowrank"`` while the Fisher's gradient rows fit its limits
#: (they give ``tune(post)`` the leave-one-out likelihood of the training data); past them the dense ``"full"``
#: up to this many Bayesian parameters (its eigendecomposition takes a few seconds on 2 cores), else ``"kfac"``
#: (``"ekfac"`` measured level with KFAC on the over-parameterised UCI networks at about twice the fit cost;
#: docs/tuning.md has the measurements)
AUTO_FULL_MAX_PARAMS = 4096
#: ``fisher="auto"`` takes the exact Fisher for a ``"full"`` posterior only up to this many output elements per
#: sample (its cost is one backward vector per element), ``"mc"`` above (docs/api.md, "Dense outputs")
AUTO_EXACT_MAX_OUTPUTS = 256


def fit_laplace(model: nn.Module, train_loader: Iterable,
                likelihood: Likelihood | None = None, structure: Structure | str = "auto",
                fisher: FisherType | str = "auto", subset: Subset = None, mc_samples: int = 1, seed: int = 0,
                progress: bool = True, scale: float | None = None,
                prior_precision: float = 1.0, noise_scale: float | None = None,
                output_noise: bool = False) -> Posterior:
    """Laplace posterior ``N(θ_MAP, (N·F/σ² + τI)⁻¹)`` of a trained regressor, from one pass over the data
    (and a forward pass before it for the default likelihood of a multi-output model).

    Args:
        model: the trained model (left exactly as it was; run in eval mode during the pass).
        train_loader: yields ``(inputs, targets)``; targets shaped like the output ``[B, ...]``.
        likelihood: any :class:`~laplace_toolkit.Likelihood`: ``GaussianLikelihood`` (its precisions are the
            fixed ratios between the outputs' noise, the common level learned), ``StudentTLikelihood`` (robust
            regression, the same with heavy tails), ``HeteroscedasticGaussianLikelihood`` (the model outputs D
            means and D log-variances), or a user's own. Default: for one output, unit precision; for several,
            one noise per output, the ratios from the MAP residuals (``GaussianLikelihood(1 / mean squared
            residual)``, one forward pass over the data before the curvature pass; a one-shot iterator gets unit
            ratios).
        structure: ``"auto"`` (default: ``"lowrank"`` while samples × output elements fit its limits; else
            ``"full"`` up to :data:`AUTO_FULL_MAX_PARAMS` Bayesian parameters, ``"kfac"`` above), ``"full"``
            (dense ``N·F + τI``), ``"lowrank"`` (the same, held as the Fisher's per-sample gradient rows: for any
            number of parameters while samples × backward vectors are few), ``"kfac"`` (Kronecker factors for
            Linear /
            Conv2d / recurrent / attention weights, diagonal elsewhere), ``"ekfac"`` (KFAC's eigenbasis with the
            Fisher's own eigenvalues in it, a second pass over the data) or ``"diag"`` (the paper's).
        fisher: ``"auto"`` (default: ``"exact"`` for a ``"full"`` or ``"lowrank"`` posterior of at most
            :data:`AUTO_EXACT_MAX_OUTPUTS` output elements per sample, ``"mc"`` otherwise), ``"mc"``
            (sampled targets, the true Fisher, the paper's), ``"empirical"`` or ``"exact"`` (GGN ``JᵀΛJ``, one
            backward vector per output element).
        subset: Bayesian parameters: None (all), names / prefixes or a predicate ``(name, p) -> bool``.
        mc_samples: target draws per sample for ``fisher="mc"``.
        seed: seeds the MC targets.
        progress: show a progress bar over batches.
        scale: N (default: number of training samples).
        prior_precision: τ (default 1).
        noise_scale: σ², the common noise level, ``noise_variance = σ² / likelihood.precision``; default the
            maximum-likelihood value of the MAP residuals (``1.0`` takes the likelihood's precision as given).
            :func:`laplace_toolkit.tune` learns it with τ.
        output_noise: also keep each output's part of the Fisher (one more pass over the data per output; a
            ``GaussianLikelihood``, several outputs, ``fisher="exact"`` or ``"mc"``), so that
            ``tune(post, noise="output")`` can learn each output's noise σ_d² by the evidence
            (:mod:`laplace_toolkit.output_noise`).

    Under ``torch.distributed`` (a process group initialised, e.g. by ``torchrun``), each rank passes its
    own shard of the data (a ``DistributedSampler`` or any sharding); the sufficient statistics are
    all-reduced once at the end, so every rank holds the posterior of the whole data, and N counts all
    ranks' samples. MC draws are seeded per rank. A ``DistributedDataParallel`` model is unwrapped (the
    posterior's names are those of ``model.module``).
    """
    if not isinstance(model, nn.Module):
        raise TypeError(f"model must be a torch.nn.Module, got {type(model).__name__}")
    if isinstance(model, nn.parallel.DistributedDataParallel):
        model = model.module
    if likelihood is None:
        likelihood = _residual_likelihood(model, train_loader, progress)
    likelihood = check_likelihood(likelihood)
    if structure != "auto":
        structure = Structure.check(structure, "structure", extra=("auto",))
    if fisher != "auto":
        fisher = FisherType.check(fisher, "fisher", extra=("auto",))
    if not isinstance(mc_samples, int) or mc_samples < 1:
        raise ValueError(f"mc_samples must be a positive integer, got {mc_samples!r}")
    names = select_parameters(model, subset)
    auto = structure == "auto"
    if auto:
        params = dict(model.named_parameters())
        small = sum(params[n].numel() for n in names) <= AUTO_FULL_MAX_PARAMS
        fallback = Structure.FULL if small else Structure.KFAC
        structure = Structure.LOWRANK if _rereadable(train_loader) else fallback
    if output_noise and structure == Structure.EKFAC:  # its eigenbasis and Λ would both depend on the λ_d
        raise ValueError("output_noise=True supports structure 'diag', 'kfac', 'full' and 'lowrank', not 'ekfac'")

    def run(structure: Structure | str, fisher: FisherType | str) -> Estimate:
        exact_max = None
        if fisher == "auto":  # measured: the exact GGN helps a dense posterior, MC is as good for KFAC and cheaper
            fisher = FisherType.EXACT if structure in (Structure.FULL, Structure.LOWRANK) else FisherType.MC
            exact_max = AUTO_EXACT_MAX_OUTPUTS  # the exact Fisher costs one backward vector per output element
        with eval_mode(model):
            return estimate(model, train_loader, likelihood, names, structure, fisher, mc_samples, seed, progress,
                            exact_max)
    try:
        est = run(structure, fisher)
    except RowLimitError:
        if not (auto and structure == Structure.LOWRANK):
            raise
        structure = fallback  # the rows stopped at the limit: a bounded share of one pass was spent
        est = run(structure, fisher)
    residuals = TrainingResiduals(est.residual_variance, est.num_rows, est.evidence_statistics)
    output_curvature = None
    if output_noise:
        with eval_mode(model):
            output_curvature = fit_output_curvature(model, train_loader, likelihood, names, structure, est.fisher,
                                                    mc_samples, seed, progress, est.residual_variance.numel())
        est.blocks = output_curvature.blocks(output_curvature.precision)
    return Posterior(model, est.blocks, likelihood, est.num_samples, residuals, structure, est.fisher, scale=scale,
                     prior_precision=prior_precision, noise_scale=noise_scale, output_curvature=output_curvature)


def _rereadable(loader: Iterable) -> bool:
    """Whether ``structure="auto"`` may try ``"lowrank"``: a loader it can read again should the rows pass the
    limits (not a one-shot iterator), in one process (the rows are not gathered across ranks); else it takes
    ``"full"`` or ``"kfac"`` at once."""
    distributed = torch.distributed.is_available() and torch.distributed.is_initialized()
    return not isinstance(loader, Iterator) and not distributed


def _residual_likelihood(model: nn.Module, loader: Iterable, progress: bool) -> GaussianLikelihood:
    """The default likelihood: one noise per output, the ratios from the MAP residuals (unit for one output)."""
    if isinstance(loader, Iterator):  # a one-shot iterator cannot be read twice
        warnings.warn("the training loader is a one-shot iterator: the default likelihood takes unit noise "
                      "ratios between outputs; pass a GaussianLikelihood to choose them", stacklevel=3)
        return GaussianLikelihood()
    with eval_mode(model):
        r = residual_variance(model, loader, progress)
    if r.numel() == 1:
        return GaussianLikelihood()
    r = r.double().clamp_min(float(r.max()) * 1e-12 + 1e-30)
    return GaussianLikelihood(1.0 / r)
