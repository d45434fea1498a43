"""Network sizes as plain config objects: the paper's (``paper``) and a CPU-sized one (``tiny``).

A preset only holds numbers; the model code in ``encoders.py`` / ``networks.py`` reads them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace


@dataclass(frozen=True)
class Preset:
    """Sizes of the four networks.

    Attributes:
        image_size: (H, W) the images are resized to.
        conv_channels: output channels of FlowNetS's nine convolutions
            (conv1, conv2, conv3, conv3_1, conv4, conv4_1, conv5, conv5_1, conv6).
        conv_kernels, conv_strides: their kernel sizes and strides (padding ``k // 2``).
        conv_dropout: dropout after every convolution block.
        imu_samples: IMU samples per frame interval (KITTI: 100 Hz IMU / 10 Hz camera = 10).
        imu_hidden, imu_layers: the bidirectional IMU LSTM.
        modality_width: VIO Soft / MHA project each modality to this width before fusing (fused width 2×).
        core_hidden, core_layers: the core LSTM (bidirectional except DeepVO's).
        heads: attention heads of the MHA fusion.
        core_dropout: dropout before the pose head.
        rotation_scale: fixed factor on the head's three rotation outputs (no parameters); below 1 it lets
            a small network emit the small per-frame rotations (~0.01 rad) at the same weight scale as the
            translations (~1 m).
    """

    name: str
    image_size: tuple[int, int]
    conv_channels: tuple[int, ...]
    conv_kernels: tuple[int, ...] = (7, 5, 5, 3, 3, 3, 3, 3, 3)
    conv_strides: tuple[int, ...] = (2, 2, 2, 1, 2, 1, 2, 1, 2)
    conv_dropout: float = 0.2
    imu_samples: int = 10
    imu_hidden: int = 15
    imu_layers: int = 2
    modality_width: int = 256
    core_hidden: int = 1000
    core_layers: int = 2
    heads: int = 8
    core_dropout: float = 0.2
    rotation_scale: float = 1.0

    def feature_size(self) -> tuple[int, int, int]:
        """(channels, height, width) of the visual encoder's output for ``image_size`` inputs."""
        h, w = self.image_size
        for k, s in zip(self.conv_kernels, self.conv_strides):
            p = k // 2
            h = (h + 2 * p - k) // s + 1
            w = (w + 2 * p - k) // s + 1
        return self.conv_channels[-1], h, w

    @property
    def visual_features(self) -> int:
        """Flattened visual feature width (paper: 1024 × 3 × 10 = 30,720)."""
        c, h, w = self.feature_size()
        return c * h * w

    @property
    def inertial_features(self) -> int:
        """Flattened IMU feature width: samples × 2 directions × hidden (paper: 10 × 2 × 15 = 300)."""
        return self.imu_samples * 2 * self.imu_hidden


PAPER = Preset(
    name="paper",
    image_size=(184, 608),
    conv_channels=(64, 128, 256, 256, 512, 512, 512, 512, 1024),
)

# 64×192 images; 9 convolutions with 8–64 channels → 64×1×3 = 192 visual features; 64-unit core LSTM.
TINY = Preset(
    name="tiny",
    image_size=(64, 192),
    conv_channels=(8, 16, 32, 32, 64, 64, 64, 64, 64),
    conv_dropout=0.0,
    imu_hidden=8,
    modality_width=32,
    core_hidden=64,
    core_layers=2,
    heads=4,
    core_dropout=0.0,
    rotation_scale=0.1,
)

PRESETS = {p.name: p for p in (PAPER, TINY)}


def get_preset(name: str | Preset, **overrides) -> Preset:
    """A preset by name (``"paper"`` or ``"tiny"``), optionally with fields replaced."""
    if isinstance(name, Preset):
        preset = name
    elif name in PRESETS:
        preset = PRESETS[name]
    else:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return replace(preset, **overrides) if overrides else preset
