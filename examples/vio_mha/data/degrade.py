"""Sensor degradations of the paper's supplementary, applied on the fly to batches of windows.

Every function is pure (returns new tensors), seeded through a ``torch.Generator``, and works on the
network's inputs: images (B, T+1, 3, H, W) in [−0.5, 0.5] and IMU (B, T, S, 6) in the units of
``windows.py`` (intensities are given in m/s² and rad/s and converted). Each corruption hits a frame
(image) or a frame interval (IMU) with probability ``prob``.

- ``occlude``: a black patch of 200×200 pixels at KITTI's 376×1241 resolution, scaled to the image size.
- ``salt_pepper_blur``: Gaussian blur, then a fraction ``amount`` of pixels set to black or white.
- ``drop_images``: the whole frame set to 0 (no information).
- ``imu_noise_bias``: accelerometer white noise (m/s²) and a constant gyroscope bias (rad/s) per window.
- ``drop_imu``: a random fraction of the interval's IMU samples set to 0.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import Tensor

from .windows import ACCEL_SCALE, GYRO_SCALE

KITTI_SIZE = (376, 1241)
OCCLUSION_SIDE = 200


def _hit(shape: tuple[int, ...], prob: float, gen: torch.Generator) -> Tensor:
    return torch.rand(shape, generator=gen) < prob


def occlusion_size(image_size: tuple[int, int]) -> tuple[int, int]:
    """Patch (h, w) for images of ``image_size``: 200 px at KITTI's 376×1241, scaled per axis."""
    h, w = image_size
    return (max(1, round(OCCLUSION_SIDE * h / KITTI_SIZE[0])), max(1, round(OCCLUSION_SIDE * w / KITTI_SIZE[1])))


def occlude(images: Tensor, prob: float, gen: torch.Generator) -> Tensor:
    """Black out one patch (``occlusion_size``) at a random place in each hit frame."""
    b, t, _, h, w = images.shape
    ph, pw = occlusion_size((h, w))
    out = images.clone()
    hits = _hit((b, t), prob, gen)
    top = torch.randint(0, h - ph + 1, (b, t), generator=gen)
    left = torch.randint(0, w - pw + 1, (b, t), generator=gen)
    for i, j in hits.nonzero().tolist():
        y, x = int(top[i, j]), int(left[i, j])
        out[i, j, :, y:y + ph, x:x + pw] = -0.5
    return out


def _gaussian_kernel(sigma: float) -> Tensor:
    radius = max(1, int(3 * sigma + 0.5))
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def salt_pepper_blur(images: Tensor, prob: float, gen: torch.Generator, amount: float = 0.05,
                     sigma: float = 1.0) -> Tensor:
    """Blur hit frames with a Gaussian of ``sigma`` px, then set a fraction ``amount`` of pixels to ±0.5."""
    b, t, c, h, w = images.shape
    out = images.clone()
    hits = _hit((b, t), prob, gen)
    if not hits.any():
        return out
    frames = out[hits]  # (n, 3, H, W)
    k = _gaussian_kernel(sigma).to(images)
    r = len(k) // 2
    x = F.pad(frames, (r, r, r, r), mode="replicate")
    x = F.conv2d(x, k.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    x = F.conv2d(x, k.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)
    u = torch.rand(x.shape[0], 1, h, w, generator=gen).to(images)
    x = torch.where(u < amount / 2, torch.full_like(x, -0.5), x)
    x = torch.where(u > 1 - amount / 2, torch.full_like(x, 0.5), x)
    out[hits] = x
    return out


def drop_images(images: Tensor, prob: float, gen: torch.Generator) -> Tensor:
    """Set each hit frame to all zeros."""
    hits = _hit(images.shape[:2], prob, gen)
    return torch.where(hits[:, :, None, None, None], torch.zeros_like(images), images)


def imu_noise_bias(imu: Tensor, prob: float, gen: torch.Generator, accel_noise: float = 0.5,
                   gyro_bias: float = 0.02) -> Tensor:
    """In hit intervals: accelerometer + N(0, accel_noise² (m/s²)²); gyroscope + one bias per window
    drawn as ±``gyro_bias`` rad/s per axis."""
    b, t, s, _ = imu.shape
    hits = _hit((b, t), prob, gen)[:, :, None, None].to(imu)
    noise = torch.randn(b, t, s, 3, generator=gen).to(imu) * (accel_noise * ACCEL_SCALE)
    bias = (torch.randint(0, 2, (b, 1, 1, 3), generator=gen).to(imu) * 2 - 1) * (gyro_bias * GYRO_SCALE)
    return imu + hits * torch.cat([noise, bias.expand(b, t, s, 3)], dim=-1)


def drop_imu(imu: Tensor, prob: float, gen: torch.Generator, fraction: float = 0.5) -> Tensor:
    """In hit intervals, zero a random ``fraction`` of the IMU samples (all six channels)."""
    b, t, s, _ = imu.shape
    hits = _hit((b, t), prob, gen)[:, :, None]
    dropped = torch.rand(b, t, s, generator=gen) < fraction
    return torch.where((hits & dropped)[..., None], torch.zeros_like(imu), imu)


@dataclass(frozen=True)
class Degradation:
    """Probabilities per frame (0 = off) and intensities of every corruption; ``__call__`` applies them."""

    occlusion: float = 0.0
    noise_blur: float = 0.0
    missing_images: float = 0.0
    imu_noise: float = 0.0
    missing_imu: float = 0.0
    salt_pepper_amount: float = 0.05
    blur_sigma: float = 1.0
    accel_noise: float = 0.5
    gyro_bias: float = 0.02
    imu_drop_fraction: float = 0.5

    @property
    def touches_vision(self) -> bool:
        return self.occlusion > 0 or self.noise_blur > 0 or self.missing_images > 0

    @property
    def touches_imu(self) -> bool:
        return self.imu_noise > 0 or self.missing_imu > 0

    def __call__(self, images: Tensor, imu: Tensor, gen: torch.Generator) -> tuple[Tensor, Tensor]:
        if self.occlusion:
            images = occlude(images, self.occlusion, gen)
        if self.noise_blur:
            images = salt_pepper_blur(images, self.noise_blur, gen, self.salt_pepper_amount, self.blur_sigma)
        if self.missing_images:
            images = drop_images(images, self.missing_images, gen)
        if self.imu_noise:
            imu = imu_noise_bias(imu, self.imu_noise, gen, self.accel_noise, self.gyro_bias)
        if self.missing_imu:
            imu = drop_imu(imu, self.missing_imu, gen, self.imu_drop_fraction)
        return images, imu


_VISION = dict(occlusion=0.3, noise_blur=0.3, missing_images=0.1)
_INERTIAL = dict(imu_noise=0.5, missing_imu=0.2)
DEGRADATIONS = {
    "nominal": Degradation(),
    "inertial": Degradation(**_INERTIAL),
    "vision": Degradation(**_VISION),
    "all": Degradation(**_VISION, **_INERTIAL),
}


def get_degradation(name: str, **overrides) -> Degradation:
    """A named preset (``nominal``, ``inertial``, ``vision``, ``all``), optionally with fields replaced."""
    if name not in DEGRADATIONS:
        raise ValueError(f"unknown degradation {name!r}; choose one of {list(DEGRADATIONS)}")
    return replace(DEGRADATIONS[name], **overrides)
