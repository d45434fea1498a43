"""Networks of the MHA-VIO paper: encoders, the four fusions, presets."""

from .encoders import FlowNetEncoder, IMUEncoder, load_flownet_weights
from .networks import (
           DISPLAY_NAMES,
           MODEL_NAMES,
           PAPER_MODELS,
           OdometryNet,
           build_model,
           count_parameters,
           parameter_table,
)
from .presets import PAPER, PRESETS, TINY, Preset, get_preset

__all__ = ["DISPLAY_NAMES", "FlowNetEncoder", "IMUEncoder", "MODEL_NAMES", "OdometryNet", "PAPER", "PAPER_MODELS",
           "PRESETS", "Preset", "TINY", "build_model", "count_parameters", "get_preset", "load_flownet_weights",
           "parameter_table"]
