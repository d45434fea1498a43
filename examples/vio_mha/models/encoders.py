"""The two feature extractors: FlowNetS's convolutional encoder on an image pair, and the IMU LSTM."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from .presets import Preset

# FlowNetS's layer names, in order; the common FlowNet PyTorch checkpoints use ``<name>.0.weight`` for the
# convolution and ``<name>.1.{weight,bias,running_mean,running_var}`` for its BatchNorm.
CONV_NAMES = ("conv1", "conv2", "conv3", "conv3_1", "conv4", "conv4_1", "conv5", "conv5_1", "conv6")


class FlowNetEncoder(nn.Module):
    """FlowNetS encoder: nine ``Conv2d(bias=False) → BatchNorm → LeakyReLU(0.1) → Dropout`` blocks.

    Input: (B, 6, H, W), two RGB frames stacked on channels; output: (B, C·h·w) flattened features
    (paper preset: 6×184×608 → 1024×3×10 = 30,720).
    """

    def __init__(self, preset: Preset):
        super().__init__()
        in_ch = 6
        for name, out_ch, k, s in zip(CONV_NAMES, preset.conv_channels, preset.conv_kernels, preset.conv_strides):
            block = nn.Sequential(
                nn.Conv2d(in_ch, out_ch, k, stride=s, padding=k // 2, bias=False),
                nn.BatchNorm2d(out_ch),
                nn.LeakyReLU(0.1, inplace=True),
                nn.Dropout(preset.conv_dropout),
            )
            self.add_module(name, block)
            in_ch = out_ch

    def forward(self, pair: Tensor) -> Tensor:
        # channels-last memory: oneDNN's convolutions run about 20 % faster on it on the CPU (the values and
        # shapes are the same; ``docs/vio.md``, "Timing")
        """Features ``[B, C·h·w]`` of image pairs ``[B, 6, H, W]``."""
        x = pair.contiguous(memory_format=torch.channels_last)
        for name in CONV_NAMES:
            x = getattr(self, name)(x)
        return x.flatten(1)


class IMUEncoder(nn.Module):
    """Bidirectional LSTM over the IMU samples of one frame interval, flattened.

    Input: (B, S, 6) with S = ``preset.imu_samples`` (ax, ay, az, wx, wy, wz); output (B, S·2·hidden)
    (paper preset: 10 × 30 = 300).
    """

    def __init__(self, preset: Preset):
        super().__init__()
        self.lstm = nn.LSTM(6, preset.imu_hidden, preset.imu_layers, batch_first=True, bidirectional=True)

    def forward(self, imu: Tensor) -> Tensor:
        """Features ``[B, S·2·hidden]`` of one interval's IMU samples ``[B, S, 6]``."""
        out, _ = self.lstm(imu)
        return out.flatten(1)


def load_flownet_weights(encoder: FlowNetEncoder, path: str | Path) -> list[str]:
    """Load the convolution and BatchNorm weights of a FlowNetS checkpoint into ``encoder``.

    Accepts the common FlowNet PyTorch layout (a dict with ``state_dict`` or a bare state dict; keys
    ``conv1.0.weight``, ``conv1.1.running_mean``, …; an optional ``module.`` prefix). Keys of the decoder
    (``deconv*``, ``predict_flow*``, ``upsampled_flow*``) are ignored. Returns the loaded keys; raises
    ``ValueError`` naming the first key whose shape differs, or when no encoder key is found.
    """
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    state = ckpt.get("state_dict", ckpt) if isinstance(ckpt, dict) else None
    if not isinstance(state, dict):
        raise ValueError(f"{path}: not a FlowNet checkpoint (expected a dict of tensors)")
    own = encoder.state_dict()
    picked = {}
    for key, value in state.items():
        key = key.removeprefix("module.")
        if key.split(".")[0] not in CONV_NAMES or key not in own:
            continue
        if own[key].shape != value.shape:
            raise ValueError(f"{path}: {key} has shape {tuple(value.shape)}, the encoder needs "
                             f"{tuple(own[key].shape)} (is the checkpoint for this preset?)")
        picked[key] = value
    if not picked:
        raise ValueError(f"{path}: no FlowNetS encoder key (conv1.0.weight, …) found")
    own.update(picked)
    encoder.load_state_dict(own)
    return sorted(picked)
