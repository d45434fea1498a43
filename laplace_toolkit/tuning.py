"""Tuning the hyperparameters of a posterior: τ (``prior_precision``), the noise level σ² (``noise_scale``)
and N (``scale``), one small function per strategy:

- ``"loo"``: τ and σ² maximise the exact leave-one-out likelihood of the training data under the linearised network
  (:mod:`.leave_one_out`; a ``"lowrank"`` posterior with the exact Fisher of a Gaussian, or τ alone for a model
  that predicts its own noise); with σ² tuned, each layer's τ_l is then raised halfway (in log τ) to the larger of
  the network's :func:`largest_supported_prior` and the layer's own ``P_l / ‖θ*_l‖²``, and where the MAP does not
  interpolate (its :func:`interpolation_ratio` below :data:`INTERPOLATION_RATIO`) σ² is re-chosen at that τ
  (:mod:`.loo_tuning`, with its settings).
- ``"cluster_loo"``: the same likelihood with :data:`.loo_tuning.CLUSTER_FOLDS` clusters of samples left out in
  turn, the samples the kernel puts close together (:mod:`.kernel_folds`), so that a left-out sample has no
  near-twin left.
- ``"auto"`` without validation data (``tune(post)`` where the posterior holds the leave-one-out likelihood):
  ``"cluster_loo"`` when the MAP interpolates its training data (the evidence's σ² at least
  :data:`CLUSTER_RATIO` × the training residual σ²), else ``"loo"``.
- ``"evidence"`` (``tune(post)`` elsewhere): τ and σ² maximise the Laplace evidence of the training data
  (:mod:`.evidence`).
- ``"evidence+nll"``: τ and σ² maximise ``log p(D_train) + log p(D_val | D_train)``, the evidence plus the
  log predictive likelihood of the validation data; ``"loo+nll"`` the same with the leave-one-out likelihood in
  place of the evidence.
- ``"predictive"``: τ and σ² maximise ``log p(D_val | D_train)`` alone, the conditional marginal likelihood,
  with τ ≤ ``P / ‖θ*‖²`` (:func:`largest_supported_prior`) and σ² ≥ the MAP's training residual σ².
  When the MAP interpolates its training data, the evidence explains the held-out error as noise (KFAC's
  log-determinant counts more well-determined directions than there are data) or leaves the directions the
  data do not determine at a prior too wide; the validation likelihood does neither. The two bounds are what
  the training data still say: a prior tighter than the MAP's own weights would make them improbable, and the
  noise is no smaller than what the fit left on its own data; without them a validation split buys sharpness
  on its rows at the price of the variance away from them.
- ``"auto"`` with validation data (``tune(post, val_loader)``): ``"evidence+nll"`` or ``"predictive"``, whichever
  predicts held-out validation rows better in a K-fold cross-validation over the validation set, then refitted on
  all of it (docs/tuning.md has the measurements).
- ``"nll"`` (or ``"crps"``, ``"calibration"``, a callable): the paper's recipe, an Optuna study over (N, τ) by
  the validation objective alone, σ² fixed (:mod:`.study`).

``prior="layer"`` learns one τ_l per layer by the evidence (:mod:`.layer_prior`), ``noise="output"`` each
output's σ_d² (:mod:`.output_noise`). The validation objectives and their evaluator are in :mod:`.validation`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import optuna

from . import loo_tuning
from .evidence import (
    SearchBox,
    maximise_evidence,
    maximise_layer_evidence,
    maximise_output_noise_evidence,
    widened_noise_range,
)
from .interpolation import (
    CLUSTER_RATIO,
    INTERPOLATION_RATIO,
    InterpolationWarning,
    interpolation_ratio,
    warn_if_interpolating,
)
from .layer_prior import largest_supported_prior
from .leave_one_out import leave_one_out, leave_one_out_unavailable
from .loo_tuning import (
    leave_one_out_maximum,
    toward_supported_layer_priors,
    toward_supported_prior,
    tune_leave_one_out,
)
from .output_noise import set_output_noise
from .posterior import DEFAULT_METHOD, Posterior
from .study import best_trial, run_study
from .validation import OBJECTIVES, Objective, ValidationEvaluator, objective_function
from .validation_fits import FITS, cross_validate, evidence_start, rows_log_likelihood

__all__ = ["CLUSTER_RATIO", "GP_MIN_EVALUATION_SECONDS", "INTERPOLATION_RATIO", "OBJECTIVES", "InterpolationWarning",
           "TuneResult", "ValidationEvaluator", "default_sampler", "largest_supported_prior",
           "toward_supported_layer_priors", "toward_supported_prior", "tune"]

#: the leave-one-out strategies' settings, read where they are used, in :mod:`.loo_tuning`
_MOVED_TO_LOO_TUNING = ("CLUSTER_FOLDS", "CLUSTER_GRID_DECADES", "LOO_GRID_DECADES", "LOO_NOISE_GRID_DECADES",
                        "LOO_PRIOR_STEP", "LOO_STARTS")


def __getattr__(name: str) -> object:
    """``laplace_toolkit.tuning.LOO_PRIOR_STEP`` and the other leave-one-out settings: an ``AttributeError`` that
    names their module, so that code setting them here (where the strategy would not read them) fails loudly."""
    if name in _MOVED_TO_LOO_TUNING:
        raise AttributeError(f"laplace_toolkit.tuning.{name} is laplace_toolkit.loo_tuning.{name}: the leave-one-out "
                             f"strategies read their settings there")
    raise AttributeError(f"module 'laplace_toolkit.tuning' has no attribute {name!r}")


#: the default sampler is Optuna's GPSampler when one objective evaluation takes at least this long, TPE when
#: it is faster: GP's own cost, ≈ 0.1 s a trial on 2 cores, is then at most a fifth of the trial, while TPE's is
#: ≈ 5 ms (``benchmarks/bench_tuning.py``; docs/tuning.md has the measurements)
GP_MIN_EVALUATION_SECONDS = 0.5


def default_sampler(seed: int, evaluation_seconds: float) -> optuna.samplers.BaseSampler:
    """The sampler ``tune`` uses when none is given: ``GPSampler(seed)`` if one evaluation of the objective takes
    at least :data:`GP_MIN_EVALUATION_SECONDS`, else ``TPESampler(seed)``."""
    if evaluation_seconds >= GP_MIN_EVALUATION_SECONDS:
        return optuna.samplers.GPSampler(seed=seed)
    return optuna.samplers.TPESampler(seed=seed)


#: log-uniform search ranges: 14 orders of magnitude, covering the 8 seen in practice with margin
DEFAULT_SCALE_RANGE = (1e-4, 1e10)
DEFAULT_PRIOR_RANGE = (1e-4, 1e10)
#: the deterministic strategies, by their ``objective`` name
STRATEGIES = ("evidence", "loo", "cluster_loo", "evidence+nll", "loo+nll", "predictive", "auto")
#: ``tune``'s prior: one τ for every parameter, or one τ_l per layer learned by the evidence
PRIORS = ("scalar", "layer")
#: ``tune``'s noise: one level σ² with the ratios between the outputs fixed, or each output's σ_d² by the evidence
NOISES = ("shared", "output")


@dataclass
class TuneResult:
    """Best (N, τ, σ²) found, its objective value (minimised), the value at the starting point, the study."""

    scale: float
    prior_precision: float
    value: float
    initial_value: float
    study: optuna.Study | None  # None for the deterministic strategies (no Optuna trials)
    noise_scale: float = float("nan")
    sampler: str | None = None  # the Optuna sampler's class name (None for the deterministic strategies)
    objective: str = ""  # the strategy that set the result ("auto" names the one it chose)
    layer_prior_precision: dict[str, float] | None = None  # {layer: τ_l} with prior="layer" (τ: their geometric mean)

    def __post_init__(self) -> None:
        # the optimisers hand back NumPy or 0-d tensor scalars; the result holds plain floats, like the posterior
        for name in ("scale", "prior_precision", "value", "initial_value", "noise_scale"):
            setattr(self, name, float(getattr(self, name)))
        if self.layer_prior_precision is not None:
            self.layer_prior_precision = {k: float(v) for k, v in self.layer_prior_precision.items()}


def _check_range(name: str, r: tuple[float, float]) -> tuple[float, float]:
    try:
        lo, hi = float(r[0]), float(r[1])
    except (TypeError, ValueError, IndexError):
        raise TypeError(f"{name} must be a (low, high) pair of numbers, got {r!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo <= 0 or hi <= 0:
        raise ValueError(f"{name} bounds must be positive and finite, got {r!r}")
    if lo >= hi:
        raise ValueError(f"{name} needs low < high, got {r!r}")
    return lo, hi


def _tune_with_validation(search: SearchBox, ev: ValidationEvaluator, objective: str, seed: int) -> TuneResult:
    """The strategies that use the validation data (``"evidence+nll"``, ``"loo+nll"``, ``"predictive"``,
    ``"auto"``)."""
    post = search.posterior
    start = evidence_start(search)
    starts = {"evidence+nll": start, "predictive": start}
    if objective == "loo+nll":
        starts["loo+nll"] = leave_one_out_maximum(search, leave_one_out(post))[:2]
    if search.learn_noise:
        search = SearchBox(post, search.prior_bounds, True, widened_noise_range(post, ev.residual_noise_scale()))
    if objective == "auto":
        objective = cross_validate(search, ev, starts, seed)
    fit = FITS[objective]
    initial = -rows_log_likelihood(ev, post.prior_precision, post.noise_scale, None)
    if objective == "evidence+nll":
        initial -= post.log_evidence()
    elif objective == "loo+nll":
        initial -= leave_one_out(post).log_likelihood(post.prior_precision, post.noise_scale)
    tau, s2, value = fit(search, ev, None, starts[objective])
    post.prior_precision, post.noise_scale = tau, s2
    return TuneResult(post.scale, tau, value, initial, None, s2, objective=objective,
                      layer_prior_precision=_layer_priors(post))


def _layer_priors(post: Posterior) -> dict[str, float] | None:
    return None if post.hyperparameters.prior_ratios is None else post.layer_prior_precision


def _set_layer_priors(search: SearchBox) -> float:
    """``prior="layer"``: each layer's τ_l and σ² set to the maximum of the evidence with a prior precision per
    layer (:func:`laplace_toolkit.evidence.maximise_layer_evidence`); returns ``log Z`` there."""
    post = search.posterior
    best = maximise_layer_evidence(post, search.prior_bounds, learn_noise=search.learn_noise,
                                   noise_bounds=search.noise_bounds)
    post.layer_prior_precision = best.layer_prior_precision
    post.noise_scale = best.noise_scale
    return best.log_evidence


def _tune_evidence(search: SearchBox, layer: bool) -> TuneResult:
    """``"evidence"``: the maximum of the Laplace evidence (:func:`laplace_toolkit.evidence.maximise_evidence`), over
    one τ_l per layer with ``layer``."""
    post = search.posterior
    initial = -post.log_evidence()
    if layer:
        value = _set_layer_priors(search)
        if search.learn_noise:
            warn_if_interpolating(post)
        return TuneResult(post.scale, post.prior_precision, -value, initial, None, post.noise_scale,
                          objective="evidence", layer_prior_precision=_layer_priors(post))
    best = maximise_evidence(post, search.prior_bounds, learn_noise=search.learn_noise)
    post.prior_precision, post.noise_scale = best.prior_precision, best.noise_scale
    if search.learn_noise:
        warn_if_interpolating(post)
    return TuneResult(post.scale, best.prior_precision, -best.log_evidence, initial, None, best.noise_scale,
                      objective="evidence")


def _tune_output_noise(post: Posterior, objective: object, prior: str, learn_noise: bool,
                       prior_range: tuple[float, float]) -> TuneResult:
    """``noise="output"``: τ and each output's σ_d² at the maximum of the evidence
    (:func:`laplace_toolkit.evidence.maximise_output_noise_evidence`)."""
    if not post.likelihood.learns_noise:
        raise ValueError(f"noise='output' learns each output's noise level σ_d², which "
                         f"{type(post.likelihood).__name__} does not have (a model that predicts its own noise, or "
                         f"a fixed one)")
    if objective != "evidence" or prior != "scalar" or not learn_noise:
        raise ValueError(f"noise='output' learns each output's noise by the evidence: it needs objective='evidence' "
                         f"(no val_loader), prior='scalar' and learn_noise=True, got objective={objective!r}, "
                         f"prior={prior!r}, learn_noise={learn_noise}")
    if post.output_curvature is None:
        raise ValueError("noise='output' needs a posterior fitted with fit_laplace(..., output_noise=True)")
    initial = -post.log_evidence()
    best = maximise_output_noise_evidence(post, prior_range)
    post.layer_prior_precision = None
    set_output_noise(post, best.noise_variance)
    post.prior_precision = best.prior_precision
    return TuneResult(post.scale, best.prior_precision, -best.log_evidence, initial, None, post.noise_scale,
                      objective="evidence")


def tune(posterior: Posterior, val_loader: Iterable | None = None, n_trials: int = 50,
         objective: str | Objective | None = None,
         n_samples: int = 30, seed: int = 0, storage: str | optuna.storages.BaseStorage | None = None,
         study_name: str | None = None, scale_range: tuple[float, float] = DEFAULT_SCALE_RANGE,
         prior_range: tuple[float, float] = DEFAULT_PRIOR_RANGE, sampler: optuna.samplers.BaseSampler | None = None,
         pruner: optuna.pruners.BasePruner | None = None, timeout: float | None = None,
         progress: bool = True, method: str | None = None, learn_noise: bool = True,
         heartbeat_interval: int | None = 30, grace_period: int | None = None, max_retry: int = 3,
         prior: str = "scalar", noise: str = "shared") -> TuneResult:
    """Tune the posterior's hyperparameters and set them on it; the obvious call needs no keyword.

    ``tune(post)``: τ and the noise level σ² maximise the leave-one-out likelihood of the training data
    (``objective="auto"``, where the posterior holds what it needs: ``"lowrank"``, the default structure where its
    rows fit, with the exact Fisher of a :class:`GaussianLikelihood`, or of a model that predicts its own noise
    such as a ``HeteroscedasticGaussianLikelihood``'s, where τ alone is tuned), with single samples left out
    (``"loo"``) or, when the evidence's σ² is ≥ :data:`CLUSTER_RATIO` × the MAP's training residual σ² (the MAP
    interpolates its data), clusters of them (``"cluster_loo"``); else the Laplace evidence
    (``"evidence"``, also the default with ``prior="layer"`` or ``noise="output"``), which warns
    (:class:`InterpolationWarning`) when its σ² is ≥ :data:`INTERPOLATION_RATIO` × the training residual σ².
    No validation data; N stays.
    ``tune(post, val_loader)``: τ and σ² by ``objective="auto"``: the evidence plus the validation log
    likelihood, or the validation log likelihood alone, whichever cross-validates better on the validation
    rows (the second wins when the MAP interpolates its training data; N stays).
    ``tune(post, prior="layer")``: one prior precision τ_l per layer (a module's parameters) and σ² maximise the
    evidence (docs/api.md, "Per-layer prior precision").

    Args:
        prior: ``"scalar"`` (default): one τ for every Bayesian parameter (a posterior's per-layer precisions are
            replaced by one). ``"layer"``: τ_l per layer by the evidence (L-BFGS-B with autograd gradients; a full
            block costs one O(P³) Cholesky factor per evaluation); with a validation objective the evidence sets
            the ratios ``τ_l / τ`` and the objective then tunes the common level τ (and σ² or N as it does).
        noise: ``"shared"`` (default): one level σ², the ratios between the outputs as the likelihood holds them.
            ``"output"``: each output's σ_d² and τ by the evidence (``objective="evidence"``, ``prior="scalar"``;
            a posterior fitted with ``fit_laplace(..., output_noise=True)``); ``noise_scale`` is then the
            geometric mean of the σ_d² and ``posterior.noise_variance`` holds them.
        objective: default ``"auto"`` (without ``val_loader`` where the leave-one-out likelihood is available and
            with ``prior="scalar"``, ``noise="shared"``, else ``"evidence"``). Deterministic strategies over (τ, σ²):
            ``"evidence"``, ``"loo"`` (``Σ_i log p(y_i | D_−i)`` of the training data,
            :mod:`laplace_toolkit.leave_one_out`), ``"cluster_loo"`` (the same with :data:`.loo_tuning.CLUSTER_FOLDS`
            clusters of samples left out in turn, :mod:`laplace_toolkit.kernel_folds`, and σ² ≥ the training
            residual σ²), ``"evidence+nll"`` (``log p(D_train) + log p(D_val | D_train)``), ``"loo+nll"`` (the
            leave-one-out likelihood plus ``log p(D_val | D_train)``),
            ``"predictive"`` (``log p(D_val | D_train)``, τ ≤ ``P / ‖θ*‖²`` and σ² ≥ the training residual σ²),
            ``"auto"`` (with ``val_loader``: ``"evidence+nll"`` or ``"predictive"`` by a
            :data:`.validation_fits.CV_FOLDS`-fold cross-validation; without: ``"cluster_loo"`` or ``"loo"`` by
            :data:`CLUSTER_RATIO`). The
            paper's recipe, an Optuna study over (N, τ) by a validation objective alone (σ² fixed): ``"nll"``
            (Gaussian NLL of ``total_variance``), ``"crps"``, ``"calibration"`` (miscalibration area), or a
            callable ``(Prediction, targets) -> float``; always minimised.
        method: the predictive the validation objective is computed with, ``"glm"`` or ``"mc"`` (default: the
            posterior's default predictive, :data:`laplace_toolkit.posterior.DEFAULT_METHOD`).
        learn_noise: learn σ² with τ (the deterministic strategies); false keeps ``posterior.noise_scale``.
        n_trials: Optuna trials run by this call (a resumed or shared study keeps its earlier trials).
        n_samples: posterior samples per MC prediction (the paper's T = 30).
        seed: the seed of those samples, of the cross-validation folds and of the default sampler.
        storage: None (in memory) or an Optuna storage URL, e.g. ``"sqlite:///tune.db"``: resumable,
            and several processes may tune one study together.
        study_name: the study's name in ``storage`` (default ``"laplace_toolkit"``).
        scale_range: log-uniform range of N (default 1e-4 … 1e10).
        prior_range: log-uniform range of τ (default 1e-4 … 1e10).
        sampler: default by the cost of one evaluation of the objective (the starting point's, timed):
            ``GPSampler(seed=seed)`` from :data:`GP_MIN_EVALUATION_SECONDS` up, ``TPESampler(seed=seed)`` below
            (GP's own cost per trial would dominate a cheap trial). ``TuneResult.sampler`` names the one used.
        pruner: default none (``optuna.pruners`` prune over validation batches).
        timeout: seconds for this call.
        progress: Optuna's progress bar.
        heartbeat_interval: with a storage URL, each worker sends a heartbeat every this many seconds (None: off).
        grace_period: a trial whose worker fell silent this long (default 2 × the interval) is failed by the
            next worker.
        max_retry: how many times such a trial is retried.

    The first Optuna trial of a new study is the posterior's current (N, τ). A trial whose objective turns NaN
    or inf stops at that validation batch and is recorded with the worst finite value so far (user attribute
    ``non_finite``), so the sampler avoids the region; it is never the tuned result. ``TuneResult.value`` is
    the minimised objective (−log Z, −log Z − log p(D_val) or −log p(D_val) for the deterministic strategies;
    ``TuneResult.objective`` names the strategy that set it).
    """
    s_lo, s_hi = _check_range("scale_range", scale_range)
    p_lo, p_hi = _check_range("prior_range", prior_range)
    if not isinstance(n_trials, int) or n_trials < 1:
        raise ValueError(f"n_trials must be a positive integer, got {n_trials!r}")
    if objective is None:
        objective = "auto" if val_loader is not None else \
            "auto" if (noise, prior) == ("shared", "scalar") and leave_one_out_unavailable(posterior) is None \
            else "evidence"
    method = DEFAULT_METHOD if method is None else method
    learn_noise = learn_noise and posterior.likelihood.learns_noise  # a heteroscedastic model has no σ² to learn
    if prior not in PRIORS:
        raise ValueError(f"prior={prior!r} is not one of {PRIORS}")
    if noise not in NOISES:
        raise ValueError(f"noise={noise!r} is not one of {NOISES}")
    if isinstance(objective, str) and objective == "evidence" and val_loader is not None:
        raise ValueError("objective='evidence' maximises the evidence of the training data; it takes no val_loader "
                         "(the validation strategies are 'auto', 'evidence+nll' and 'predictive')")
    if noise == "output":
        return _tune_output_noise(posterior, objective, prior, learn_noise, (p_lo, p_hi))
    if isinstance(objective, str) and objective in STRATEGIES:
        optuna_only = {"storage": storage, "study_name": study_name, "sampler": sampler, "pruner": pruner}
        given = [k for k, v in optuna_only.items() if v is not None]
        if given:
            raise ValueError(f"{', '.join(given)} apply to an Optuna study (objective='nll', 'crps', 'calibration' "
                             f"or a callable), not to objective={objective!r}")
        search = SearchBox(posterior, (p_lo, p_hi), learn_noise)
        if objective == "evidence":
            posterior.layer_prior_precision = None  # one τ (kept) unless the layers' are learned
            return _tune_evidence(search, prior == "layer")
        ratio = None
        if objective == "auto" and val_loader is None:
            if leave_one_out_unavailable(posterior) is not None:
                raise ValueError(f"objective='auto' without a val_loader chooses between 'loo' and 'cluster_loo', "
                                 f"which this posterior does not hold: {leave_one_out_unavailable(posterior)}")
            ratio = interpolation_ratio(posterior, search.prior_bounds) if search.learn_noise else math.inf
            objective = "cluster_loo" if search.learn_noise and ratio >= CLUSTER_RATIO else "loo"
        if objective in ("loo", "cluster_loo"):
            if val_loader is not None:
                raise ValueError(f"objective={objective!r} scores the training data by leaving samples out; it takes "
                                 f"no val_loader (the validation strategies are 'auto', 'evidence+nll' and "
                                 f"'predictive')")
            if ratio is None:
                ratio = interpolation_ratio(posterior, search.prior_bounds) if search.learn_noise else math.inf
            posterior.layer_prior_precision = None
            if prior == "layer":
                _set_layer_priors(search)
            folds = loo_tuning.CLUSTER_FOLDS if objective == "cluster_loo" else None
            tau, s2, value, initial = tune_leave_one_out(search, folds, ratio)
            return TuneResult(posterior.scale, tau, value, initial, None, s2, objective=objective,
                              layer_prior_precision=_layer_priors(posterior))
        if val_loader is None:
            raise ValueError(f"objective={objective!r} needs a val_loader")
        posterior.layer_prior_precision = None
        if prior == "layer":
            _set_layer_priors(search)
        evaluator = ValidationEvaluator(posterior, val_loader, n_samples, seed, method)
        return _tune_with_validation(search, evaluator, objective, seed)
    if val_loader is None:
        raise ValueError(f"objective={objective!r} needs a val_loader")
    fn = objective_function(objective)
    posterior.layer_prior_precision = None
    if prior == "layer":
        _set_layer_priors(SearchBox(posterior, (p_lo, p_hi), learn_noise))
    evaluator = ValidationEvaluator(posterior, val_loader, n_samples, seed, method)
    choose = sampler or (lambda seconds: default_sampler(seed, seconds))
    name = objective if isinstance(objective, str) else getattr(objective, "__name__", "callable")
    study, initial, sampler_name = run_study(evaluator, fn, n_trials, (s_lo, s_hi), (p_lo, p_hi), storage,
                                             study_name, choose, pruner, timeout, progress, heartbeat_interval,
                                             grace_period, max_retry, objective=name)
    best = best_trial(study)
    posterior.scale = 10.0 ** best.params["log10_scale"]
    posterior.prior_precision = 10.0 ** best.params["log10_prior"]
    assert best.value is not None  # a completed trial
    return TuneResult(posterior.scale, posterior.prior_precision, float(best.value), initial, study,
                      posterior.noise_scale, sampler_name, objective=name,
                      layer_prior_precision=_layer_priors(posterior))
