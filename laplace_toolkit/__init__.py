"""laplace_toolkit: Laplace-approximation posteriors for any trained PyTorch regressor."""

from .curvature.blocks import EigendecompositionError
from .curvature.layers import LayerRule, LinearRule, register_layer
from .fit import fit_laplace
from .likelihood import GaussianLikelihood, HeteroscedasticGaussianLikelihood, Likelihood
from .persistence import load_posterior
from .posterior import Posterior
from .predictive import Prediction
from .splits import region_split
from .tuning import TuneResult, tune

__version__ = "0.1.0"

__all__ = [
    "EigendecompositionError",
    "GaussianLikelihood",
    "HeteroscedasticGaussianLikelihood",
    "LayerRule",
    "Likelihood",
    "LinearRule",
    "Posterior",
    "Prediction",
    "TuneResult",
    "fit_laplace",
    "load_posterior",
    "region_split",
    "register_layer",
    "tune",
]
