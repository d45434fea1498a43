"""Laplace ensembles: the posteriors of M independently trained models as one equal-weight mixture predictive.

Member m predicts ``N(μ_m, t_m)`` at an input (its own :meth:`~laplace_toolkit.Posterior.predict`; ``v_m`` the
epistemic part of ``t_m``); the mixture ``(1/M) Σ_m N(μ_m, t_m)`` has the moments

``mean = (1/M) Σ_m μ_m``, ``variance = (1/M) Σ_m v_m + (1/M) Σ_m (μ_m − mean)²``,
``total_variance = (1/M) Σ_m t_m + (1/M) Σ_m (μ_m − mean)²``

and the log density ``log (1/M) Σ_m N(y; μ_m, t_m)`` per element (Eschenhagen et al. 2021, "Mixtures of Laplace
approximations"; the deep ensembles of Lakshminarayanan et al. 2017 with one Gaussian per member).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from . import persistence
from .batches import Inputs, call, eval_mode, split_batch, to_device
from .fit import fit_laplace
from .likelihood import Likelihood
from .options import PredictiveMethod
from .posterior import Posterior
from .predictive import Prediction
from .tuning import tune as tune_posterior

#: the version of the ensemble file (a list of member states, each in the posterior format of persistence.py)
ENSEMBLE_FORMAT_VERSION = 1


def mixture_prediction(members: list[Prediction]) -> Prediction:
    """The moments of the equal-weight mixture of the members' predictives (each ``[B, ...]``, one shape); where
    every member has a joint covariance ``[B, K, K]``, the mixture's, ``(1/M) Σ_m C_m + (1/M) Σ_m d_m d_mᵀ`` with
    ``d_m = μ_m − mean`` flattened per sample (row-major, as :class:`Prediction`'s), and its total likewise."""
    means = torch.stack([p.mean for p in members])
    mean = means.mean(0)
    spread = ((means - mean) ** 2).mean(0)  # the variance of the member means, 1/M
    variance = torch.stack([p.variance for p in members]).mean(0) + spread
    total = torch.stack([p.total_variance for p in members]).mean(0) + spread
    if any(p.covariance is None or p.total_covariance is None for p in members):
        return Prediction(mean, variance, total)
    d = (means - mean).reshape(len(members), mean.shape[0], mean.shape[1:].numel())  # [M, B, K]
    cross = torch.einsum("mbk,mbl->bkl", d, d) / len(members)
    covariance = torch.stack([p.covariance for p in members if p.covariance is not None]).mean(0) + cross
    total_covariance = torch.stack([p.total_covariance for p in members if p.total_covariance is not None]).mean(0)
    return Prediction(mean, variance, total, covariance, total_covariance + cross)


def mixture_log_prob(members: list[Prediction], targets: Tensor) -> Tensor:
    """``log (1/M) Σ_m N(y; μ_m, t_m)`` per element of ``targets`` (shaped like each member's mean)."""
    means = torch.stack([p.mean for p in members])
    total = torch.stack([p.total_variance for p in members])
    if targets.shape != means.shape[1:]:
        raise ValueError(f"targets have shape {tuple(targets.shape)}, the predictions {tuple(means.shape[1:])}")
    y = targets.to(means)
    log_n = -0.5 * (torch.log(2 * math.pi * total) + (y - means) ** 2 / total)
    return torch.logsumexp(log_n, 0) - math.log(len(members))


def _to(t: Tensor | None, device: torch.device) -> Tensor | None:
    return None if t is None else t.to(device)


def _member_seed(seed: int | torch.Generator, m: int) -> int | torch.Generator:
    return seed if isinstance(seed, torch.Generator) else int(seed) + m


@dataclass
class LaplaceEnsemble:
    """M posteriors (of independently trained models with one output shape) as one mixture predictive.

    Made by :func:`fit_ensemble` or from posteriors; :meth:`save` and :func:`load_ensemble` store it.
    """

    posteriors: list[Posterior]

    def __post_init__(self) -> None:
        self.posteriors = list(self.posteriors)
        if not self.posteriors:
            raise ValueError("a LaplaceEnsemble needs at least one posterior, got an empty list")
        for i, post in enumerate(self.posteriors):
            if not isinstance(post, Posterior):
                raise TypeError(f"posteriors[{i}] must be a laplace_toolkit.Posterior, got {type(post).__name__}")

    def __len__(self) -> int:
        return len(self.posteriors)

    def __repr__(self) -> str:
        return f"LaplaceEnsemble({len(self)} members: {', '.join(sorted({str(p.structure) for p in self.posteriors}))})"

    def predict_members(self, inputs: Inputs, n_samples: int = 30, seed: int | torch.Generator = 0,
                        chunk_size: int | None = None, method: PredictiveMethod | str | None = None,
                        covariance: bool = False) -> list[Prediction]:
        """Each member's :meth:`~laplace_toolkit.Posterior.predict` (member m with ``seed + m``; a generator is drawn
        from in turn), on the first member's device; a member whose shape differs is refused."""
        preds = [p.predict(inputs, n_samples, _member_seed(seed, m), chunk_size, method, covariance)
                 for m, p in enumerate(self.posteriors)]
        device = preds[0].mean.device
        for m, p in enumerate(preds):
            if p.mean.shape != preds[0].mean.shape:
                raise ValueError(f"member {m} predicts shape {tuple(p.mean.shape)}, member 0 "
                                 f"{tuple(preds[0].mean.shape)}: an ensemble's members must predict one target")
        return [Prediction(p.mean.to(device), p.variance.to(device), p.total_variance.to(device),
                           _to(p.covariance, device), _to(p.total_covariance, device), p.variance_samples)
                for p in preds]

    def predict(self, inputs: Inputs, n_samples: int = 30, seed: int | torch.Generator = 0,
                chunk_size: int | None = None, method: PredictiveMethod | str | None = None,
                covariance: bool = False) -> Prediction:
        """The mixture's mean and variances at ``inputs`` (each ``[B, ...]``, shaped like the target):
        ``mean = (1/M) Σ μ_m``, ``variance = (1/M) Σ v_m + (1/M) Σ (μ_m − mean)²``, ``total_variance =
        (1/M) Σ t_m + (1/M) Σ (μ_m − mean)²``; ``covariance=True``: also the joint ``covariance`` and
        ``total_covariance`` ``[B, K, K]``, ``(1/M) Σ C_m + (1/M) Σ d_m d_mᵀ``, ``d_m = μ_m − mean``. The keywords are
        each member's ``predict``'s."""
        return mixture_prediction(self.predict_members(inputs, n_samples, seed, chunk_size, method, covariance))

    def log_prob(self, inputs: Inputs, targets: Tensor, n_samples: int = 30, seed: int | torch.Generator = 0,
                 chunk_size: int | None = None, method: PredictiveMethod | str | None = None) -> Tensor:
        """``log (1/M) Σ_m N(y; μ_m, t_m)`` per element ``[B, ...]``: the mixture's own density, not the Gaussian
        of its moments (``lt.metrics.gaussian_nll(pred.mean, pred.total_variance, y)``). For several outputs each
        element's marginal."""
        return mixture_log_prob(self.predict_members(inputs, n_samples, seed, chunk_size, method), targets)

    def nll(self, inputs: Inputs, targets: Tensor, n_samples: int = 30, seed: int | torch.Generator = 0,
            chunk_size: int | None = None, method: PredictiveMethod | str | None = None) -> Tensor:
        """The mean of ``−log_prob`` over the elements: the mixture's negative log likelihood."""
        return -self.log_prob(inputs, targets, n_samples, seed, chunk_size, method).mean()

    def state_dict(self) -> dict:
        """``{"ensemble_format_version", "members": [each posterior's state_dict()]}``."""
        return {"ensemble_format_version": ENSEMBLE_FORMAT_VERSION,
                "members": [p.state_dict() for p in self.posteriors]}

    def save(self, path: str | Path) -> None:
        """Write :meth:`state_dict` to one file, atomically (``persistence.save_state``)."""
        persistence.save_state(self.state_dict(), path)


def load_ensemble(path: str | Path, models: Iterable[nn.Module], load_map: bool = False,
                  likelihood: Likelihood | None = None) -> LaplaceEnsemble:
    """Load an ensemble saved by :meth:`LaplaceEnsemble.save` beside ``models`` (one per member, in order).

    Each member is read as :func:`~laplace_toolkit.load_posterior` reads a posterior file (``weights_only``, the
    format checks, a model that does not hold the member's θ_MAP refused, naming the member and the parameter,
    unless ``load_map=True``); ``likelihood`` replaces every member's saved one.
    """
    models = list(models)
    expected = f"a laplace_toolkit ensemble (format {ENSEMBLE_FORMAT_VERSION})"
    state = persistence.load_file(path, expected)
    if not isinstance(state, dict) or "ensemble_format_version" not in state:
        single = isinstance(state, dict) and "format_version" in state
        hint = "; it holds one posterior: use load_posterior" if single else ""
        raise ValueError(f"{path} holds no {expected}{hint}")
    if state["ensemble_format_version"] != ENSEMBLE_FORMAT_VERSION:
        raise ValueError(f"{path} is ensemble format {state['ensemble_format_version']!r}; this laplace_toolkit "
                         f"reads {ENSEMBLE_FORMAT_VERSION}")
    members = state["members"]
    if len(models) != len(members):
        raise ValueError(f"{path} holds {len(members)} members, got {len(models)} models")
    posts = []
    for m, (member, model) in enumerate(zip(members, models)):
        where = f"{path} (member {m})"
        args = persistence.arguments_from_state(persistence.check_state(member, where), where, model, load_map,
                                                likelihood)
        posts.append(Posterior(**args))
    return LaplaceEnsemble(posts)


def _same_weights(a: nn.Module, b: nn.Module) -> bool:
    """Whether two modules hold parameters of the same names, shapes and values."""
    pa, pb = dict(a.named_parameters()), dict(b.named_parameters())
    return bool(pa) and pa.keys() == pb.keys() and all(
        pa[k].shape == pb[k].shape and torch.equal(pa[k].detach().cpu(), pb[k].detach().cpu()) for k in pa)


def _check_models(models: list[nn.Module], loader: Iterable) -> None:
    """Refuse an empty list, a non-module, one network given twice (the same object, or equal weights: a mixture of
    copies is one member), or models whose outputs on the loader's first batch differ in shape."""
    if not models:
        raise ValueError("fit_ensemble needs at least one model, got an empty list")
    for i, model in enumerate(models):
        if not isinstance(model, nn.Module):
            raise TypeError(f"models[{i}] must be a torch.nn.Module, got {type(model).__name__}")
        for j, other in enumerate(models[:i]):
            if other is model:
                raise ValueError(f"models[{i}] is models[{j}]: an ensemble's members are independently trained "
                                 f"networks (the same one twice is one member; [model] * M repeats one object)")
            if _same_weights(model, other):
                raise ValueError(f"models[{i}] has the weights of models[{j}]: an ensemble's members are "
                                 f"independently trained networks (copies of one are one member)")
    x, _ = split_batch(next(iter(loader)), 0)
    shapes = []
    for model in models:
        with eval_mode(model), torch.no_grad():
            first = next(model.parameters(), None)
            shapes.append(tuple(call(model, x if first is None else to_device(x, first.device)).shape))
    for i, shape in enumerate(shapes):
        if shape != shapes[0]:
            raise ValueError(f"models[{i}] outputs shape {shape} on the first training batch, models[0] {shapes[0]}: "
                             "an ensemble's members must predict one target")


def fit_ensemble(models: Iterable[nn.Module], train_loader: Iterable, val_loader: Iterable | None = None,
                 tune: bool = True, tune_kwargs: dict | None = None, progress: bool = True,
                 **fit_kwargs: Any) -> LaplaceEnsemble:
    """A Laplace ensemble of independently trained models in one call: :func:`~laplace_toolkit.fit_laplace` of
    each with ``fit_kwargs``, then :func:`~laplace_toolkit.tune` (``tune(post)``, or ``tune(post, val_loader)``
    with validation data; ``tune_kwargs`` passed on; ``tune=False`` skips it).

    Cost: M times one posterior's fit and tuning; a prediction runs every member's. ``progress`` shows a bar
    over the members (the fits' and tunings' own bars are off unless ``fit_kwargs`` / ``tune_kwargs`` say
    ``progress=True``). The loaders are read once per member: a one-shot iterator is refused.
    """
    models = list(models)
    for name, loader in (("train_loader", train_loader), ("val_loader", val_loader)):
        if isinstance(loader, Iterator):
            raise ValueError(f"{name} is a one-shot iterator; an ensemble reads it once per member: pass a list "
                             "or a DataLoader")
    _check_models(models, train_loader)
    posts = []
    for model in tqdm(models, desc="ensemble members", disable=not progress):
        post = fit_laplace(model, train_loader, **{"progress": False, **fit_kwargs})
        if tune:
            tune_posterior(post, val_loader, **{"progress": False, **(tune_kwargs or {})})
        posts.append(post)
    return LaplaceEnsemble(posts)
