"""The Laplace posterior ``N(θ_MAP, (N·c·F + τ·I)⁻¹)`` over the Bayesian parameters of a model.

``F`` is the Fisher at the likelihood precision the curvature was estimated with (``likelihood.precision``,
λ_d per output); the noise is a hyperparameter like N and τ: ``noise_variance = σ² / λ_d``, so λ_d fix the
ratios between outputs (the VIO loss's β) and the scalar ``noise_scale`` σ² their common level. The Fisher
scales with the likelihood precision, ``c = 1/σ²`` (``1/σ⁴`` for the empirical Fisher), so every
hyperparameter change is closed-form in the stored curvature.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable, Iterator

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from .batches import Inputs, concat_outputs, eval_mode, split_batch, to_device
from .curvature.blocks import Block
from .likelihood import Likelihood
from .linearized import predict_glm
from .predictive import Prediction, StreamingMoments, moments, sampled_outputs

#: the predictive ``Posterior.predict`` uses unless told: chosen by measurement (docs/tuning.md)
DEFAULT_METHOD = "glm"


def _positive(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a positive number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be positive and finite, got {value!r}")
    return v


def _generator(seed: int | torch.Generator) -> torch.Generator:
    return seed if isinstance(seed, torch.Generator) else torch.Generator().manual_seed(int(seed))


class Posterior:
    """Gaussian posterior with precision ``N·c·F + τ·I`` around θ_MAP, ``F`` split into blocks.

    Made by :func:`laplace_toolkit.fit_laplace`. ``scale`` (N), ``prior_precision`` (τ) and ``noise_scale``
    (σ², ``c = 1/σ²``) can be set at any time; everything that depends on them is closed-form in the stored
    curvature. ``noise_scale`` starts at the maximum-likelihood value of the MAP residuals,
    ``σ̂² = mean_d λ_d · mean_rows r_d²``, and :func:`laplace_toolkit.tune` learns it with τ.
    """

    def __init__(self, model: nn.Module, blocks: list[Block], likelihood: Likelihood,
                 num_train: int, residual_variance: Tensor, structure: str, fisher: str,
                 scale: float | None = None, prior_precision: float = 1.0,
                 map_params: dict[str, Tensor] | None = None, num_rows: int | None = None,
                 noise_scale: float | None = None, data_log_likelihood: float | None = None):
        self.model = model
        self.blocks = blocks
        self.likelihood = likelihood
        self.num_train = int(num_train)
        self.num_rows = self.num_train if num_rows is None else int(num_rows)  # residual rows (samples × steps)
        self.residual_variance = residual_variance  # [D]: mean squared MAP residual per output
        self.data_log_likelihood = data_log_likelihood  # log p(D | θ*) when the model predicts its own noise
        self.structure, self.fisher = structure, fisher
        order = [n for n, _ in model.named_parameters()]
        names = {n for b in blocks for n in b.names}
        self.names = [n for n in order if n in names]
        params = dict(model.named_parameters())
        self.map_params = map_params or {n: params[n].detach().clone() for n in self.names}
        self.scale = self.num_train if scale is None else scale
        self.prior_precision = prior_precision
        if not likelihood.learns_noise:
            noise_scale = 1.0  # the model predicts its noise: no shared level
        self.noise_scale = self.residual_noise_scale() if noise_scale is None else noise_scale

    # -- hyperparameters -------------------------------------------------------------------------
    @property
    def scale(self) -> float:
        """N, the multiplier of the Fisher (default: the number of training samples)."""
        return self._scale

    @scale.setter
    def scale(self, value: float) -> None:
        self._scale = _positive("scale (N)", value)

    @property
    def prior_precision(self) -> float:
        """τ, the prior precision added to the diagonal (default 1)."""
        return self._prior

    @prior_precision.setter
    def prior_precision(self, value: float) -> None:
        self._prior = _positive("prior_precision (tau)", value)

    @property
    def noise_scale(self) -> float:
        """σ², the common noise level: ``noise_variance = σ² / likelihood.precision``."""
        return self._noise_scale

    @noise_scale.setter
    def noise_scale(self, value: float) -> None:
        self._noise_scale = _positive("noise_scale (sigma^2)", value)

    def _precision(self) -> Tensor:
        """λ_d ``[D]`` (float64) of the likelihood the curvature was estimated with."""
        rv = self.residual_variance.double()
        return self.likelihood.precision_like(rv).expand_as(rv)

    def residual_noise_scale(self) -> float:
        """The maximum-likelihood σ² of the MAP residuals for fixed ratios λ_d: ``mean_d λ_d σ̂²_d``."""
        v = float((self._precision() * self.residual_variance.double()).mean())
        return v if v > 0 and math.isfinite(v) else 1.0

    @property
    def noise_variance(self) -> Tensor:
        """The likelihood's variance per output ``[D]``: ``σ² / λ_d`` (zero for a heteroscedastic likelihood,
        whose noise the model predicts per input: see ``Prediction.total_variance``)."""
        return self.noise_variance_at(self.noise_scale)

    def noise_variance_at(self, noise_scale: float) -> Tensor:
        """``σ² / λ_d`` ``[D]`` for a given noise level σ²."""
        if not self.likelihood.learns_noise:
            return torch.zeros_like(self.residual_variance)
        return (noise_scale / self._precision()).to(self.residual_variance.dtype)

    def curvature_scale(self, scale: float | None = None, noise_scale: float | None = None) -> float:
        """The multiplier of the stored Fisher in the precision: ``N·c``, ``c = 1/σ²`` (``1/σ⁴`` empirical)."""
        N = self.scale if scale is None else scale
        s2 = self.noise_scale if noise_scale is None else noise_scale
        return N * self.likelihood.fisher_scale(s2, self.fisher)

    @property
    def num_params(self) -> int:
        """Number of Bayesian parameters (every selected parameter gets curvature)."""
        return sum(self.map_params[n].numel() for n in self.names)

    # -- curvature and marginals -----------------------------------------------------------------
    def _merge(self, parts: Iterable[dict[str, Tensor]]) -> dict[str, Tensor]:
        merged: dict[str, Tensor] = {}
        for p in parts:
            merged.update(p)
        return {n: merged[n] for n in self.names}

    def fisher_diagonal(self) -> dict[str, Tensor]:
        """{name: diagonal of F} (of ``G ⊗ A`` for Kronecker layers) at the fitting precision λ."""
        return self._merge(b.fisher_diagonal() for b in self.blocks)

    def variance(self) -> dict[str, Tensor]:
        """{name: marginal variance}, the exact diagonal of ``(N·c·F + τI)⁻¹``."""
        return self._merge(b.variance(self.curvature_scale(), self.prior_precision) for b in self.blocks)

    def log_det_precision(self, scale: float | None = None, prior_precision: float | None = None,
                          noise_scale: float | None = None) -> Tensor:
        """``log det(N·c·F + τI)`` (for the posterior's N, τ and σ² unless given)."""
        Nc = self.curvature_scale(scale, noise_scale)
        tau = self.prior_precision if prior_precision is None else prior_precision
        return torch.stack([b.log_det_precision(Nc, tau).double() for b in self.blocks]).sum()

    def log_likelihood(self, noise_scale: float | None = None) -> float:
        """``log p(D | θ*)`` of the training data at θ_MAP, from the residuals of the fitting pass:
        ``R · Σ_d [½ log(λ_d / (2πσ²)) − ½ (λ_d/σ²) σ̂²_d]`` (R residual rows, σ̂² the per-output residual
        variance); for a heteroscedastic likelihood, ``Σ log N(y; μ(x), e^{s(x)})`` summed in the fitting pass."""
        if self.data_log_likelihood is not None:
            return float(self.data_log_likelihood)
        s2 = self.noise_scale if noise_scale is None else noise_scale
        lam = self._precision() / s2
        rv = self.residual_variance.double()
        return float(self.num_rows * (0.5 * torch.log(lam / (2 * math.pi)) - 0.5 * lam * rv).sum())

    def _map_norm_sq(self) -> float:
        """``‖θ*‖²`` over the Bayesian parameters (θ* never changes: computed once)."""
        if getattr(self, "_norm_sq", None) is None:
            self._norm_sq = sum(float((self.map_params[n].double() ** 2).sum()) for n in self.names)
        return self._norm_sq

    def log_evidence(self, scale: float | None = None, prior_precision: float | None = None,
                     noise_scale: float | None = None) -> float:
        """Laplace log marginal likelihood for (N, τ, σ²) (default: the posterior's), in O(P):

        ``(N/n)·log p(D|θ*; σ²) + (P/2)·log τ − (τ/2)·‖θ*‖² − ½·log det(N·c·F + τI)``,

        the prior ``N(0, τ⁻¹I)`` over the Bayesian parameters and the likelihood tempered by ``N/n`` (n the
        training samples; with N = n it is the standard evidence).
        """
        N = _positive("scale", self.scale if scale is None else scale)
        tau = _positive("prior_precision", self.prior_precision if prior_precision is None else prior_precision)
        s2 = _positive("noise_scale", self.noise_scale if noise_scale is None else noise_scale)
        sq = self._map_norm_sq()
        logdet = float(self.log_det_precision(N, tau, s2))
        return (N / self.num_train) * self.log_likelihood(s2) + 0.5 * self.num_params * math.log(tau) \
            - 0.5 * tau * sq - 0.5 * logdet

    # -- sampling --------------------------------------------------------------------------------
    def noise(self, n: int, seed: int | torch.Generator = 0) -> list[dict[str, Tensor]]:
        """Standard-normal draws, one dict per block, to be turned into samples by :meth:`deviations`."""
        if int(n) < 1:
            raise ValueError(f"the number of samples must be at least 1, got {n}")
        g = _generator(seed)
        return [b.noise(int(n), g) for b in self.blocks]

    def deviations(self, noise: list[dict[str, Tensor]], scale: float | None = None,
                   prior_precision: float | None = None, noise_scale: float | None = None) -> dict[str, Tensor]:
        """``{name: [n, *shape]}`` deviations from θ_MAP for given noise and (N, τ, σ²)."""
        Nc = self.curvature_scale(scale, noise_scale)
        tau = self.prior_precision if prior_precision is None else prior_precision
        return self._merge(b.scale_noise(z, Nc, tau) for b, z in zip(self.blocks, noise))

    def sample_stacked(self, n: int, seed: int | torch.Generator = 0) -> dict[str, Tensor]:
        """``n`` parameter sets as ``{name: [n, *shape]}`` drawn from the posterior."""
        dev = self.deviations(self.noise(n, seed))  # fresh tensors: θ_MAP is added in place
        return {k: d.to(self.map_params[k]).add_(self.map_params[k]) for k, d in dev.items()}

    def sample(self, n: int, seed: int | torch.Generator = 0) -> Iterator[dict[str, Tensor]]:
        """Iterator over ``n`` parameter sets ``{name: tensor}`` (Bayesian parameters only)."""
        stacked = self.sample_stacked(n, seed)
        for i in range(int(n)):
            yield {k: v[i] for k, v in stacked.items()}

    # -- prediction ------------------------------------------------------------------------------
    def predict(self, inputs: Inputs, n_samples: int = 30, seed: int | torch.Generator = 0,
                chunk_size: int | None = None, method: str | None = None) -> Prediction:
        """Predictive mean and variance at ``inputs`` (as in a loader's item), shaped like the output.

        ``method="mc"``: Monte-Carlo Bayesian model average over ``n_samples`` parameter sets (the paper's
        T = 30); ``chunk_size`` draws and runs that many parameter sets at a time and averages them as a
        stream, so memory holds ``chunk_size`` sets, not ``n_samples`` (a 60-million-parameter model);
        same seed and chunk size, same result.
        ``method="glm"``: the linearised predictive, mean ``f(x; θ*)`` and variance ``diag(J Σ Jᵀ)``
        (no sampling; ``chunk_size`` bounds the samples whose Jacobians are held at once).
        """
        method = DEFAULT_METHOD if method is None else method
        if method == "glm":
            device = self.map_params[self.names[0]].device
            with eval_mode(self.model):
                return predict_glm(self, to_device(inputs, device), chunk_size)
        if method != "mc":
            raise ValueError(f"method must be 'mc' or 'glm', got {method!r}")
        if chunk_size is None:
            return self.predict_with(inputs, self.sample_stacked(n_samples, seed))
        device = self.map_params[self.names[0]].device
        acc = StreamingMoments()
        with eval_mode(self.model):
            x = to_device(inputs, device)
            for params in self.sample_chunks(n_samples, chunk_size, seed):
                acc.add(self.likelihood.mc_view(sampled_outputs(self.model, x, params)))
        return self.likelihood.mc_prediction(*acc.moments(), self.noise_variance)

    def sample_chunks(self, n: int, chunk_size: int, seed: int | torch.Generator = 0) -> Iterator[dict[str, Tensor]]:
        """``n`` parameter sets drawn ``chunk_size`` at a time from one generator: ``{name: [k, *shape]}``."""
        if int(chunk_size) < 1:
            raise ValueError(f"chunk_size must be at least 1, got {chunk_size}")
        g = _generator(seed)
        done = 0
        while done < int(n):
            k = min(int(chunk_size), int(n) - done)
            dev = self.deviations(self.noise(k, g))
            yield {name: self.map_params[name] + d.to(self.map_params[name]) for name, d in dev.items()}
            done += k

    def predict_with(self, inputs: Inputs, params: dict[str, Tensor], chunk_size: int | None = None,
                     noise_scale: float | None = None) -> Prediction:
        """The Bayesian model average for given stacked parameter sets ``{name: [T, *shape]}`` (the noise at
        ``noise_scale``, default the posterior's)."""
        device = self.map_params[self.names[0]].device
        with eval_mode(self.model):
            outputs = sampled_outputs(self.model, to_device(inputs, device), params, chunk_size)
        noise = self.noise_variance_at(self.noise_scale if noise_scale is None else noise_scale)
        return self.likelihood.mc_prediction(*moments(self.likelihood.mc_view(outputs)), noise)

    def predict_loader(self, loader: Iterable, n_samples: int = 30, seed: int = 0,
                       progress: bool = False, method: str | None = None, chunk_size: int | None = None
                       ) -> tuple[Prediction, Tensor]:
        """Predict over a whole loader; returns (prediction, targets), pooled like :func:`concat_outputs`.

        ``"mc"``: one set of parameter samples for every batch; with ``chunk_size`` the samples are streamed
        per batch (re-drawn from ``seed``, so every batch sees the same parameter sets) and memory holds
        ``chunk_size`` of them at a time. ``"glm"``: ``chunk_size`` bounds the samples linearised at once.
        """
        method = DEFAULT_METHOD if method is None else method
        if method not in ("mc", "glm"):
            raise ValueError(f"method must be 'mc' or 'glm', got {method!r}")
        params = self.sample_stacked(n_samples, seed) if method == "mc" and chunk_size is None else None
        preds, targets = [], []
        for i, item in enumerate(tqdm(loader, desc="predict", disable=not progress, leave=False)):
            x, y = split_batch(item, i)
            if params is not None:
                preds.append(self.predict_with(x, params))
            else:
                preds.append(self.predict(x, n_samples, seed, chunk_size, method))
            targets.append(y)
        if not preds:
            raise ValueError("the loader yielded no batch")
        cat = lambda f: concat_outputs([f(p) for p in preds])  # noqa: E731
        return Prediction(cat(lambda p: p.mean), cat(lambda p: p.variance),
                          cat(lambda p: p.total_variance)), concat_outputs(targets)

    # -- persistence -----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything needed to rebuild the posterior beside the same model (plain tensors and lists)."""
        from .persistence import posterior_state

        return posterior_state(self)

    def save(self, path: str | Path) -> None:
        """Write :meth:`state_dict` with ``torch.save``, atomically: a failed save leaves the old file intact
        (see :mod:`laplace_toolkit.persistence`)."""
        from .persistence import save_posterior

        save_posterior(self, path)

    def __repr__(self) -> str:
        return (f"Posterior(structure={self.structure!r}, fisher={self.fisher!r}, "
                f"num_params={self.num_params}, scale={self.scale:.4g}, "
                f"prior_precision={self.prior_precision:.4g}, noise_scale={self.noise_scale:.4g})")
