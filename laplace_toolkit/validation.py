"""The validation objectives and the evaluator that computes them for given hyperparameters.

Validation batches and the posterior's standard-normal draws are fixed once (common random numbers), so every
validation objective is a deterministic, smooth function of (N, τ, σ²), and an evaluation costs one
prediction over the validation set (one re-contraction of fixed Jacobians for the GLM predictive).
"""

from __future__ import annotations

import math
from typing import Callable, Iterable

import torch
from torch import Tensor

from . import metrics, sampled_glm
from .batches import (
    call,
    check_finite,
    concat_outputs,
    eval_mode,
    input_tensors,
    loader_items,
    parameters_at,
    split_batch,
    to_device,
)
from .linearized import glm_variance, linearise_chunks
from .options import GLMVariance, PredictiveMethod
from .posterior import DEFAULT_METHOD, Posterior
from .predictive import Prediction

__all__ = ["OBJECTIVES", "Objective", "ValidationEvaluator", "objective_function"]

#: a validation objective: ``(prediction, targets) -> value``, minimised
Objective = Callable[[Prediction, Tensor], float]


def _nll(pred: Prediction, y: Tensor) -> float:
    return float(metrics.gaussian_nll(pred.mean, pred.total_variance, y))


def _crps(pred: Prediction, y: Tensor) -> float:
    return float(metrics.crps(pred.mean, pred.total_variance, y))


def _calibration(pred: Prediction, y: Tensor) -> float:
    return float(metrics.miscalibration_area(pred.mean, pred.total_variance, y))


#: the named validation objectives of the predictive ``total_variance``: Gaussian NLL, CRPS, miscalibration area
OBJECTIVES: dict[str, Objective] = {"nll": _nll, "crps": _crps, "calibration": _calibration}


def objective_function(objective: str | Objective) -> Objective:
    """The callable for an objective's name in :data:`OBJECTIVES` (a callable is returned as it is)."""
    if callable(objective):
        return objective
    if objective not in OBJECTIVES:
        raise ValueError(f"objective={objective!r} is not one of {tuple(OBJECTIVES)} or a callable")
    return OBJECTIVES[objective]


def _check_target_shape(posterior: Posterior, output: Tensor, targets: Tensor, index: int) -> None:
    """``ValueError`` unless validation batch ``index``'s targets have the shape the likelihood reads from the
    model's output (a ``[B]`` target against a ``[B, 1]`` output would otherwise broadcast to ``[B, B]``)."""
    if not isinstance(output, Tensor):
        raise TypeError(f"the model must return one tensor, got {type(output).__name__} (validation batch {index})")
    expected = posterior.likelihood.target_shape(output)
    if targets.shape != expected:
        raise ValueError(f"validation targets of batch {index} have shape {tuple(targets.shape)} but the model "
                         f"output has shape {tuple(output.shape)}; {type(posterior.likelihood).__name__} expects "
                         f"targets of shape {tuple(expected)}")


class ValidationEvaluator:
    """Evaluates (N, τ) on fixed validation batches with fixed noise draws (common random numbers)."""

    def __init__(self, posterior: Posterior, val_loader: Iterable, n_samples: int = 30, seed: int = 0,
                 method: str = DEFAULT_METHOD):
        device = posterior.map_params[posterior.names[0]].device
        posterior.check_model()
        self.posterior = posterior
        self.batches = []
        with torch.no_grad(), eval_mode(posterior.model), parameters_at(posterior.model, posterior.map_params):
            for i, item in enumerate(loader_items(val_loader)):
                x, y = split_batch(item, i)
                check_finite(input_tensors(x), "validation inputs", i)  # before tuning changes anything
                check_finite([y], "validation targets", i)
                x, y = to_device(x, device), y.to(device)
                _check_target_shape(posterior, call(posterior.model, x), y, i)
                self.batches.append((x, y))
        if not self.batches:
            raise ValueError("the validation loader yielded no batch")
        self.targets = concat_outputs([y for _, y in self.batches])
        self.method = PredictiveMethod.check(method, "method")
        # the GLM's exact pieces do not depend on (N, τ): computed once, re-contracted per trial; its sampled
        # variance (many output elements, :mod:`.sampled_glm`) re-pushes the fixed draws per trial, as MC re-runs them
        with eval_mode(posterior.model):
            self.sampled = method == "mc" or sampled_glm.choose(
                "auto", sampled_glm.output_elements(posterior, self.batches[0][0])) == GLMVariance.SAMPLED
            self.linearised = [] if self.sampled else [linearise_chunks(posterior, x) for x, _ in self.batches]
        #: the fixed draws of a sampled predictive, ``[n_samples, seed]`` (None: the objective needs no draws)
        self.draws = [int(n_samples), int(seed)] if self.sampled else None
        if self.sampled:
            self.noise = posterior.noise(n_samples, seed)

    def predictions(self, scale: float, prior_precision: float,
                    noise_scale: float | None = None) -> Iterable[Prediction]:
        """One :class:`Prediction` per validation batch, for the given (N, τ, σ²) (σ² default: the posterior's)."""
        post = self.posterior
        s2 = post.noise_scale if noise_scale is None else noise_scale
        if not self.sampled:
            noise = post.noise_variance_at(s2)
            for chunks in self.linearised:
                mean = torch.cat([c.mean for c in chunks])
                var = glm_variance(post, chunks, scale, prior_precision, s2)
                yield post.likelihood.glm_prediction(mean, var, noise)
            return
        dev = post.deviations(self.noise, scale, prior_precision, s2)
        if self.method == "glm":
            with eval_mode(post.model):
                for x, _ in self.batches:
                    mean, var, _ = sampled_glm.pushed_moments(
                        post, x, sampled_glm.slices(dev, sampled_glm.draws_per_chunk(post, x)))
                    yield post.likelihood.glm_prediction(mean, var, post.noise_variance_at(s2))
            return
        mp = post.map_params
        params = {k: mp[k] + d.to(mp[k]) for k, d in dev.items()}
        for x, _ in self.batches:
            yield post.predict_with(x, params, noise_scale=s2)

    def log_likelihood(self, scale: float, prior_precision: float, noise_scale: float | None = None) -> float:
        """``Σ log N(y; mean, total_variance)`` over every validation element (the predictive log likelihood)."""
        pred = _cat(list(self.predictions(scale, prior_precision, noise_scale)))
        return -_nll(pred, self.targets) * self.targets.numel()

    def row_log_likelihoods(self, scale: float, prior_precision: float,
                            noise_scale: float | None = None) -> Tensor:
        """``[M]`` float64: ``Σ log N(y; mean, total_variance)`` per row of the pooled targets (a sample, or one
        step of a sequence when the batches' lengths differ), the pieces of :meth:`log_likelihood`."""
        pred = _cat(list(self.predictions(scale, prior_precision, noise_scale)))
        var, r = pred.total_variance.double(), (self.targets - pred.mean).double()
        ll = -0.5 * (torch.log(2 * math.pi * var) + r ** 2 / var)
        return ll.reshape(ll.shape[0], -1).sum(1)

    def residual_noise_scale(self) -> float:
        """The maximum-likelihood σ² of the validation residuals of the predictive mean (at the posterior's
        hyperparameters), ``mean(λ_d r_d²)``: the noise level the held-out data suggest."""
        post = self.posterior
        pred = _cat(list(self.predictions(post.scale, post.prior_precision)))
        unit = post.noise_variance_at(1.0).double()  # 1 / λ_d
        return float(((self.targets - pred.mean).double() ** 2 / unit).mean())

    def evaluate(self, scale: float, prior_precision: float, objective: str | Objective = "nll",
                 report: Callable[[float, int], None] | None = None, noise_scale: float | None = None) -> float:
        """The objective over the whole validation set; ``report(value_so_far, step)`` after each batch."""
        fn = objective_function(objective)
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
