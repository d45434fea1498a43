"""Optuna tuning of N (``scale``) and τ (``prior_precision``) on a validation split.

A trial never touches the training data, never refits and never re-decomposes: the validation batches
and the posterior's standard-normal draws are fixed once (common random numbers), so the objective is
a deterministic, smooth function of (N, τ), and a trial costs one prediction over the validation set.
"""

from __future__ import annotations

import math
import os
import socket
import time
from dataclasses import dataclass
from typing import Callable, Iterable

import optuna
from torch import Tensor

from . import metrics
from .batches import concat_outputs, split_batch, to_device
from .evidence import maximise_evidence
from .linearized import jacobian_variance, jacobians
from .posterior import Posterior
from .predictive import Prediction, eval_mode

Objective = Callable[[Prediction, Tensor], float]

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
    """Best (N, τ) found, its objective value, the value at the posterior's starting (N, τ), the study."""

    scale: float
    prior_precision: float
    value: float
    initial_value: float
    study: optuna.Study | None  # None for objective="evidence" (no trials)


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
                 method: str = "mc"):
        device = posterior.map_params[posterior.names[0]].device
        self.posterior = posterior
        self.batches = []
        for i, item in enumerate(val_loader):
            x, y = split_batch(item, i)
            self.batches.append((to_device(x, device), y.to(device)))
        if not self.batches:
            raise ValueError("the validation loader yielded no batch")
        self.targets = concat_outputs([y for _, y in self.batches])
        if method not in ("mc", "glm"):
            raise ValueError(f"method must be 'mc' or 'glm', got {method!r}")
        self.method = method
        if method == "glm":  # Jacobians do not depend on (N, τ): computed once, re-contracted per trial
            with eval_mode(posterior.model):
                self.jacobians = [jacobians(posterior, x) for x, _ in self.batches]
        else:
            self.noise = posterior.noise(n_samples, seed)

    def predictions(self, scale: float, prior_precision: float) -> Iterable[Prediction]:
        """One :class:`Prediction` per validation batch, for the given (N, τ)."""
        if self.method == "glm":
            noise = self.posterior.noise_variance
            for mean, chunks in self.jacobians:
                var = jacobian_variance(self.posterior, chunks, mean.shape[1:], scale, prior_precision)
                yield Prediction(mean, var, var + noise.to(mean))
            return
        dev = self.posterior.deviations(self.noise, scale, prior_precision)
        mp = self.posterior.map_params
        params = {k: mp[k] + d.to(mp[k]) for k, d in dev.items()}
        for x, _ in self.batches:
            yield self.posterior.predict_with(x, params)

    def evaluate(self, scale: float, prior_precision: float, objective: str | Objective = "nll",
                 report: Callable[[float, int], None] | None = None) -> float:
        """The objective over the whole validation set; ``report(value_so_far, step)`` after each batch."""
        fn = _objective_fn(objective)
        preds: list[Prediction] = []
        for step, pred in enumerate(self.predictions(scale, prior_precision)):
            preds.append(pred)
            if report is not None and step < len(self.batches) - 1:
                report(fn(_cat(preds), concat_outputs([y for _, y in self.batches[:step + 1]])), step)
        return fn(_cat(preds), self.targets)


def _cat(preds: list[Prediction]) -> Prediction:
    if len(preds) == 1:
        return preds[0]
    return Prediction(concat_outputs([p.mean for p in preds]), concat_outputs([p.variance for p in preds]),
                      concat_outputs([p.total_variance for p in preds]))


def _open_study(storage, study_name: str | None, sampler, pruner, attempts: int = 8) -> optuna.Study:
    """Create or load the study; retried because workers that create one new SQLite file at the same
    moment race in Optuna's schema set-up (``UNIQUE constraint failed: alembic_version``)."""
    name = study_name or ("laplace_toolkit" if storage is not None else None)
    for attempt in range(attempts):
        try:
            return optuna.create_study(storage=storage, study_name=name, load_if_exists=storage is not None,
                                       direction="minimize", sampler=sampler, pruner=pruner)
        except Exception as e:  # sqlalchemy's IntegrityError / OperationalError, without importing it
            if storage is None or attempt == attempts - 1 or "sqlalchemy" not in type(e).__module__:
                raise
            time.sleep(0.2 * (attempt + 1))
    raise AssertionError("unreachable")


def tune(posterior: Posterior, val_loader: Iterable | None = None, n_trials: int = 50,
         objective: str | Objective = "nll",
         n_samples: int = 30, seed: int = 0, storage: str | optuna.storages.BaseStorage | None = None,
         study_name: str | None = None, scale_range: tuple[float, float] = DEFAULT_SCALE_RANGE,
         prior_range: tuple[float, float] = DEFAULT_PRIOR_RANGE, sampler: optuna.samplers.BaseSampler | None = None,
         pruner: optuna.pruners.BasePruner | None = None, timeout: float | None = None,
         progress: bool = True, method: str = "mc") -> TuneResult:
    """Tune N and τ by minimising ``objective`` on ``val_loader``; sets them on ``posterior``.

    Args:
        objective: ``"nll"`` (Gaussian NLL of ``total_variance``), ``"crps"``, ``"calibration"``
            (miscalibration area), or a callable ``(Prediction, targets) -> float``; always minimised.
            ``"evidence"``: τ maximising ``posterior.log_evidence()`` at the current N (no validation data,
            no trials; ``value`` is −log evidence). ``"evidence+nll"``: τ by the evidence, then N alone by
            validation NLL (see docs/tuning.md for when to prefer which).
        method: the predictive the validation objective is computed with, ``"mc"`` or ``"glm"``.
        n_trials: trials run by this call (a resumed or shared study keeps its earlier trials).
        n_samples, seed: posterior samples per prediction (the paper's T = 30) and their seed.
        storage: None (in memory) or an Optuna storage URL, e.g. ``"sqlite:///tune.db"``: resumable,
            and several processes may tune one study together.
        study_name: the study's name in ``storage`` (default ``"laplace_toolkit"``).
        scale_range, prior_range: log-uniform ranges for N and τ (default 1e-4 … 1e10 each).
        sampler: default ``GPSampler(seed=seed)`` (Gaussian-process Bayesian optimisation: the
            objective is smooth and deterministic); pruner: default none (``optuna.pruners`` prune
            over validation batches).
        timeout: seconds for this call. progress: Optuna's progress bar.

    The first trial of a new study is the posterior's current (N, τ), so the result is never worse
    than the starting point. NaN or inf objective values mark a trial as failed; the study goes on.
    """
    s_lo, s_hi = _check_range("scale_range", scale_range)
    p_lo, p_hi = _check_range("prior_range", prior_range)
    if not isinstance(n_trials, int) or n_trials < 1:
        raise ValueError(f"n_trials must be a positive integer, got {n_trials!r}")
    fixed_prior = None
    if objective in ("evidence", "evidence+nll"):
        initial_evidence = posterior.log_evidence()
        fixed_prior, log_z = maximise_evidence(posterior, (p_lo, p_hi))
        if objective == "evidence":
            posterior.prior_precision = fixed_prior
            return TuneResult(posterior.scale, fixed_prior, -log_z, -initial_evidence, None)
        objective = "nll"
    if val_loader is None:
        raise ValueError(f"objective={objective!r} needs a val_loader")
    fn = _objective_fn(objective)
    evaluator = ValidationEvaluator(posterior, val_loader, n_samples, seed, method)
    start = (posterior.scale, posterior.prior_precision)
    initial = evaluator.evaluate(*start, fn)
    if fixed_prior is not None:
        posterior.prior_precision = fixed_prior

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = _open_study(storage, study_name, sampler or optuna.samplers.GPSampler(seed=seed),
                        pruner or optuna.pruners.NopPruner())
    if not study.trials and s_lo <= start[0] <= s_hi and p_lo <= start[1] <= p_hi:
        first = {"log10_scale": math.log10(start[0])}
        if fixed_prior is None:
            first["log10_prior"] = math.log10(start[1])
        study.enqueue_trial(first)

    def run(trial: optuna.Trial) -> float:
        log_n = trial.suggest_float("log10_scale", math.log10(s_lo), math.log10(s_hi))
        if fixed_prior is None:
            log_t = trial.suggest_float("log10_prior", math.log10(p_lo), math.log10(p_hi))
        else:
            log_t = math.log10(fixed_prior)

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
    best = study.best_trial
    posterior.scale = 10.0 ** best.params["log10_scale"]
    posterior.prior_precision = fixed_prior if fixed_prior is not None else 10.0 ** best.params["log10_prior"]
    return TuneResult(posterior.scale, posterior.prior_precision, float(best.value), initial, study)
