"""The paper's recipe: an Optuna study over (N, τ) by a validation objective alone, σ² fixed.

A trial never touches the training data, never refits and never re-decomposes: it runs one prediction over
the fixed validation batches with fixed standard-normal draws (:class:`laplace_toolkit.validation.ValidationEvaluator`),
so the objective is a deterministic, smooth function of (log N, log τ). Storage URLs make the study resumable
and shared between processes, each worker sending heartbeats so that a dead worker's trial is retried.
"""

from __future__ import annotations

import inspect
import math
import os
import socket
import time
import warnings
from typing import Any, Callable, Protocol

import optuna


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


class _NonFinite(Exception):
    """A validation batch gave a non-finite running objective: the trial stops there."""


def non_finite_value(trial: optuna.Trial, study: optuna.Study, initial: float) -> float:
    """The value a trial whose objective is NaN or inf is recorded with: the worst finite value of the study so
    far (its completed trials and the starting point), so the sampler learns that the region is bad (a failed
    trial teaches it nothing, and it would propose the same region again). NaN (the trial fails) while no
    finite value exists. The trial carries the user attribute ``non_finite = True``."""
    trial.set_user_attr("non_finite", True)
    seen = [t.value for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
            if t.value is not None and math.isfinite(t.value)]
    seen += [initial] if math.isfinite(initial) else []
    return max(seen) if seen else math.nan


def best_trial(study: optuna.Study) -> optuna.trial.FrozenTrial:
    """The completed trial of least value, among those whose objective was finite."""
    trials = [t for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
              if not t.user_attrs.get("non_finite") and t.value is not None]
    if not trials:
        raise RuntimeError("no tuning trial gave a finite objective; the posterior keeps its (N, tau)")
    return min(trials, key=lambda t: float(t.value))  # type: ignore[arg-type]


#: the study's user attribute that records which tuning problem it is for (:func:`check_same_problem`)
REFERENCE_ATTR = "laplace_toolkit_problem"
#: how close the objective at a stored study's reference point must come here for the study to be this problem's
REFERENCE_RTOL = 1e-4


def problem_of(evaluator: Evaluator, objective: str) -> dict[str, Any]:
    """What identifies a tuning problem besides its data: the posterior's parameter count and structure, the
    number of validation elements, the objective's name and the validation draws (``[n_samples, seed]`` where
    the predictive is sampled, else None)."""
    post = evaluator.posterior
    targets = getattr(evaluator, "targets", None)
    return {"parameters": int(post.num_params), "structure": str(post.structure),
            "validation_elements": None if targets is None else int(targets.numel()),
            "objective": objective, "draws": getattr(evaluator, "draws", None)}


def check_same_problem(study: optuna.Study, evaluator: Evaluator, fn: Callable, objective: str,
                       start: tuple[float, float], initial: float) -> None:
    """Refuse a stored study made for another tuning problem, whose trials' values would mix with this one's: its
    recorded parameter count, structure, validation size or objective differs, or the objective at its reference
    point (the first worker's start) differs from the value recorded there by more than :data:`REFERENCE_RTOL`
    (compared where both draw alike). A new study records this problem, and ``initial`` at ``start``, instead."""
    here = problem_of(evaluator, objective)
    ref = study.user_attrs.get(REFERENCE_ATTR)
    if ref is None:
        if not study.trials and math.isfinite(initial):
            study.set_user_attr(REFERENCE_ATTR, {**here, "log10_scale": math.log10(start[0]),
                                                 "log10_prior": math.log10(start[1]), "value": initial})
        return
    differs = [f"{k} {ref.get(k)!r} there, {here[k]!r} here" for k in
               ("parameters", "structure", "validation_elements", "objective") if ref.get(k) != here[k]]
    if not differs and ref.get("draws") == here["draws"]:
        at = (ref["log10_scale"], ref["log10_prior"])
        same_start = math.isclose(at[0], math.log10(start[0])) and math.isclose(at[1], math.log10(start[1]))
        value = initial if same_start else evaluator.evaluate(10.0 ** at[0], 10.0 ** at[1], fn)
        if not math.isclose(value, ref["value"], rel_tol=REFERENCE_RTOL, abs_tol=1e-9):
            differs.append(f"the objective at its reference point (N = {10.0 ** at[0]:.4g}, τ = {10.0 ** at[1]:.4g}) "
                           f"was {ref['value']:.6g} there and is {value:.6g} here: other validation data or another "
                           f"posterior")
    if differs:
        raise ValueError(f"the study {study.study_name!r} in this storage holds the trials of another tuning problem "
                         f"({'; '.join(differs)}): pass another study_name, or delete that study "
                         f"(optuna.delete_study(study_name=..., storage=...))")


class Evaluator(Protocol):
    """What a study needs of :class:`laplace_toolkit.validation.ValidationEvaluator`: the posterior and the
    objective at (N, τ)."""

    posterior: Any

    def evaluate(self, scale: float, prior_precision: float, fn: Callable, report: Any = None) -> float:
        """The objective ``fn`` at (N, τ) over the validation set (``report(value_so_far, step)`` after each batch, for
        pruning)."""
        ...


def run_study(evaluator: Evaluator, fn: Callable, n_trials: int,
              scale_range: tuple[float, float], prior_range: tuple[float, float], storage, study_name: str | None,
              sampler: optuna.samplers.BaseSampler | Callable[[float], optuna.samplers.BaseSampler],
              pruner: optuna.pruners.BasePruner | None,
              timeout: float | None, progress: bool, heartbeat_interval: int | None, grace_period: int | None,
              max_retry: int, objective: str | None = None) -> tuple[optuna.Study, float, str]:
    """Minimise ``fn`` over log-uniform (N, τ) in ``n_trials`` trials; the first trial of a new study is the
    posterior's current pair (its value the start's, computed once).
    ``sampler`` may be a function of the seconds one evaluation took (the start's, timed). Returns
    ``(study, value at the start, the sampler's class name)``; the posterior is left as it was."""
    post = evaluator.posterior
    (s_lo, s_hi), (p_lo, p_hi) = scale_range, prior_range
    start = (post.scale, post.prior_precision)
    t0 = time.perf_counter()
    initial = evaluator.evaluate(*start, fn)
    if not isinstance(sampler, optuna.samplers.BaseSampler):
        sampler = sampler(time.perf_counter() - t0)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = _open_study(storage, study_name, sampler, pruner or optuna.pruners.NopPruner(),
                        heartbeat_interval=heartbeat_interval, grace_period=grace_period, max_retry=max_retry)
    check_same_problem(study, evaluator, fn, objective or str(getattr(fn, "__name__", "callable")), start, initial)
    floats = optuna.distributions.FloatDistribution
    distributions: dict[str, optuna.distributions.BaseDistribution] = {
        "log10_scale": floats(math.log10(s_lo), math.log10(s_hi)),
        "log10_prior": floats(math.log10(p_lo), math.log10(p_hi))}
    runs = n_trials
    if not study.trials and s_lo <= start[0] <= s_hi and p_lo <= start[1] <= p_hi and math.isfinite(initial):
        # the start is the first trial, recorded with the value already computed rather than evaluated again
        study.add_trial(optuna.trial.create_trial(
            params={"log10_scale": math.log10(start[0]), "log10_prior": math.log10(start[1])},
            distributions=distributions, value=initial, user_attrs={"start": True}))
        runs -= 1

    def run(trial: optuna.Trial) -> float:
        log_n = trial.suggest_float("log10_scale", math.log10(s_lo), math.log10(s_hi))
        log_t = trial.suggest_float("log10_prior", math.log10(p_lo), math.log10(p_hi))

        def report(value: float, step: int) -> None:
            if not math.isfinite(value):
                raise _NonFinite  # the rest of the validation set cannot make it finite again
            trial.report(value, step)
            if trial.should_prune():
                raise optuna.TrialPruned()

        trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
        try:
            value = evaluator.evaluate(10.0 ** log_n, 10.0 ** log_t, fn, report)
        except _NonFinite:
            value = math.nan
        if math.isfinite(value):
            return value
        return non_finite_value(trial, study, initial)

    if runs > 0:
        study.optimize(run, n_trials=runs, timeout=timeout, show_progress_bar=progress,
                       catch=(FloatingPointError, ValueError))
    if not any(t.state == optuna.trial.TrialState.COMPLETE for t in study.trials):
        raise RuntimeError("no tuning trial completed; the posterior keeps its (N, tau)")
    return study, initial, type(sampler).__name__
