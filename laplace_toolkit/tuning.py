"""Tuning the hyperparameters of a posterior: τ (``prior_precision``), the noise level σ² (``noise_scale``)
and N (``scale``).

- ``tune(post)``: τ and σ² maximise the Laplace evidence of the training data (:mod:`.evidence`).
- ``tune(post, val_loader)``: τ and σ² maximise the evidence of the training data plus the log predictive
  likelihood of the validation data, ``log p(D_train) + log p(D_val | D_train) ≈ log p(D_train ∪ D_val)``:
  the validation data informs the choice without being able to shrink the variance where it has no points.
- ``objective="nll"`` (or ``"crps"``, ``"calibration"``, a callable): the paper's recipe, an Optuna study
  over (N, τ) by the validation objective alone, σ² fixed.

A trial never touches the training data, never refits and never re-decomposes: the validation batches
and the posterior's standard-normal draws are fixed once (common random numbers), so the objective is
a deterministic, smooth function of the hyperparameters, and a trial costs one prediction over the
validation set (one re-contraction of fixed Jacobians for the GLM predictive).
"""

from __future__ import annotations

import inspect
import math
import os
import socket
import time
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import optuna
import torch
from scipy import optimize
from torch import Tensor

from . import metrics
from .batches import check_finite, concat_outputs, eval_mode, input_tensors, split_batch, to_device
from .evidence import maximise_evidence, noise_range
from .linearized import glm_variance, linearise_chunks
from .options import PredictiveMethod
from .posterior import DEFAULT_METHOD, Posterior
from .predictive import Prediction

Objective = Callable[[Prediction, Tensor], float]

#: the default sampler is Optuna's GPSampler when one objective evaluation takes at least this long, TPE when
#: it is faster: GP's own cost, ≈ 0.1 s a trial on 2 cores, is then at most a fifth of the trial, while TPE's is
#: ≈ 5 ms (``benchmarks/bench_tuning.py``; docs/tuning.md has the measurements)
GP_MIN_EVALUATION_SECONDS = 0.5

#: log-uniform search ranges: 14 orders of magnitude, covering the 8 seen in practice with margin
DEFAULT_SCALE_RANGE = (1e-4, 1e10)
DEFAULT_PRIOR_RANGE = (1e-4, 1e10)


def _nll(pred: Prediction, y: Tensor) -> float:
    return float(metrics.gaussian_nll(pred.mean, pred.total_variance, y))


def _crps(pred: Prediction, y: Tensor) -> float:
    return float(metrics.crps(pred.mean, pred.total_variance, y))


def _calibration(pred: Prediction, y: Tensor) -> float:
    return float(metrics.miscalibration_area(pred.mean, pred.total_variance, y))


OBJECTIVES: dict[str, Objective] = {"nll": _nll, "crps": _crps, "calibration": _calibration}


@dataclass
class TuneResult:
    """Best (N, τ, σ²) found, its objective value (minimised), the value at the starting point, the study."""

    scale: float
    prior_precision: float
    value: float
    initial_value: float
    study: optuna.Study | None  # None for the evidence objectives (no Optuna trials)
    noise_scale: float = float("nan")
    sampler: str | None = None  # the Optuna sampler's class name (None for the evidence objectives)


def default_sampler(seed: int, evaluation_seconds: float) -> optuna.samplers.BaseSampler:
    """The sampler ``tune`` uses when none is given: ``GPSampler(seed)`` if one evaluation of the objective takes
    at least :data:`GP_MIN_EVALUATION_SECONDS`, else ``TPESampler(seed)``."""
    if evaluation_seconds >= GP_MIN_EVALUATION_SECONDS:
        return optuna.samplers.GPSampler(seed=seed)
    return optuna.samplers.TPESampler(seed=seed)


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


def _objective_fn(objective: str | Objective) -> Objective:
    if callable(objective):
        return objective
    if objective not in OBJECTIVES:
        raise ValueError(f"objective={objective!r} is not one of {tuple(OBJECTIVES)} or a callable")
    return OBJECTIVES[objective]


class ValidationEvaluator:
    """Evaluates (N, τ) on fixed validation batches with fixed noise draws (common random numbers)."""

    def __init__(self, posterior: Posterior, val_loader: Iterable, n_samples: int = 30, seed: int = 0,
                 method: str = DEFAULT_METHOD):
        device = posterior.map_params[posterior.names[0]].device
        self.posterior = posterior
        self.batches = []
        for i, item in enumerate(val_loader):
            x, y = split_batch(item, i)
            check_finite(input_tensors(x), "validation inputs", i)  # before tuning changes anything
            check_finite([y], "validation targets", i)
            self.batches.append((to_device(x, device), y.to(device)))
        if not self.batches:
            raise ValueError("the validation loader yielded no batch")
        self.targets = concat_outputs([y for _, y in self.batches])
        self.method = PredictiveMethod.check(method, "method")
        if method == "glm":  # Jacobians do not depend on (N, τ): computed once, re-contracted per trial
            with eval_mode(posterior.model):
                self.linearised = [linearise_chunks(posterior, x) for x, _ in self.batches]
        else:
            self.noise = posterior.noise(n_samples, seed)

    def predictions(self, scale: float, prior_precision: float,
                    noise_scale: float | None = None) -> Iterable[Prediction]:
        """One :class:`Prediction` per validation batch, for the given (N, τ, σ²) (σ² default: the posterior's)."""
        post = self.posterior
        s2 = post.noise_scale if noise_scale is None else noise_scale
        if self.method == "glm":
            noise = post.noise_variance_at(s2)
            for chunks in self.linearised:
                mean = torch.cat([c.mean for c in chunks])
                var = glm_variance(post, chunks, scale, prior_precision, s2)
                yield post.likelihood.glm_prediction(mean, var, noise)
            return
        dev = post.deviations(self.noise, scale, prior_precision, s2)
        mp = post.map_params
        params = {k: mp[k] + d.to(mp[k]) for k, d in dev.items()}
        for x, _ in self.batches:
            yield post.predict_with(x, params, noise_scale=s2)

    def log_likelihood(self, scale: float, prior_precision: float, noise_scale: float | None = None) -> float:
        """``Σ log N(y; mean, total_variance)`` over every validation element (the predictive log likelihood)."""
        pred = _cat(list(self.predictions(scale, prior_precision, noise_scale)))
        return -_nll(pred, self.targets) * self.targets.numel()

    def evaluate(self, scale: float, prior_precision: float, objective: str | Objective = "nll",
                 report: Callable[[float, int], None] | None = None, noise_scale: float | None = None) -> float:
        """The objective over the whole validation set; ``report(value_so_far, step)`` after each batch."""
        fn = _objective_fn(objective)
        preds: list[Prediction] = []
        for step, pred in enumerate(self.predictions(scale, prior_precision, noise_scale)):
            preds.append(pred)
            if report is not None and step < len(self.batches) - 1:
                report(fn(_cat(preds), concat_outputs([y for _, y in self.batches[:step + 1]])), step)
        return fn(_cat(preds), self.targets)


def _cat(preds: list[Prediction]) -> Prediction:
    if len(preds) == 1:
        return preds[0]
    return Prediction(concat_outputs([p.mean for p in preds]), concat_outputs([p.variance for p in preds]),
                      concat_outputs([p.total_variance for p in preds]))


def _rdb_storage(url: str, heartbeat_interval: int | None, grace_period: int | None,
                 max_retry: int) -> optuna.storages.RDBStorage:
    """An RDB storage whose workers send heartbeats: the trial of a worker that died (no heartbeat for
    ``grace_period`` s) is failed by the next worker and retried up to ``max_retry`` times."""
    if heartbeat_interval is None:
        return optuna.storages.RDBStorage(url)
    params = inspect.signature(optuna.storages.RDBStorage.__init__).parameters
    retry: Any
    with warnings.catch_warnings():  # Optuna marks heartbeats experimental; they are what makes workers mortal
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        if "heartbeat_stale_trial_callback" in params and hasattr(optuna.storages,
                                                                 "RetryHeartbeatStaleTrialCallback"):
            retry = {"heartbeat_stale_trial_callback": optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry)}
        else:  # Optuna < 5
            retry = {"failed_trial_callback": optuna.storages.RetryFailedTrialCallback(max_retry)}
        return optuna.storages.RDBStorage(url, heartbeat_interval=heartbeat_interval, grace_period=grace_period,
                                          **retry)


def _open_study(storage, study_name: str | None, sampler, pruner, attempts: int = 8,
                heartbeat_interval: int | None = None, grace_period: int | None = None,
                max_retry: int = 3) -> optuna.Study:
    """Create or load the study (a URL becomes a heartbeat RDB storage); retried because workers that create
    one new SQLite file at the same moment race in Optuna's schema set-up (``UNIQUE constraint failed:
    alembic_version``)."""
    name = study_name or ("laplace_toolkit" if storage is not None else None)
    for attempt in range(attempts):
        try:
            store = _rdb_storage(storage, heartbeat_interval, grace_period, max_retry) \
                if isinstance(storage, str) else storage
            return optuna.create_study(storage=store, study_name=name, load_if_exists=storage is not None,
                                       direction="minimize", sampler=sampler, pruner=pruner)
        except Exception as e:  # sqlalchemy's IntegrityError / OperationalError, without importing it
            if storage is None or attempt == attempts - 1 or "sqlalchemy" not in type(e).__module__:
                raise
            time.sleep(0.2 * (attempt + 1))
    raise AssertionError("unreachable")


def _joint_evidence(posterior: Posterior, evaluator: ValidationEvaluator, prior_range: tuple[float, float],
                    learn_noise: bool, start: tuple[float, float], tol: float = 1e-4) -> tuple[float, float, float]:
    """``(τ, σ², value)`` minimising ``−log Z(τ, σ²) − log p(D_val | τ, σ²)`` by Nelder–Mead from ``start``."""
    p_lo, p_hi = (math.log10(b) for b in prior_range)
    n_lo, n_hi = (math.log10(b) for b in noise_range(posterior))

    fixed_noise = math.log10(posterior.noise_scale)

    def f(z) -> float:
        tau, s2 = 10.0 ** z[0], 10.0 ** (z[1] if learn_noise else fixed_noise)
        value = -posterior.log_evidence(None, tau, s2) - evaluator.log_likelihood(posterior.scale, tau, s2)
        return value if math.isfinite(value) else 1e300

    z0 = [math.log10(start[0]), min(max(math.log10(start[1]), n_lo), n_hi)][:2 if learn_noise else 1]
    bounds = [(p_lo, p_hi), (n_lo, n_hi)][:len(z0)]
    res = optimize.minimize(f, z0, method="Nelder-Mead", bounds=bounds,
                            options={"xatol": tol, "fatol": 1e-9, "maxiter": 400})
    best = list(res.x) if res.fun <= f(z0) else z0
    s2 = 10.0 ** best[1] if learn_noise else posterior.noise_scale
    return 10.0 ** best[0], s2, float(f(best))


def tune(posterior: Posterior, val_loader: Iterable | None = None, n_trials: int = 50,
         objective: str | Objective | None = None,
         n_samples: int = 30, seed: int = 0, storage: str | optuna.storages.BaseStorage | None = None,
         study_name: str | None = None, scale_range: tuple[float, float] = DEFAULT_SCALE_RANGE,
         prior_range: tuple[float, float] = DEFAULT_PRIOR_RANGE, sampler: optuna.samplers.BaseSampler | None = None,
         pruner: optuna.pruners.BasePruner | None = None, timeout: float | None = None,
         progress: bool = True, method: str | None = None, learn_noise: bool = True,
         heartbeat_interval: int | None = 30, grace_period: int | None = None, max_retry: int = 3) -> TuneResult:
    """Tune the posterior's hyperparameters and set them on it; the obvious call needs no keyword.

    ``tune(post)``: τ and the noise level σ² maximise the Laplace evidence (no validation data; N stays).
    ``tune(post, val_loader)``: τ and σ² maximise the evidence plus the validation log likelihood
    (``objective="evidence+nll"``), which uses the validation data without letting an in-range split
    shrink the variance away from the data.

    Args:
        objective: default ``"evidence"`` without and ``"evidence+nll"`` with ``val_loader``. The paper's
            recipe, an Optuna study over (N, τ) by a validation objective alone (σ² fixed): ``"nll"``
            (Gaussian NLL of ``total_variance``), ``"crps"``, ``"calibration"`` (miscalibration area), or a
            callable ``(Prediction, targets) -> float``; always minimised.
        method: the predictive the validation objective is computed with, ``"glm"`` or ``"mc"`` (default: the
            posterior's default predictive, :data:`laplace_toolkit.posterior.DEFAULT_METHOD`).
        learn_noise: learn σ² with τ (the evidence objectives); false keeps ``posterior.noise_scale``.
        n_trials: Optuna trials run by this call (a resumed or shared study keeps its earlier trials).
        n_samples: posterior samples per MC prediction (the paper's T = 30).
        seed: the seed of those samples and of the default sampler.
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

    The first Optuna trial of a new study is the posterior's current (N, τ). NaN or inf objective values
    mark a trial as failed; the study goes on. ``TuneResult.value`` is the minimised objective (for the
    evidence objectives: −log Z, and −log Z − log p(D_val) for ``"evidence+nll"``).
    """
    s_lo, s_hi = _check_range("scale_range", scale_range)
    p_lo, p_hi = _check_range("prior_range", prior_range)
    if not isinstance(n_trials, int) or n_trials < 1:
        raise ValueError(f"n_trials must be a positive integer, got {n_trials!r}")
    if objective is None:
        objective = "evidence" if val_loader is None else "evidence+nll"
    method = DEFAULT_METHOD if method is None else method
    learn_noise = learn_noise and posterior.likelihood.learns_noise  # a heteroscedastic model has no σ² to learn
    if objective in ("evidence", "evidence+nll"):
        optuna_only = {"storage": storage, "study_name": study_name, "sampler": sampler, "pruner": pruner}
        given = [k for k, v in optuna_only.items() if v is not None]
        if given:
            raise ValueError(f"{', '.join(given)} apply to an Optuna study (objective='nll', 'crps', 'calibration' "
                             f"or a callable), not to objective={objective!r}")
        initial_evidence = -posterior.log_evidence()
        best = maximise_evidence(posterior, (p_lo, p_hi), learn_noise=learn_noise)
        if objective == "evidence":
            posterior.prior_precision, posterior.noise_scale = best.prior_precision, best.noise_scale
            return TuneResult(posterior.scale, best.prior_precision, -best.log_evidence, initial_evidence, None,
                              best.noise_scale)
        if val_loader is None:
            raise ValueError("objective='evidence+nll' needs a val_loader")
        evaluator = ValidationEvaluator(posterior, val_loader, n_samples, seed, method)
        initial = initial_evidence - evaluator.log_likelihood(posterior.scale, posterior.prior_precision)
        tau, s2, value = _joint_evidence(posterior, evaluator, (p_lo, p_hi), learn_noise,
                                         (best.prior_precision, best.noise_scale))
        posterior.prior_precision, posterior.noise_scale = tau, s2
        return TuneResult(posterior.scale, tau, value, initial, None, s2)
    if val_loader is None:
        raise ValueError(f"objective={objective!r} needs a val_loader")
    fn = _objective_fn(objective)
    evaluator = ValidationEvaluator(posterior, val_loader, n_samples, seed, method)
    start = (posterior.scale, posterior.prior_precision)
    t0 = time.perf_counter()
    initial = evaluator.evaluate(*start, fn)
    if sampler is None:
        sampler = default_sampler(seed, time.perf_counter() - t0)

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = _open_study(storage, study_name, sampler,
                        pruner or optuna.pruners.NopPruner(), heartbeat_interval=heartbeat_interval,
                        grace_period=grace_period, max_retry=max_retry)
    if not study.trials and s_lo <= start[0] <= s_hi and p_lo <= start[1] <= p_hi:
        study.enqueue_trial({"log10_scale": math.log10(start[0]), "log10_prior": math.log10(start[1])})

    def run(trial: optuna.Trial) -> float:
        log_n = trial.suggest_float("log10_scale", math.log10(s_lo), math.log10(s_hi))
        log_t = trial.suggest_float("log10_prior", math.log10(p_lo), math.log10(p_hi))

        def report(value: float, step: int) -> None:
            if math.isfinite(value):
                trial.report(value, step)
                if trial.should_prune():
                    raise optuna.TrialPruned()

        trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
        value = evaluator.evaluate(10.0 ** log_n, 10.0 ** log_t, fn, report)
        return value if math.isfinite(value) else float("nan")  # NaN → the trial is recorded as failed

    study.optimize(run, n_trials=n_trials, timeout=timeout, show_progress_bar=progress,
                   catch=(FloatingPointError, ValueError))
    completed = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not completed:
        raise RuntimeError("no tuning trial completed; the posterior keeps its (N, tau)")
    best_trial = study.best_trial
    posterior.scale = 10.0 ** best_trial.params["log10_scale"]
    posterior.prior_precision = 10.0 ** best_trial.params["log10_prior"]
    assert best_trial.value is not None  # a completed trial
    return TuneResult(posterior.scale, posterior.prior_precision, float(best_trial.value), initial, study,
                      posterior.noise_scale, type(sampler).__name__)
