"""The paper's MHA-VIO network and its three baselines, built from one preset.

Every network maps a window of frames to the relative poses between consecutive frames:
``model(images, imu)`` with images (B, T+1, 3, H, W) and IMU (B, T, S, 6) → poses (B, T, 6) as
``[tx, ty, tz, rx, ry, rz]`` (see ``geometry.py``).

=========  ============================================  ===========================================
name       fusion of visual v and inertial u features     core
=========  ============================================  ===========================================
deepvo     none (vision only)                             2-layer LSTM
vinet      concat(v, u)                                   2-layer bidirectional LSTM
soft       x ⊙ sigmoid(W x), x = concat(W_v v, W_u u)     2-layer bidirectional LSTM
mha        W · MultiHeadSelfAttention(x) over time        2-layer bidirectional LSTM
mha_nll    as mha                                        as mha, and a log-variance per output
=========  ============================================  ===========================================

``mha_nll`` returns (B, T, 12): the six poses, then six log-variances ``s`` of ``N(y; μ, diag(e^s))`` (the
model of ``lt.HeteroscedasticGaussianLikelihood``), trained with the Gaussian NLL. ``s`` carries the fixed
offsets ``−log λ`` of the paper's weighting λ = (1, 1, 1, β, β, β), so the head predicts the noise relative
to the β ratios, plus ``noise_gain · log(|μ| + noise_floor)``: a noise that scales with the predicted
motion, plus ``sensor_gain · sensor_features(images, imu, μ)``: what the camera delivered and how far the network's
yaw lies from the gyroscope's (buffers, zero gains until ``noise_head.fit_noise_head`` sets them after training).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from ..data.windows import GYRO_SCALE
from .encoders import FlowNetEncoder, IMUEncoder
from .presets import Preset, get_preset

MODEL_NAMES = ("deepvo", "vinet", "soft", "mha", "mha_nll")
DISPLAY_NAMES = {"deepvo": "DeepVO", "vinet": "VINet", "soft": "VIO Soft", "mha": "MHA", "mha_nll": "MHA (NLL)"}
#: the suffix of a network that also predicts its log-variance
NLL_SUFFIX = "_nll"
#: the paper's four networks
PAPER_MODELS = MODEL_NAMES[:4]


#: δ of the frame-difference feature ``log(mean (I_{t+1} − I_t)² + δ)`` (images in [−0.5, 0.5])
SENSOR_FLOOR = 1e-4
#: δ of the gyroscope-agreement feature ``log(|μ_yaw − ψ_gyro| + δ)``, rad: about what a sequence's own gyroscope
#: bias (0.001 rad/s on the synthetic car) and white noise add to the gyroscope's yaw over one interval
AGREEMENT_FLOOR = 3e-4
#: the camera's frame interval (KITTI's 10 Hz), s: the time the gyroscope's rate is integrated over per interval
FRAME_INTERVAL = 0.1
#: the IMU channel of the body's z (up) rate in the network's IMU input (B, T, S, 6): accelerometer xyz, gyroscope xyz
YAW_RATE_CHANNEL = 5
#: the output index of the yaw (rotation about the camera's y axis, down) in the six poses
YAW_OUTPUT = 4
#: the names of :func:`sensor_features`' columns
SENSOR_FEATURES = ("repeated frame", "frames caught up", "log frame-difference energy", "log(1 + repeats in window)",
                   "log yaw disagreement with the gyroscope")
#: the sizes of the groups of :func:`sensor_features`' columns that the noise refit penalises apart: the camera's
#: four, the gyroscope agreement
SENSOR_GROUPS = (4, 1)


def gyroscope_yaw(imu: Tensor, interval: float = FRAME_INTERVAL) -> Tensor:
    """The yaw the gyroscope measured over each interval: IMU (B, T, S, 6) in network units → (B, T) rad,
    ``ψ_gyro = −mean_k ω_z,k · Δt`` (the camera's y axis, down, is the body's −z; ω in rad/s is the input over
    ``GYRO_SCALE``). Exact for a constant rate; its error is the gyroscope's bias and noise times Δt."""
    return -imu[..., YAW_RATE_CHANNEL].mean(-1) / GYRO_SCALE * interval


def yaw_disagreement(poses: Tensor, imu: Tensor) -> Tensor:
    """``|μ_yaw − ψ_gyro|``: how far the network's yaw (poses (B, T, 6)) lies from the gyroscope's
    (:func:`gyroscope_yaw`) over each interval, (B, T) rad — the innovation a filter would test. A constant
    gyroscope bias moves both alike where the network follows the gyroscope."""
    return (poses[..., YAW_OUTPUT] - gyroscope_yaw(imu).to(poses)).abs()


def camera_features(images: Tensor, floor: float = SENSOR_FLOOR) -> Tensor:
    """What the camera delivered, per interval t of a window: images (B, T+1, 3, H, W) → (B, T, 4) with
    d_t = mean (I_{t+1} − I_t)² over the pixels,

    - ``repeated``: 1 where d_t = 0 exactly (a missing frame repeated; the synthetic car never stands), else 0;
    - ``caught up``: on a delivered frame, the number of repeated intervals right before it in the window
      (the motion of that many intervals arrives at once), else 0;
    - ``log(d_t + floor)``: the frame-difference energy;
    - ``log(1 + Σ_t repeated_t)``: the number of repeated intervals in the whole window, the same on each of
      its intervals (attention and the bidirectional LSTM spread a missing image over the window).
    """
    d = (images[:, 1:] - images[:, :-1]).pow(2).mean((2, 3, 4))
    repeated = (d == 0).to(images.dtype)
    runs, run = [], torch.zeros_like(d[:, 0])
    for t in range(d.shape[1]):
        runs.append(run * (1 - repeated[:, t]))
        run = (run + 1) * repeated[:, t]
    in_window = torch.log1p(repeated.sum(1, keepdim=True)).expand_as(repeated)
    return torch.stack([repeated, torch.stack(runs, 1), torch.log(d + floor), in_window], -1)


def sensor_features(images: Tensor, imu: Tensor, poses: Tensor, floor: float = SENSOR_FLOOR,
                    agreement_floor: float = AGREEMENT_FLOOR) -> Tensor:
    """The noise model's sensor features (:data:`SENSOR_FEATURES`), per interval of a window: images
    (B, T+1, 3, H, W), IMU (B, T, S, 6) and the network's poses (B, T, 6) → (B, T, 5), the four
    :func:`camera_features` and ``log(|μ_yaw − ψ_gyro| + agreement_floor)``, how far the network's yaw lies from
    the gyroscope's (:func:`yaw_disagreement`): large where the network's motion leaves what the IMU says,
    as in a turn sharper than any it was trained on."""
    camera = camera_features(images, floor)
    agreement = torch.log(yaw_disagreement(poses, imu).to(camera) + agreement_floor)
    return torch.cat([camera, agreement[..., None]], -1)


class SoftFusion(nn.Module):
    """Soft feature selection: ``x ⊙ sigmoid(Linear(x))``. (B, T, D) → (B, T, D)."""

    def __init__(self, width: int):
        super().__init__()
        self.mask = nn.Linear(width, width)

    def forward(self, x: Tensor) -> Tensor:
        """``x ⊙ sigmoid(mask(x))`` for fused features ``x`` ``[B, T, d]``."""
        return x * torch.sigmoid(self.mask(x))


class AttentionFusion(nn.Module):
    """Multi-head self-attention over the window's time steps, then one Linear: (B, T, D) → (B, T, D).

    ``causal=True`` masks future steps, for online use.
    """

    def __init__(self, width: int, heads: int, causal: bool = False):
        super().__init__()
        if width % heads:
            raise ValueError(f"the fused width {width} must be divisible by heads={heads}")
        self.attention = nn.MultiheadAttention(width, heads, batch_first=True)
        self.linear = nn.Linear(width, width)
        self.causal = causal

    def forward(self, x: Tensor) -> Tensor:
        """Self-attention over the window's intervals, then a linear map: ``[B, T, d]`` → ``[B, T, d]`` (causal when
        asked)."""
        mask = None
        if self.causal:
            t = x.shape[1]
            mask = torch.triu(torch.ones(t, t, dtype=torch.bool, device=x.device), diagonal=1)
        attended, _ = self.attention(x, x, x, attn_mask=mask, need_weights=False)
        return self.linear(attended)


class OdometryNet(nn.Module):
    """One of the networks (``kind`` in ``MODEL_NAMES``) at the sizes of ``preset``.

    ``beta``: the rotation weight λ of ``mha_nll``'s log-variance offsets (ignored by the others).
    """

    def __init__(self, kind: str, preset: Preset | str = "tiny", heads: int | None = None, causal: bool = False,
                 beta: float = 1000.0):
        super().__init__()
        if kind not in MODEL_NAMES:
            raise ValueError(f"unknown model {kind!r}; choose one of {MODEL_NAMES}")
        preset = get_preset(preset)
        self.name, self.preset = kind, preset
        self.predicts_variance = kind.endswith(NLL_SUFFIX)
        kind = self.kind = kind.removesuffix(NLL_SUFFIX)
        self.visual = FlowNetEncoder(preset)
        v, u = preset.visual_features, preset.inertial_features
        bidirectional = kind != "deepvo"
        if kind == "deepvo":
            width = v
        else:
            self.inertial = IMUEncoder(preset)
            width = v + u
        if kind in ("soft", "mha"):
            self.project_visual = nn.Linear(v, preset.modality_width)
            self.project_inertial = nn.Linear(u, preset.modality_width)
            width = 2 * preset.modality_width
            if kind == "soft":
                self.fusion = SoftFusion(width)
            else:
                self.fusion = AttentionFusion(width, heads or preset.heads, causal)
        self.core = nn.LSTM(width, preset.core_hidden, preset.core_layers, batch_first=True,
                            bidirectional=bidirectional)
        self.dropout = nn.Dropout(preset.core_dropout)
        outputs = 12 if self.predicts_variance else 6
        self.head = nn.Linear(preset.core_hidden * (2 if bidirectional else 1), outputs)
        scale = torch.tensor([1.0, 1.0, 1.0] + [preset.rotation_scale] * 3)
        offset = torch.tensor([0.0, 0.0, 0.0] + [-math.log(beta)] * 3)
        if self.predicts_variance:  # means scaled, log-variances offset by −log λ
            scale, offset = torch.cat([scale, torch.ones(6)]), torch.cat([torch.zeros(6), offset])
        else:
            offset = torch.zeros(6)
        self.register_buffer("output_scale", scale, persistent=False)
        self.register_buffer("output_offset", offset, persistent=False)
        if self.predicts_variance:  # s += gain · log(|μ| + floor) + sensor_gain · sensors; set after training
            self.register_buffer("noise_gain", torch.zeros(6, 6))
            self.register_buffer("noise_floor", torch.ones(6))
            self.register_buffer("sensor_gain", torch.zeros(6, len(SENSOR_FEATURES)))

    def fused_features(self, images: Tensor, imu: Tensor) -> Tensor:
        """The core LSTM's input (B, T, D) for images (B, T+1, 3, H, W) and IMU (B, T, S, 6)."""
        b, t1 = images.shape[:2]
        t = t1 - 1
        # (B·T, 6, H, W), stacked in channels-last memory, the layout the encoder runs in
        hwc = images.movedim(2, -1)
        pairs = torch.cat([hwc[:, :-1], hwc[:, 1:]], dim=-1).flatten(0, 1).movedim(-1, 1)
        v = self.visual(pairs).view(b, t, -1)
        if self.kind == "deepvo":
            return v
        u = self.inertial(imu.flatten(0, 1)).view(b, t, -1)
        if self.kind == "vinet":
            return torch.cat([v, u], dim=-1)
        x = torch.cat([self.project_visual(v), self.project_inertial(u)], dim=-1)
        return self.fusion(x)

    def forward(self, images: Tensor, imu: Tensor) -> Tensor:
        """Relative poses ``[B, T, 6]`` (and, predicting its variance, the six log-variances after them, ``[B, T,
        12]``) of ``images`` ``[B, T+1, 3, H, W]`` and ``imu`` ``[B, T, S, 6]``."""
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, T+1, 3, H, W), got {tuple(images.shape)}")
        if imu.dim() != 4 or imu.shape[:2] != (images.shape[0], images.shape[1] - 1) or imu.shape[-1] != 6:
            raise ValueError(f"imu must be (B, T, S, 6) with B, T = {images.shape[0]}, {images.shape[1] - 1}; "
                             f"got {tuple(imu.shape)}")
        out, _ = self.core(self.fused_features(images, imu))
        out = self.head(self.dropout(out)) * self.output_scale + self.output_offset
        if self.predicts_variance:
            motion = torch.log(out[..., :6].abs() + self.noise_floor)
            sensors = sensor_features(images, imu, out[..., :6])
            s = out[..., 6:] + motion @ self.noise_gain.T + sensors @ self.sensor_gain.T
            out = torch.cat([out[..., :6], s], dim=-1)
        return out

    def poses(self, output: Tensor) -> Tensor:
        """The six relative poses (..., 6) of an output (..., 6) or (..., 12)."""
        return output[..., :6]

    def fusion_parameters(self) -> int:
        """Parameters of the fusion block (VINet's concatenation has none; its width is reported instead)."""
        return sum(p.numel() for p in self.fusion.parameters()) if hasattr(self, "fusion") else 0


def build_model(kind: str, preset: Preset | str = "tiny", **kwargs) -> OdometryNet:
    """``OdometryNet(kind, preset)``; see the module docstring for the kinds."""
    return OdometryNet(kind, preset, **kwargs)


def count_parameters(module: nn.Module) -> int:
    """The number of parameters of ``module``."""
    return sum(p.numel() for p in module.parameters())


def parameter_table(preset: Preset | str = "paper") -> list[dict]:
    """Rows ``{model, total, fusion}`` of the paper's parameter table for ``preset``.

    Built on the meta device, so the 295-million-parameter paper VINet costs no memory.
    """
    rows = []
    with torch.device("meta"):
        for kind in PAPER_MODELS:
            m = build_model(kind, preset)
            if kind == "vinet":
                fusion = f"{m.preset.visual_features + m.preset.inertial_features:,} (concat width)"
            elif kind == "deepvo":
                fusion = "N/A"
            else:
                fusion = f"{m.fusion_parameters():,}"
            rows.append({"model": DISPLAY_NAMES[kind], "total": count_parameters(m), "fusion": fusion})
    return rows
