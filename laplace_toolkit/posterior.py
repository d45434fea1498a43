"""The Laplace posterior ``N(θ_MAP, (N·c·F + τ·I)⁻¹)`` over the Bayesian parameters of a model.

``F`` is the Fisher at the likelihood as constructed (σ² = 1); the noise level σ² (``noise_scale``) is a
hyperparameter like N and τ, and the Fisher scales with it by ``c = likelihood.fisher_scale(σ²)`` (``1/σ²``,
``1/σ⁴`` for the empirical Fisher of a Gaussian), so every hyperparameter change is closed-form in the stored
curvature. (N, τ, σ²) are one value, :class:`Hyperparameters`; with prior ratios ρ_l there the prior precision of
layer l is ``τ_l = τ·ρ_l`` and the precision ``N·c·F + diag(τ_l)`` (:mod:`.layer_prior`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Iterator

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from . import layer_prior, model_state, persistence, sampling
from .batches import Inputs, concat_outputs, eval_mode, loader_items, split_batch, to_device
from .curvature.blocks import Block
from .hyperparameters import Hyperparameters
from .likelihood import Likelihood, TrainingResiduals
from .linearized import predict_glm
from .options import FisherType, GLMVariance, PredictiveMethod, Structure
from .predictive import (
    Prediction,
    PredictionAccumulator,
    SampledOutputs,
    concat_predictions,
    sampled_moments,
    sampled_outputs,
)

#: the predictive ``Posterior.predict`` uses unless told: chosen by measurement (docs/tuning.md)
DEFAULT_METHOD = PredictiveMethod.GLM


class Posterior:
    """Gaussian posterior with precision ``N·c·F + τ·I`` around θ_MAP, ``F`` split into blocks.

    Made by :func:`laplace_toolkit.fit_laplace`. ``hyperparameters`` (or each of ``scale`` N,
    ``prior_precision`` τ, ``noise_scale`` σ²) can be set at any time; everything that depends on them is
    closed-form in the stored curvature. σ² starts at the maximum-likelihood value of the MAP residuals
    (``likelihood.default_noise_scale``) and :func:`laplace_toolkit.tune` learns it with τ. Predictions and
    samples are at the stored θ_MAP (``map_params``), whatever the model holds; the model's other parameters
    (outside ``subset``) and its buffers are read from the model, and a prediction after one of them changed raises
    ``ValueError`` (:meth:`check_model`).
    """

    def __init__(self, model: nn.Module, blocks: list[Block], likelihood: Likelihood, num_train: int,
                 residuals: TrainingResiduals, structure: Structure | str, fisher: FisherType | str,
                 scale: float | None = None, prior_precision: float = 1.0,
                 map_params: dict[str, Tensor] | None = None, noise_scale: float | None = None,
                 prior_ratios: dict[str, float] | None = None, output_curvature: Any = None):
        self.model = model
        self.base_blocks = blocks
        self.output_curvature = output_curvature  # per-output Fisher pieces (fit_laplace(..., output_noise=True))
        self.likelihood = likelihood
        self.num_train = int(num_train)
        self.residuals = residuals
        self.structure = Structure.check(structure, "structure")
        self.fisher = FisherType.check(fisher, "fisher")
        names = {n for b in blocks for n in b.names}
        self.names = [n for n, _ in model.named_parameters() if n in names]
        params = dict(model.named_parameters())
        self.map_params = map_params or {n: params[n].detach().clone() for n in self.names}
        # the model's other parameters and its buffers, read from the model by every prediction: recorded so that
        # a prediction after they changed fails instead of mixing them with this curvature (:mod:`.model_state`)
        self._model_state = model_state.fingerprint(model, self.names)
        if not likelihood.learns_noise or noise_scale is None:
            noise_scale = 1.0 if not likelihood.learns_noise else likelihood.default_noise_scale(residuals)
        self.hyperparameters = Hyperparameters(self.num_train if scale is None else scale, prior_precision,
                                               noise_scale, prior_ratios)
        self._layer_sizes, self._layer_norms = layer_prior.layer_statistics(self)  # P_l, ‖θ*_l‖²
        self._ratio_blocks: tuple[list[Block], object, list[Block]] = (blocks, None, blocks)
        self.blocks  # noqa: B018 (ratios naming other layers are refused here)

    def check_model(self) -> None:
        """``ValueError`` when a tensor the posterior reads from the model (a parameter outside its Bayesian subset,
        a buffer such as BatchNorm's running statistics) changed since the posterior was made; every prediction
        calls it (:func:`laplace_toolkit.model_state.check_unchanged`)."""
        model_state.check_unchanged(self.model, self.names, self._model_state)

    @property
    def blocks(self) -> list[Block]:
        """The curvature blocks with the precision ``N·c·F + τ·diag(ρ)`` of the current prior ratios (the stored
        ``base_blocks`` without ratios; a full block is re-decomposed once per ratio vector, O(P³))."""
        key = self.hyperparameters.prior_ratios
        if key is None:
            return self.base_blocks
        base, cached, _ = self._ratio_blocks
        if base is not self.base_blocks or cached != key:
            ratios = layer_prior.parameter_ratios(self.hyperparameters, self.names)
            assert ratios is not None
            self._ratio_blocks = (self.base_blocks, key, layer_prior.with_prior_ratios(self.base_blocks, ratios))
        return self._ratio_blocks[2]

    @property
    def layers(self) -> dict[str, list[str]]:
        """``{layer: [parameter names]}``: the groups that get a prior precision each with ``tune(prior="layer")``."""
        return layer_prior.layer_groups(self.names)

    @property
    def layer_prior_precision(self) -> dict[str, float]:
        """``{layer: τ_l}`` (each τ when the prior is one for all layers). Set it to give each layer its own
        precision (τ becomes their geometric mean, the ratios ``τ_l / τ``); None: one τ again."""
        return {k: self.hyperparameters.layer_prior(k) for k in self.layers}

    @layer_prior_precision.setter
    def layer_prior_precision(self, value: dict[str, float] | None) -> None:
        if value is not None:
            unknown = [k for k in value if k not in self.layers]
            missing = [k for k in self.layers if k not in value]
            if unknown or missing:
                raise ValueError(f"layer_prior_precision must give a τ_l to each of the posterior's layers "
                                 f"{list(self.layers)} and to no other; "
                                 + "; ".join(([f"unknown: {unknown}"] if unknown else [])
                                             + ([f"missing: {missing}"] if missing else [])))
        hp = self.hyperparameters.with_layer_priors(value)
        layer_prior.parameter_ratios(hp, self.names)  # every layer named
        self.hyperparameters = hp

    # -- hyperparameters -------------------------------------------------------------------------
    @property
    def scale(self) -> float:
        """N, the multiplier of the Fisher (default: the number of training samples)."""
        return self.hyperparameters.scale

    @scale.setter
    def scale(self, value: float) -> None:
        self.hyperparameters = self.hyperparameters.replace(scale=value)

    @property
    def prior_precision(self) -> float:
        """τ, the prior precision added to the diagonal (default 1); with prior ratios the level of ``τ_l = τ·ρ_l``."""
        return self.hyperparameters.prior_precision

    @prior_precision.setter
    def prior_precision(self, value: float) -> None:
        self.hyperparameters = self.hyperparameters.replace(prior_precision=value)

    @property
    def noise_scale(self) -> float:
        """σ², the common noise level (``noise_variance`` is the likelihood's at σ²)."""
        return self.hyperparameters.noise_scale

    @noise_scale.setter
    def noise_scale(self, value: float) -> None:
        self.hyperparameters = self.hyperparameters.replace(noise_scale=value)

    @property
    def residual_variance(self) -> Tensor:
        """``[D]``: the mean squared residual of the training data's predicted mean at θ_MAP, per output."""
        return self.residuals.residual_variance

    def residual_noise_scale(self) -> float:
        """The maximum-likelihood σ² of the MAP residuals (``likelihood.default_noise_scale``)."""
        return self.likelihood.default_noise_scale(self.residuals)

    @property
    def noise_variance(self) -> Tensor:
        """The likelihood's noise variance per output ``[D]`` at σ² (zero for a heteroscedastic likelihood,
        whose noise the model predicts per input: see ``Prediction.total_variance``)."""
        return self.noise_variance_at(self.noise_scale)

    def noise_variance_at(self, noise_scale: float) -> Tensor:
        """The noise variance per output ``[D]`` for a given noise level σ²."""
        return self.likelihood.noise_variance(noise_scale, self.residual_variance)

    def curvature_scale(self, scale: float | None = None, noise_scale: float | None = None) -> float:
        """The multiplier of the stored Fisher in the precision: ``N·c(σ²)`` (the posterior's unless given)."""
        hp = self.hyperparameters.replace(scale=scale, noise_scale=noise_scale)
        return hp.scale * self.likelihood.fisher_scale(hp.noise_scale, self.fisher)

    def _log_det(self, hp: Hyperparameters) -> Tensor:
        Nc = hp.scale * self.likelihood.fisher_scale(hp.noise_scale, self.fisher)
        return torch.stack([b.log_det_precision(Nc, hp.prior_precision).double() for b in self.blocks]).sum()

    @property
    def num_params(self) -> int:
        """Number of Bayesian parameters (every selected parameter gets curvature)."""
        return sum(self.map_params[n].numel() for n in self.names)

    # -- curvature, marginals and the evidence ---------------------------------------------------
    def fisher_diagonal(self) -> dict[str, Tensor]:
        """{name: diagonal of F} (of ``G ⊗ A`` for Kronecker layers) at σ² = 1."""
        return sampling.merge((b.fisher_diagonal() for b in self.blocks), self.names)

    def variance(self) -> dict[str, Tensor]:
        """{name: marginal variance}, the exact diagonal of ``(N·c·F + τI)⁻¹``."""
        Nc, tau = self.curvature_scale(), self.prior_precision
        return sampling.merge((b.variance(Nc, tau) for b in self.blocks), self.names)

    def log_det_precision(self, scale: float | None = None, prior_precision: float | None = None,
                          noise_scale: float | None = None) -> Tensor:
        """``log det(N·c·F + τI)`` (for the posterior's N, τ and σ² unless given)."""
        return self._log_det(self.hyperparameters.replace(scale, prior_precision, noise_scale))

    def log_likelihood(self, noise_scale: float | None = None) -> float:
        """``log p(D | θ*)`` of the training data at θ_MAP and σ² (``likelihood.log_likelihood``)."""
        return self.likelihood.log_likelihood(self.residuals, self.hyperparameters.replace(
            noise_scale=noise_scale).noise_scale)

    def log_evidence(self, scale: float | None = None, prior_precision: float | None = None,
                     noise_scale: float | None = None) -> float:
        """Laplace log marginal likelihood for (N, τ, σ²) (default: the posterior's), in O(P):

        ``(N/n)·log p(D|θ*; σ²) + (P/2)·log τ − (τ/2)·‖θ*‖² − ½·log det(N·c·F + τI)``,

        the prior ``N(0, τ⁻¹I)`` over the Bayesian parameters and the likelihood tempered by ``N/n`` (n the
        training samples; with N = n it is the standard evidence). With prior ratios the prior is
        ``N(0, diag(τ_l)⁻¹)`` and the prior terms ``Σ_l [(P_l/2) log τ_l − (τ_l/2)‖θ*_l‖²]`` (``τ_l = τ·ρ_l``).
        """
        hp = self.hyperparameters.replace(scale, prior_precision, noise_scale)
        logdet = float(self._log_det(hp))
        return (hp.scale / self.num_train) * self.likelihood.log_likelihood(self.residuals, hp.noise_scale) \
            + layer_prior.prior_terms(hp, self._layer_sizes, self._layer_norms) - 0.5 * logdet

    # -- sampling --------------------------------------------------------------------------------
    def noise(self, n: int, seed: int | torch.Generator = 0) -> list[dict[str, Tensor]]:
        """Standard-normal draws, one dict per block, to be turned into samples by :meth:`deviations`."""
        return sampling.block_noise(self.blocks, n, seed)

    def deviations(self, noise: list[dict[str, Tensor]], scale: float | None = None,
                   prior_precision: float | None = None, noise_scale: float | None = None) -> dict[str, Tensor]:
        """``{name: [n, *shape]}`` deviations from θ_MAP for given noise and (N, τ, σ²)."""
        tau = self.hyperparameters.replace(prior_precision=prior_precision).prior_precision
        return sampling.deviations(self.blocks, self.names, noise, self.curvature_scale(scale, noise_scale), tau)

    def sample_stacked(self, n: int, seed: int | torch.Generator = 0) -> dict[str, Tensor]:
        """``n`` parameter sets as ``{name: [n, *shape]}`` drawn from the posterior."""
        return sampling.around(self.map_params, self.deviations(self.noise(n, seed)))

    def sample(self, n: int, seed: int | torch.Generator = 0) -> Iterator[dict[str, Tensor]]:
        """Iterator over ``n`` parameter sets ``{name: tensor}`` (Bayesian parameters only)."""
        stacked = self.sample_stacked(n, seed)  # drawn (and ``n`` checked) when called, not when first iterated
        return ({k: v[i] for k, v in stacked.items()} for i in range(int(n)))

    def sample_chunks(self, n: int, chunk_size: int, seed: int | torch.Generator = 0) -> Iterator[dict[str, Tensor]]:
        """``n`` parameter sets drawn ``chunk_size`` at a time from one generator: ``{name: [k, *shape]}``."""
        return sampling.sample_chunks(self.blocks, self.names, self.map_params, n, chunk_size,
                                      self.curvature_scale(), self.prior_precision, seed)

    # -- prediction ------------------------------------------------------------------------------
    def _chunks(self, inputs: Inputs, n_samples: int, seed: int | torch.Generator,
                chunk_size: int | None, differentiable: bool = False) -> Iterator[Tensor]:
        """The model's outputs ``[k, B, ...]`` at ``inputs`` under ``n_samples`` parameter sets, ``chunk_size``
        sets at a time (all at once for None); with their graph to ``inputs`` when ``differentiable``."""
        device = self.map_params[self.names[0]].device
        x = to_device(inputs, device)
        with eval_mode(self.model):
            if chunk_size is None:
                yield sampled_outputs(self.model, x, self.sample_stacked(n_samples, seed), None, differentiable)
                return
            for params in self.sample_chunks(n_samples, chunk_size, seed):
                yield sampled_outputs(self.model, x, params, None, differentiable)

    def predict(self, inputs: Inputs, n_samples: int = 30, seed: int | torch.Generator = 0,
                chunk_size: int | None = None, method: PredictiveMethod | str | None = None,
                covariance: bool = False, differentiable: bool = False,
                glm_variance: GLMVariance | str = "auto") -> Prediction:
        """Predictive mean and variance at ``inputs`` (as in a loader's item), shaped like the target.

        ``method="mc"``: Monte-Carlo Bayesian model average over ``n_samples`` parameter sets (the paper's
        T = 30); ``chunk_size`` draws and runs that many parameter sets at a time and averages them as a
        stream, so memory holds ``chunk_size`` sets, not ``n_samples`` (a 60-million-parameter model);
        same seed and chunk size, same result.
        ``method="glm"``: the linearised predictive at θ_MAP, mean ``f(x; θ*)`` and variance ``diag(J Σ Jᵀ)``
        (``chunk_size`` bounds the samples whose Jacobians are held at once); ``glm_variance="sampled"``:
        ``(1/S) Σ_s (J δ_s)²`` by ``S = n_samples`` JVPs (``chunk_size`` at a time), ``"auto"`` above
        :data:`~laplace_toolkit.sampled_glm.GLM_EXACT_MAX_OUTPUTS` output elements (docs/api.md, "Dense outputs").
        ``covariance=True``: also the joint ``covariance`` / ``total_covariance`` ``[B, K, K]`` of each sample's
        ``K = prod(target shape)`` elements (row-major, see :class:`Prediction`): ``J Σ Jᵀ`` for the GLM, the
        sample covariance of the means for MC; over ``B·K²`` of the chunk policy refused unless ``chunk_size``.
        ``differentiable=True``: every moment carries gradients to the input tensors (same values; MC at the
        seed's fixed parameter sets; the graph holds every chunk), see docs/api.md, "Differentiable predictive".
        """
        method = PredictiveMethod.check(DEFAULT_METHOD if method is None else method, "method")
        self.check_model()
        if differentiable and torch.is_inference_mode_enabled():
            raise RuntimeError("differentiable=True: no autograd graph can be built under torch.inference_mode(); "
                               "call predict outside it")
        if differentiable and not torch.is_grad_enabled():  # the graph, even under the caller's no_grad
            with torch.enable_grad():
                return self.predict(inputs, n_samples, seed, chunk_size, method, covariance, True, glm_variance)
        if method == PredictiveMethod.GLM:
            device = self.map_params[self.names[0]].device
            with eval_mode(self.model):
                return predict_glm(self, to_device(inputs, device), chunk_size, bool(covariance), bool(differentiable),
                                   glm_variance, n_samples, seed)
        acc = PredictionAccumulator(self.likelihood, self.noise_variance, bool(covariance), chunk_size)
        for outputs in self._chunks(inputs, n_samples, seed, chunk_size, bool(differentiable)):
            acc.add(outputs)
        return acc.prediction()

    def sample_outputs(self, inputs: Inputs, n_samples: int = 30, seed: int | torch.Generator = 0,
                       chunk_size: int | None = None) -> SampledOutputs:
        """The per-sample predictions at ``inputs`` under ``n_samples`` parameter sets drawn from the posterior
        (the sets :meth:`predict` with ``method="mc"`` averages): ``mean`` and ``noise_variance``, each
        ``[n_samples, B, ...]`` shaped like the targets, split by the likelihood (for a heteroscedastic one
        ``μ`` and ``e^s`` of every sample). The same seed gives the same parameter sets for every batch."""
        self.check_model()
        outs = [sampled_moments(self.likelihood, o, self.noise_variance)
                for o in self._chunks(inputs, n_samples, seed, chunk_size)]
        return SampledOutputs(torch.cat([o.mean for o in outs]), torch.cat([o.noise_variance for o in outs]))

    def predict_with(self, inputs: Inputs, params: dict[str, Tensor], chunk_size: int | None = None,
                     noise_scale: float | None = None, covariance: bool = False) -> Prediction:
        """The Bayesian model average for given stacked parameter sets ``{name: [T, *shape]}`` (the noise at
        ``noise_scale``, default the posterior's; ``covariance`` as in :meth:`predict`)."""
        self.check_model()
        device = self.map_params[self.names[0]].device
        with eval_mode(self.model):
            outputs = sampled_outputs(self.model, to_device(inputs, device), params, chunk_size)
        acc = PredictionAccumulator(self.likelihood, self.noise_variance_at(
            self.hyperparameters.replace(noise_scale=noise_scale).noise_scale), bool(covariance), chunk_size)
        acc.add(outputs)
        return acc.prediction()

    def predict_loader(self, loader: Iterable, n_samples: int = 30, seed: int = 0,
                       progress: bool = False, method: PredictiveMethod | str | None = None,
                       chunk_size: int | None = None, covariance: bool = False) -> tuple[Prediction, Tensor]:
        """Predict over a whole loader; returns (prediction, targets), pooled like :func:`concat_outputs`.

        ``"mc"``: one set of parameter samples for every batch; with ``chunk_size`` the samples are streamed
        per batch (re-drawn from ``seed``, so every batch sees the same parameter sets) and memory holds
        ``chunk_size`` of them at a time. ``"glm"``: ``chunk_size`` bounds the samples linearised at once.
        ``covariance``: each batch's as in :meth:`predict`, pooled (batches of one number of output elements).
        """
        method = PredictiveMethod.check(DEFAULT_METHOD if method is None else method, "method")
        stacked = method == PredictiveMethod.MC and chunk_size is None
        params = self.sample_stacked(n_samples, seed) if stacked else None
        preds, targets = [], []
        for i, item in enumerate(tqdm(loader_items(loader), desc="predict", disable=not progress, leave=False)):
            x, y = split_batch(item, i)
            if params is not None:
                preds.append(self.predict_with(x, params, covariance=covariance))
            else:
                preds.append(self.predict(x, n_samples, seed, chunk_size, method, covariance))
            targets.append(y)
        if not preds:
            raise ValueError("the loader yielded no batch")
        return concat_predictions(preds), concat_outputs(targets)

    # -- persistence -----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything needed to rebuild the posterior beside the same model (plain tensors and lists)."""
        return persistence.posterior_state(self)

    def save(self, path: str | Path) -> None:
        """Write :meth:`state_dict` with ``torch.save``, atomically: a failed save leaves the old file intact
        (see :mod:`laplace_toolkit.persistence`)."""
        persistence.save_state(self.state_dict(), path)

    def __repr__(self) -> str:
        return (f"Posterior(structure='{self.structure}', fisher='{self.fisher}', num_params={self.num_params}, "
                f"likelihood={type(self.likelihood).__name__}, scale={self.scale:.4g}, "
                f"prior_precision={self.prior_precision:.4g}, noise_scale={self.noise_scale:.4g}"
                + ("" if self.hyperparameters.prior_ratios is None else ", layer_prior_precision={"
                   + ", ".join(f"'{k}': {v:.4g}" for k, v in self.layer_prior_precision.items()) + "}") + ")")


def load_posterior(path: str | Path, model: nn.Module, load_map: bool = False,
                   likelihood: Likelihood | None = None) -> Posterior:
    """Load a posterior saved by :meth:`Posterior.save` beside ``model``.

    Uses ``torch.load(weights_only=True)``. Any file that is not a readable posterior (truncated, something
    else, a newer format) raises one ``ValueError`` that names the path and what was expected. The model must
    hold the posterior's θ_MAP: a parameter name, shape or value that differs is refused, naming the parameter
    (the one with the largest difference for values), unless ``load_map=True``, which copies the stored θ_MAP
    into the model's parameters. The likelihood is rebuilt by its registered name
    (:func:`~laplace_toolkit.register_likelihood`), or ``likelihood`` is used instead.
    """
    return Posterior(**persistence.posterior_arguments(path, model, load_map, likelihood))
