"""The fits of the strategies that tune (τ, σ²) with validation data, and ``"auto"``'s choice between two of them.

Each fit minimises its objective over a :class:`~.evidence.SearchBox` from a start ``(τ, σ²)`` and returns
``(τ, σ², value)``; ``rows`` (a boolean mask over the validation rows, None for all) restricts the validation term
to some of them, which is how :func:`cross_validate` fits on K − 1 folds and scores the held-out one:

- ``"evidence+nll"``: ``−log Z(τ, σ²) − Σ_rows log p(y_val | D_train)``;
- ``"loo+nll"``: the leave-one-out likelihood of the training data in place of the evidence;
- ``"predictive"``: ``−Σ_rows log p(y_val | D_train)`` alone, τ ≤ ``P / ‖θ*‖²`` and σ² ≥ the MAP's training residual σ².
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor

from .evidence import SearchBox, maximise_evidence, noise_range
from .layer_prior import largest_supported_prior
from .leave_one_out import leave_one_out
from .validation import ValidationEvaluator

__all__ = ["AUTO_CANDIDATES", "CV_FOLDS", "CV_TOL", "FITS", "cross_validate", "evidence_start", "fit_evidence_nll",
           "fit_loo_nll", "fit_predictive", "rows_log_likelihood"]

#: ``objective="auto"`` compares its two candidates over this many folds of the validation rows
CV_FOLDS = 5
#: their fits stop at this tolerance in decades of τ and σ² (the ranking of the two needs no more)
CV_TOL = 1e-2

def evidence_start(search: SearchBox) -> tuple[float, float]:
    """``(τ, σ²)`` at the maximum of the evidence over the search box: where the validation fits start."""
    best = maximise_evidence(search.posterior, search.prior_bounds, learn_noise=search.learn_noise)
    return best.prior_precision, best.noise_scale


def fit_evidence_nll(search: SearchBox, ev: ValidationEvaluator, rows: Tensor | None,
                      start: tuple[float, float], tol: float = 1e-4) -> tuple[float, float, float]:
    """``−log Z(τ, σ²) − Σ_rows log p(y_val | D_train; τ, σ²)`` minimised from the evidence's maximum."""
    post = search.posterior
    f = lambda t, s: -post.log_evidence(None, t, s) - rows_log_likelihood(ev, t, s, rows)  # noqa: E731
    return search.minimise(f, [start], tol)


def fit_predictive(search: SearchBox, ev: ValidationEvaluator, rows: Tensor | None,
                    start: tuple[float, float], tol: float = 1e-4) -> tuple[float, float, float]:
    """``−Σ_rows log p(y_val | D_train; τ, σ²)`` minimised over τ ≤ :func:`largest_supported_prior` and σ² ≥ the
    MAP's training residual σ², from the better of the evidence's maximum and its τ with the validation
    residuals' σ² (each moved into those bounds)."""
    post = search.posterior
    lo, hi = search.prior_bounds
    cap = max(lo, min(hi, largest_supported_prior(post)))
    n_lo, n_hi = search.noise_bounds or noise_range(post)
    floor = min(n_hi, max(n_lo, post.residual_noise_scale()))
    search = replace(search, prior_bounds=(lo, cap), noise_bounds=(floor, n_hi))
    f = lambda t, s: -rows_log_likelihood(ev, t, s, rows)  # noqa: E731
    tau = min(start[0], cap)
    noises = [start[1], ev.residual_noise_scale()] if search.learn_noise else [post.noise_scale]
    starts = [(tau, max(s2, floor) if search.learn_noise else s2) for s2 in noises]
    return search.minimise(f, [min(starts, key=lambda p: f(*p))], tol)


def rows_log_likelihood(ev: ValidationEvaluator, tau: float, s2: float, rows: Tensor | None) -> float:
    """``Σ_rows log p(y_val | D_train; τ, σ²)`` over the validation rows ``rows`` (a mask; None: every row)."""
    ll = ev.row_log_likelihoods(ev.posterior.scale, tau, s2)
    return float(ll.sum() if rows is None else ll[rows].sum())


def fit_loo_nll(search: SearchBox, ev: ValidationEvaluator, rows: Tensor | None,
                 start: tuple[float, float], tol: float = 1e-4) -> tuple[float, float, float]:
    """``−Σ_i log p(y_i | D_train,−i) − Σ_rows log p(y_val | D_train)`` (the leave-one-out likelihood of the
    training data, :mod:`.leave_one_out`, plus the validation rows') minimised from the leave-one-out maximum."""
    loo = leave_one_out(search.posterior)
    return search.minimise(lambda t, s: -loo.log_likelihood(t, s) - rows_log_likelihood(ev, t, s, rows), [start], tol)


FITS = {"evidence+nll": fit_evidence_nll, "loo+nll": fit_loo_nll, "predictive": fit_predictive}


#: ``"auto"``'s candidates, the first kept on a tie. ``"loo+nll"`` in place of ``"evidence+nll"`` was measured:
#: 0.045 better on the 1 × 50 UCI housing network, 0.025 worse on the 2 × 100 one (docs/tuning.md)
AUTO_CANDIDATES = ("evidence+nll", "predictive")


def cross_validate(search: SearchBox, ev: ValidationEvaluator, starts: dict[str, tuple[float, float]],
                    seed: int) -> str:
    """The candidate of :data:`AUTO_CANDIDATES` whose fits on K − 1 folds of the validation rows give the held-out
    fold the highest log likelihood, summed over the K folds (the first on a tie or with under 2·K rows)."""
    first, second = AUTO_CANDIDATES
    rows = len(ev.row_log_likelihoods(search.posterior.scale, *starts[first]))
    if rows < 2 * CV_FOLDS:
        return first
    fold = torch.randperm(rows, generator=torch.Generator().manual_seed(seed)) % CV_FOLDS
    held_out = {first: 0.0, second: 0.0}
    for k in range(CV_FOLDS):
        for name in held_out:
            tau, s2, _ = FITS[name](search, ev, fold != k, starts[name], CV_TOL)
            held_out[name] += rows_log_likelihood(ev, tau, s2, fold == k)
    return second if held_out[second] > held_out[first] else first
