"""Does the MAP interpolate its training data? The ratio of the evidence's noise level to the MAP's own residual.

At the evidence's stationary point ``RSS/σ² = n − γ`` (γ the well-determined directions, the effective number of
parameters), so ``σ²_evidence / σ²_residual = n / (n − γ)``: 1 for a MAP far from its data's capacity, large when γ
uses up most of the n observations and the MAP fits its training points more closely than it predicts new ones.
``tune(post)`` reads it twice: to leave out clusters of samples rather than single ones (:data:`CLUSTER_RATIO`)
and, where it tunes by the evidence, to warn that the evidence explains the error as noise
(:data:`INTERPOLATION_RATIO`).
"""

from __future__ import annotations

import math
import warnings
from typing import TYPE_CHECKING

from .evidence import maximise_evidence

if TYPE_CHECKING:
    from .posterior import Posterior

__all__ = ["CLUSTER_RATIO", "INTERPOLATION_RATIO", "InterpolationWarning", "interpolation_ratio"]

#: ``tune(post)`` (``objective="auto"`` without validation data) leaves out clusters of samples (``"cluster_loo"``)
#: rather than single samples (``"loo"``) from this ratio up: γ ≥ 78 % of the n observations. Chosen on 6 networks
#: of UCI housing and concrete and checked on a third dataset, Auto MPG (docs/tuning.md, ``bench_loo_choice.py``)
CLUSTER_RATIO = 4.5
#: ``tune(post)`` warns, where it tunes by the evidence, from this ratio up: γ uses up 90 % of the n observations
INTERPOLATION_RATIO = 10.0


class InterpolationWarning(UserWarning):
    """``tune(post)``'s evidence put σ² far above the MAP's training residual σ²: the MAP interpolates its training
    data, and the evidence explains the error on new points as noise (docs/tuning.md, "Over-parameterised
    networks"). ``tune(post, val_loader)`` measures that error on held-out data."""


def interpolation_ratio(post: "Posterior", prior_range: tuple[float, float] = (1e-4, 1e10)) -> float:
    """``σ²_evidence / σ²_residual``: the noise level at the evidence's maximum over (τ within ``prior_range``, σ²),
    over the MAP's mean squared training residual per output element (``post.residual_noise_scale()``); inf when
    the residual is zero. Leaves the posterior's hyperparameters as they are. A likelihood that learns no noise
    level (``learns_noise = False``: a model that predicts its own noise) has no σ² to compare: ``ValueError``."""
    if not post.likelihood.learns_noise:
        raise ValueError(f"interpolation_ratio compares the evidence's noise level σ² with the training residual's; "
                         f"{type(post.likelihood).__name__} learns no noise level (the model predicts its own)")
    residual = post.residual_noise_scale()
    if not residual > 0:
        return math.inf
    return float(maximise_evidence(post, prior_range, learn_noise=True).noise_scale / residual)


def warn_if_interpolating(post: "Posterior") -> None:
    """Warn (:class:`InterpolationWarning`) when the posterior's σ², set by the evidence, is ≥
    :data:`INTERPOLATION_RATIO` × the training residual σ²."""
    residual = post.residual_noise_scale()
    ratio = post.noise_scale / residual if residual > 0 else math.inf
    if ratio >= INTERPOLATION_RATIO:
        warnings.warn(
            f"tune(post): the evidence sets the noise level σ² = {post.noise_scale:.3g}, {ratio:.3g}× the level of the "
            f"MAP's training residuals ({residual:.3g}; both as post.noise_scale): the MAP interpolates its training "
            f"data and the evidence explains the error on new points as noise. Pass held-out data, "
            f"tune(post, val_loader) (docs/tuning.md, 'Over-parameterised networks').", InterpolationWarning,
            stacklevel=3)
