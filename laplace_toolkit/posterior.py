"""The Laplace posterior ``N(θ_MAP, (N·F + τ·I)⁻¹)`` over the Bayesian parameters of a model."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable, Iterator

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from .batches import Inputs, concat_outputs, split_batch, to_device
from .curvature.blocks import Block, DiagonalBlock, KroneckerBlock
from .likelihood import GaussianLikelihood
from .predictive import Prediction, StreamingMoments, eval_mode, moments, sampled_outputs

FORMAT_VERSION = 1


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
    """Gaussian posterior with precision ``N·F + τ·I`` around θ_MAP, ``F`` split into blocks.

    Made by :func:`laplace_toolkit.fit_laplace`. ``scale`` (N) and ``prior_precision`` (τ) can be set at
    any time; everything that depends on them is closed-form in the stored curvature.
    """

    def __init__(self, model: nn.Module, blocks: list[Block], likelihood: GaussianLikelihood,
                 num_train: int, noise_variance: Tensor, structure: str, fisher: str,
                 scale: float | None = None, prior_precision: float = 1.0,
                 map_params: dict[str, Tensor] | None = None, num_rows: int | None = None):
        self.model = model
        self.blocks = blocks
        self.likelihood = likelihood
        self.num_train = int(num_train)
        self.num_rows = self.num_train if num_rows is None else int(num_rows)  # residual rows (samples × steps)
        self.noise_variance = noise_variance
        self.structure, self.fisher = structure, fisher
        order = [n for n, _ in model.named_parameters()]
        names = {n for b in blocks for n in b.names}
        self.names = [n for n in order if n in names]
        params = dict(model.named_parameters())
        self.map_params = map_params or {n: params[n].detach().clone() for n in self.names}
        self.scale = self.num_train if scale is None else scale
        self.prior_precision = prior_precision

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
        """{name: diagonal of F} (of ``G ⊗ A`` for Kronecker layers), shaped like the parameters."""
        return self._merge(b.fisher_diagonal() for b in self.blocks)

    def variance(self) -> dict[str, Tensor]:
        """{name: marginal variance}, the exact diagonal of ``(N·F + τI)⁻¹``."""
        return self._merge(b.variance(self.scale, self.prior_precision) for b in self.blocks)

    def log_det_precision(self, scale: float | None = None, prior_precision: float | None = None) -> Tensor:
        """``log det(N·F + τI)`` (for the posterior's N and τ unless given)."""
        N = self.scale if scale is None else scale
        tau = self.prior_precision if prior_precision is None else prior_precision
        return sum(b.log_det_precision(N, tau) for b in self.blocks)

    def log_likelihood(self) -> float:
        """``log p(D | θ*)`` of the training data at θ_MAP, from the residuals of the fitting pass:
        ``R · Σ_d [½ log(λ_d / 2π) − ½ λ_d σ̂²_d]`` (R residual rows, λ the likelihood precision,
        σ̂² the per-output residual variance)."""
        lam = self.likelihood.precision_like(self.noise_variance.double()).expand_as(self.noise_variance)
        nv = self.noise_variance.double()
        return float(self.num_rows * (0.5 * torch.log(lam / (2 * math.pi)) - 0.5 * lam * nv).sum())

    def log_evidence(self, scale: float | None = None, prior_precision: float | None = None) -> float:
        """Laplace log marginal likelihood for (N, τ) (default: the posterior's), in O(P):

        ``(N/n)·log p(D|θ*) + (P/2)·log τ − (τ/2)·‖θ*‖² − ½·log det(N·F + τI)``,

        the prior ``N(0, τ⁻¹I)`` over the Bayesian parameters and the likelihood tempered by ``N/n`` (n the
        training samples; with N = n it is the standard evidence). Only the last three terms depend on τ.
        """
        N = float(self.scale if scale is None else scale)
        tau = float(self.prior_precision if prior_precision is None else prior_precision)
        _positive("scale", N)
        _positive("prior_precision", tau)
        sq = sum(float((self.map_params[n].double() ** 2).sum()) for n in self.names)
        logdet = float(self.log_det_precision(N, tau))
        return (N / self.num_train) * self.log_likelihood() + 0.5 * self.num_params * math.log(tau) \
            - 0.5 * tau * sq - 0.5 * logdet

    # -- sampling --------------------------------------------------------------------------------
    def noise(self, n: int, seed: int | torch.Generator = 0) -> list[dict[str, Tensor]]:
        """Standard-normal draws, one dict per block, to be turned into samples by :meth:`deviations`."""
        if int(n) < 1:
            raise ValueError(f"the number of samples must be at least 1, got {n}")
        g = _generator(seed)
        return [b.noise(int(n), g) for b in self.blocks]

    def deviations(self, noise: list[dict[str, Tensor]], scale: float | None = None,
                   prior_precision: float | None = None) -> dict[str, Tensor]:
        """``{name: [n, *shape]}`` deviations from θ_MAP for given noise and (N, τ)."""
        N = self.scale if scale is None else scale
        tau = self.prior_precision if prior_precision is None else prior_precision
        return self._merge(b.scale_noise(z, N, tau) for b, z in zip(self.blocks, noise))

    def sample_stacked(self, n: int, seed: int | torch.Generator = 0) -> dict[str, Tensor]:
        """``n`` parameter sets as ``{name: [n, *shape]}`` drawn from the posterior."""
        dev = self.deviations(self.noise(n, seed))
        return {k: self.map_params[k] + d.to(self.map_params[k]) for k, d in dev.items()}

    def sample(self, n: int, seed: int | torch.Generator = 0) -> Iterator[dict[str, Tensor]]:
        """Iterator over ``n`` parameter sets ``{name: tensor}`` (Bayesian parameters only)."""
        stacked = self.sample_stacked(n, seed)
        for i in range(int(n)):
            yield {k: v[i] for k, v in stacked.items()}

    # -- prediction ------------------------------------------------------------------------------
    def predict(self, inputs: Inputs, n_samples: int = 30, seed: int | torch.Generator = 0,
                chunk_size: int | None = None, method: str = "mc") -> Prediction:
        """Predictive mean and variance at ``inputs`` (as in a loader's item), shaped like the output.

        ``method="mc"``: Monte-Carlo Bayesian model average over ``n_samples`` parameter sets (the paper's
        T = 30); ``chunk_size`` draws and runs that many parameter sets at a time and averages them as a
        stream, so memory holds ``chunk_size`` sets, not ``n_samples`` (a 60-million-parameter model);
        same seed and chunk size, same result.
        ``method="glm"``: the linearised predictive, mean ``f(x; θ*)`` and variance ``diag(J Σ Jᵀ)``
        (no sampling; ``chunk_size`` bounds the samples whose Jacobians are held at once).
        """
        if method == "glm":
            from .linearized import predict_glm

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
                acc.add(sampled_outputs(self.model, x, params))
        return acc.prediction(self.noise_variance)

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

    def predict_with(self, inputs: Inputs, params: dict[str, Tensor],
                     chunk_size: int | None = None) -> Prediction:
        """The Bayesian model average for given stacked parameter sets ``{name: [T, *shape]}``."""
        device = self.map_params[self.names[0]].device
        with eval_mode(self.model):
            outputs = sampled_outputs(self.model, to_device(inputs, device), params, chunk_size)
        return moments(outputs, self.noise_variance)

    def predict_loader(self, loader: Iterable, n_samples: int = 30, seed: int = 0,
                       progress: bool = False, method: str = "mc", chunk_size: int | None = None
                       ) -> tuple[Prediction, Tensor]:
        """Predict over a whole loader (one set of parameter samples for ``"mc"``); returns (prediction, targets).

        With ``chunk_size`` the samples are streamed per batch (re-drawn from ``seed``, so every batch sees
        the same parameter sets) and memory holds ``chunk_size`` of them at a time.
        """
        if chunk_size is not None:
            method = "stream"
        params = self.sample_stacked(n_samples, seed) if method == "mc" else None
        preds, targets = [], []
        for i, item in enumerate(tqdm(loader, desc="predict", disable=not progress, leave=False)):
            x, y = split_batch(item, i)
            if params is not None:
                preds.append(self.predict_with(x, params))
            elif method == "stream":
                preds.append(self.predict(x, n_samples, seed, chunk_size))
            else:
                preds.append(self.predict(x, method=method))
            targets.append(y)
        if not preds:
            raise ValueError("the loader yielded no batch")
        cat = lambda f: concat_outputs([f(p) for p in preds])  # noqa: E731
        return Prediction(cat(lambda p: p.mean), cat(lambda p: p.variance),
                          cat(lambda p: p.total_variance)), concat_outputs(targets)

    # -- persistence -----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything needed to rebuild the posterior beside the same model (plain tensors and lists)."""
        return {
            "format_version": FORMAT_VERSION,
            "names": list(self.names),
            "shapes": [list(self.map_params[n].shape) for n in self.names],
            "map_params": {n: self.map_params[n] for n in self.names},
            "blocks": [b.state_dict() for b in self.blocks],
            "likelihood": self.likelihood.state_dict(),
            "num_train": self.num_train,
            "num_rows": self.num_rows,
            "noise_variance": self.noise_variance,
            "structure": self.structure,
            "fisher": self.fisher,
            "scale": self.scale,
            "prior_precision": self.prior_precision,
        }

    def save(self, path: str | Path) -> None:
        """Write :meth:`state_dict` with ``torch.save``."""
        torch.save(self.state_dict(), path)

    def __repr__(self) -> str:
        return (f"Posterior(structure={self.structure!r}, fisher={self.fisher!r}, "
                f"num_params={self.num_params}, scale={self.scale:.4g}, "
                f"prior_precision={self.prior_precision:.4g})")


def load_posterior(path: str | Path, model: nn.Module) -> Posterior:
    """Load a posterior saved by :meth:`Posterior.save` for ``model``.

    Uses ``torch.load(weights_only=True)``; refuses a file whose parameter names or shapes differ from
    the model's, naming the first mismatch.
    """
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or state.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path} is not a laplace_toolkit posterior (format {FORMAT_VERSION})")
    params = dict(model.named_parameters())
    for name, shape in zip(state["names"], state["shapes"]):
        if name not in params:
            raise ValueError(f"the posterior in {path} has parameter '{name}', which the model lacks")
        if list(params[name].shape) != list(shape):
            raise ValueError(
                f"parameter '{name}' has shape {tuple(params[name].shape)} in the model but "
                f"{tuple(shape)} in the posterior saved in {path}"
            )
    device = params[state["names"][0]].device
    mv = lambda t: t.to(device)  # noqa: E731
    blocks: list[Block] = []
    for b in state["blocks"]:
        if b["kind"] == "diag":
            blocks.append(DiagonalBlock({n: mv(f) for n, f in b["fisher"].items()}))
        else:
            blocks.append(KroneckerBlock.from_state(
                {k: mv(v) if isinstance(v, Tensor) else v for k, v in b.items()}))
    return Posterior(
        model, blocks, GaussianLikelihood(state["likelihood"]["precision"]), state["num_train"],
        mv(state["noise_variance"]), state["structure"], state["fisher"], scale=state["scale"],
        prior_precision=state["prior_precision"],
        map_params={n: mv(t) for n, t in state["map_params"].items()}, num_rows=state.get("num_rows"),
    )
