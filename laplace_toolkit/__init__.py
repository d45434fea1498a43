"""laplace_toolkit: Laplace-approximation posteriors for any trained PyTorch regressor."""

from .curvature.blocks import EigendecompositionError
from .curvature.layers import LayerRule, LinearRule, register_layer
from .ensemble import LaplaceEnsemble, fit_ensemble, load_ensemble
from .fit import fit_laplace
from .gaussian import GaussianLikelihood, HeteroscedasticGaussianLikelihood
from .interpolation import interpolation_ratio
from .likelihood import Likelihood, TrainingResiduals, register_likelihood
from .options import FisherType, GLMVariance, PredictiveMethod, Structure
from .posterior import Hyperparameters, Posterior, load_posterior
from .predictive import Prediction, SampledOutputs
from .splits import region_split
from .student_t import StudentTLikelihood
from .tuning import InterpolationWarning, TuneResult, tune

__version__ = "0.1.0"

__all__ = [
    "EigendecompositionError",
    "FisherType",
    "GLMVariance",
    "GaussianLikelihood",
    "HeteroscedasticGaussianLikelihood",
    "InterpolationWarning",
    "LaplaceEnsemble",
    "Hyperparameters",
    "LayerRule",
    "Likelihood",
    "LinearRule",
    "Posterior",
    "Prediction",
    "PredictiveMethod",
    "SampledOutputs",
    "Structure",
    "StudentTLikelihood",
    "TrainingResiduals",
    "TuneResult",
    "fit_ensemble",
    "fit_laplace",
    "interpolation_ratio",
    "load_ensemble",
    "load_posterior",
    "region_split",
    "register_likelihood",
    "register_layer",
    "tune",
]
