"""The likelihood interface: every question the curvature pass, the posterior, the predictives, tuning and
save / load ask of ``p(y | f)``. A new noise model is one class with these methods (the built-ins,
:mod:`.gaussian` and :mod:`.student_t`, use nothing else), registered by name for :func:`load_posterior`.

Notation: ``f`` a model output ``[B, ...]``, ``y`` its targets (shape :meth:`Likelihood.target_shape`), σ² the
posterior's ``noise_scale`` (a hyperparameter like τ, learned by :func:`laplace_toolkit.tune`; ``1`` means the
likelihood as constructed). The Fisher is stored at σ² = 1 and scaled by :meth:`Likelihood.fisher_scale`.

One optional method, outside the protocol: ``working_residuals(output, target)``, ``Λ⁻¹ ∂ log p(y | f)/∂f`` at
σ² = 1 shaped like the output (Λ the exact output Fisher), the residual of the linearised model's Gaussian
targets. With it, a likelihood whose model predicts its own noise (``learns_noise`` false) and whose output
Fisher is diagonal gets the leave-one-out likelihood of :mod:`.leave_one_out` (``tune(post)``'s default).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, runtime_checkable

import torch
from torch import Tensor

from .predictive import Prediction

if TYPE_CHECKING:
    from .options import FisherType


@dataclass
class TrainingResiduals:
    """What the curvature pass keeps of the training data's fit at θ_MAP, for the evidence and the noise.

    ``residual_variance`` ``[D]``: mean squared residual of :meth:`Likelihood.mean` per output (last dimension);
    ``rows``: the residual rows behind it (samples × positions); ``statistics`` ``[S]``: the sums over all
    training samples of :meth:`Likelihood.evidence_statistics` (``S`` may be 0).
    """

    residual_variance: Tensor
    rows: int
    statistics: Tensor


@runtime_checkable
class Likelihood(Protocol):
    """``p(y | f)``: the methods the library calls. Shapes: ``output`` ``[B, ...]`` as the model returns it."""

    #: the name the likelihood is saved under (:func:`register_likelihood`)
    name: ClassVar[str]
    #: whether the posterior learns a noise level σ² (false when the model predicts its own noise)
    learns_noise: ClassVar[bool]

    def target_shape(self, output: Tensor) -> torch.Size:
        """The shape targets of ``output`` have (raise ``ValueError`` for an output it cannot read)."""
        ...

    def mean(self, output: Tensor) -> Tensor:
        """The predicted mean of the target, shaped like the target."""
        ...

    def loss(self, output: Tensor, target: Tensor) -> Tensor:
        """The training loss, a scalar: ``mean_n −log p(y_n | f_n)`` up to a constant (sum over elements)."""
        ...

    def log_prob(self, output: Tensor, target: Tensor, noise_scale: float = 1.0) -> Tensor:
        """``log p(y | f)`` per target element at the noise level σ² = ``noise_scale``."""
        ...

    def backward_vectors(self, output: Tensor, target: Tensor, fisher: FisherType | str, mc_samples: int,
                         generator: torch.Generator) -> tuple[Tensor, list[float]]:
        """``[K, *output.shape]`` vectors ``v`` and weights ``w`` with ``F = mean_n Σ_k w_k (J_nᵀ v_nk)(J_nᵀ v_nk)ᵀ``
        at σ² = 1: the score at the data's targets (``"empirical"``), at ``mc_samples`` targets drawn from
        ``p(y | f)`` (``"mc"``), or square-root factors of the output-space Fisher (``"exact"``)."""
        ...

    def fisher_scale(self, noise_scale: float, fisher: FisherType | str) -> float:
        """The factor the Fisher stored at σ² = 1 takes at σ² = ``noise_scale``."""
        ...

    def noise_variance(self, noise_scale: float, like: Tensor) -> Tensor:
        """The noise variance per output ``[D]`` shared by all inputs at σ² (``like`` ``[D]`` gives dtype and
        size); zeros when the model predicts its noise."""
        ...

    def sample_moments(self, output: Tensor, noise_variance: Tensor) -> tuple[Tensor, Tensor]:
        """Per output the predictive mean and noise variance, each shaped like the target (``noise_variance``
        from :meth:`noise_variance`); ``output`` may carry leading sample dimensions."""
        ...

    def glm_prediction(self, mean: Tensor, variance: Tensor, noise_variance: Tensor) -> Prediction:
        """The predictive from the linearised output: ``mean = f(x; θ*)`` and ``variance = diag(J Σ Jᵀ)``, both
        ``[B, *output]``."""
        ...

    def evidence_statistics(self, output: Tensor, target: Tensor) -> Tensor:
        """``[S]`` sums over a batch's samples, added over the training data into
        :attr:`TrainingResiduals.statistics` (an empty tensor when the residual variance suffices)."""
        ...

    def log_likelihood(self, residuals: TrainingResiduals, noise_scale: float) -> float:
        """``log p(D | θ*)`` of the training data at σ² = ``noise_scale``."""
        ...

    def default_noise_scale(self, residuals: TrainingResiduals) -> float:
        """The σ² a posterior starts at: the maximum-likelihood value of the training residuals."""
        ...

    def state_dict(self) -> dict:
        """Plain tensors, numbers and strings that :meth:`from_state` rebuilds the likelihood from."""
        ...

    @classmethod
    def from_state(cls, state: dict) -> "Likelihood":
        """The likelihood of :meth:`state_dict`."""
        ...


#: the attributes and methods of :class:`Likelihood`
PROTOCOL_MEMBERS = sorted({n for n in vars(Likelihood) if not n.startswith("_")} | set(Likelihood.__annotations__))

#: name → class of every likelihood :func:`load_posterior` can rebuild
REGISTRY: dict[str, Any] = {}


def register_likelihood(cls: type) -> type:
    """Make ``cls`` loadable by :func:`laplace_toolkit.load_posterior` under ``cls.name`` (usable as a class
    decorator). Registering another class under a taken name raises ``ValueError``."""
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name:
        raise TypeError(f"{cls.__name__} needs a class attribute `name` (a non-empty string) to be registered")
    if REGISTRY.get(name, cls) is not cls:
        raise ValueError(f"the likelihood name {name!r} is taken by {REGISTRY[name].__name__}")
    REGISTRY[name] = cls
    return cls


def check_likelihood(likelihood: object) -> Likelihood:
    """``likelihood`` if it has every method of :class:`Likelihood`, else a ``TypeError`` naming the missing ones
    (or saying that a class was given where an instance is needed)."""
    if isinstance(likelihood, type):
        raise TypeError(f"likelihood must be an instance, got the class {likelihood.__name__}: "
                        f"pass {likelihood.__name__}(...)")
    missing = [m for m in PROTOCOL_MEMBERS if not hasattr(likelihood, m)]
    if missing:
        raise TypeError(f"likelihood must implement laplace_toolkit.Likelihood; {type(likelihood).__name__} "
                        f"lacks {missing}")
    return likelihood  # type: ignore[return-value]


def likelihood_from_state(state: dict) -> Likelihood:
    """Rebuild a registered likelihood from ``{"name": ..., **state}`` (older files: ``kind`` or nothing)."""
    name = state.get("name", state.get("kind", "gaussian"))
    if name not in REGISTRY:
        raise ValueError(f"the posterior was fitted with the likelihood {name!r}, which is not registered; call "
                         f"laplace_toolkit.register_likelihood on its class first (registered: {sorted(REGISTRY)})")
    return REGISTRY[name].from_state(state)


def exact_vectors(sqrt_fisher: Tensor, output: Tensor) -> tuple[Tensor, list[float]]:
    """``sqrt(Λ_k) e_k`` for every output element k of a sample, for every sample: ``[K, *output.shape]``, the
    backward vectors of the exact Fisher ``Jᵀ diag(Λ) J`` (``sqrt_fisher`` broadcasts to ``output``)."""
    per_sample = int(torch.Size(output.shape[1:]).numel())
    eye = torch.eye(per_sample, dtype=output.dtype, device=output.device).reshape(per_sample, *output.shape[1:])
    return eye[:, None] * sqrt_fisher.expand(output.shape)[None], [1.0] * per_sample
