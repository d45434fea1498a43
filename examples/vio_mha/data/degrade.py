"""Sensor degradations, drawn once per sequence and frame, with the masks of what they hit.

A degradation works on one whole sequence — images (F, 3, H, W) uint8 and IMU (F−1, S, 6) in the units of
``windows.py`` — so windows that share a frame see it corrupted the same way, and it returns
:class:`Hits`, which frames and frame intervals each corruption touched. Intensities are given in physical
units (pixels at KITTI's 376×1241, m/s², rad/s) and converted. Every function is pure and seeded by a
``torch.Generator``.

What the paper states and what this project chose (docs/vio.md gives the reasons):

- ``occlude`` — *paper*: a black patch of 200×200 px at KITTI's resolution; *ours*: its place is uniform,
  the patch is scaled per axis with the image.
- ``noise_blur`` — *paper*: "noise and blur"; *ours*: a Gaussian blur of σ = 4 px at KITTI's resolution,
  scaled with the image like the occlusion, then 5 % salt-and-pepper pixels.
- ``repeat_missing`` — *paper*: missing images; *ours*: a missing frame is the last delivered frame repeated
  (the camera driver's behaviour), never the first frame.
- ``imu_noise`` — *paper*: IMU noise; *ours*: accelerometer white noise of 0.5 m/s² in hit intervals, and a
  gyroscope bias that is a random walk over the whole sequence (starting at ±0.005 rad/s per axis, steps of
  0.0005 rad/s/√s).
- ``drop_imu`` — *paper*: missing IMU data; *ours*: in hit intervals half the samples are dropped and
  re-interpolated linearly from the samples that arrived (what a synchroniser does), never set to zero.

The probabilities per frame of the presets (0.3 / 0.3 / 0.1 vision, 0.5 / 0.2 IMU) are this project's, and
so is their time structure: the vision corruptions come in bursts of consecutive frames (occlusion 5 frames
at one place, noise + blur 3, missing images 3), the causes the paper names being persistent (dust or a
close object, fast motion or bad light, a disconnection or a tunnel); the IMU ones hit intervals
independently (packet loss).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, fields, replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .windows import ACCEL_SCALE, GYRO_SCALE, SequenceTensors

KITTI_SIZE = (376, 1241)
OCCLUSION_SIDE = 200
IMU_RATE = 100.0  # Hz: S samples per 0.1 s frame interval


def _hit(n: int, prob: float, gen: torch.Generator) -> Tensor:
    return torch.rand(n, generator=gen) < prob


def bursts(n: int, prob: float, length: int, gen: torch.Generator) -> tuple[Tensor, Tensor]:
    """Hits (n,) bool in bursts of ``length`` consecutive frames covering a fraction ``prob`` of them, and the
    burst index (n,) of every frame (-1 before the first). A burst starts at each frame with probability
    ``q = 1 − (1 − prob)^(1/length)``, so a frame is hit (by a burst started in the last ``length`` frames)
    with probability ``prob``."""
    if prob <= 0:
        return torch.zeros(n, dtype=torch.bool), torch.full((n,), -1)
    q = 1 - (1 - min(prob, 1.0)) ** (1 / length)
    starts = (torch.rand(n, generator=gen) < q).tolist()
    hit, index = torch.zeros(n, dtype=torch.bool), torch.full((n,), -1)
    burst, left = -1, 0
    for i, start in enumerate(starts):
        if start:
            burst, left = burst + 1, length
        if left > 0:
            hit[i], left = True, left - 1
        index[i] = burst
    return hit, index


def occlusion_size(image_size: tuple[int, int], side: float = OCCLUSION_SIDE) -> tuple[int, int]:
    """Patch (h, w) for images of ``image_size``: ``side`` px (200) at KITTI's 376×1241, scaled per axis and
    clipped to the image."""
    h, w = image_size
    return (min(h, max(1, round(side * h / KITTI_SIZE[0]))), min(w, max(1, round(side * w / KITTI_SIZE[1]))))


def blur_sigma_px(sigma_kitti: float, image_size: tuple[int, int]) -> float:
    """A blur σ given in pixels at KITTI's 376 rows, at ``image_size``: ``σ · H / 376``."""
    return sigma_kitti * image_size[0] / KITTI_SIZE[0]


def occlude(images: Tensor, hits: Tensor, gen: torch.Generator, burst: Tensor | None = None,
            side: float = OCCLUSION_SIDE) -> Tensor:
    """Black out one ``occlusion_size(side)`` patch at a uniform place in every hit frame, the same place for
    the frames of one burst (``burst``: (F,) burst index, from :func:`bursts`). images (F, 3, H, W) uint8."""
    f, _, h, w = images.shape
    ph, pw = occlusion_size((h, w), side)
    out = images.clone()
    place = torch.arange(f) if burst is None else burst.clamp_min(0)
    top = torch.randint(0, h - ph + 1, (f,), generator=gen)[place]
    left = torch.randint(0, w - pw + 1, (f,), generator=gen)[place]
    for i in hits.nonzero().flatten().tolist():
        y, x = int(top[i]), int(left[i])
        out[i, :, y:y + ph, x:x + pw] = 0
    return out


def _gaussian_kernel(sigma: float) -> Tensor:
    radius = max(1, int(3 * sigma + 0.5))
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def blur(frames: Tensor, sigma: float) -> Tensor:
    """Separable Gaussian blur of float frames (n, C, H, W), σ in pixels, borders replicated."""
    c = frames.shape[1]
    k = _gaussian_kernel(sigma)
    r = len(k) // 2
    x = F.pad(frames, (r, r, r, r), mode="replicate")
    x = F.conv2d(x, k.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    return F.conv2d(x, k.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)


def noise_blur(images: Tensor, hits: Tensor, gen: torch.Generator, amount: float = 0.05,
               sigma_kitti: float = 4.0) -> Tensor:
    """Blur hit frames (σ = ``blur_sigma_px(sigma_kitti)``), then set a fraction ``amount`` of their pixels
    to black or white (all channels). images (F, 3, H, W) uint8."""
    out = images.clone()
    if not hits.any():
        return out
    h, w = images.shape[-2:]
    x = blur(out[hits].float(), blur_sigma_px(sigma_kitti, (h, w)))
    u = torch.rand(x.shape[0], 1, h, w, generator=gen)
    x = torch.where(u < amount / 2, torch.zeros_like(x), x)
    x = torch.where(u > 1 - amount / 2, torch.full_like(x, 255.0), x)
    out[hits] = x.round().clamp(0, 255).to(images.dtype)
    return out


def repeat_missing(images: Tensor, hits: Tensor) -> Tensor:
    """Every hit frame replaced by the last frame that arrived before it (frame 0 always arrives)."""
    source = torch.arange(len(images))
    for i in range(1, len(images)):
        if hits[i]:
            source[i] = source[i - 1]
    return images[source]


def gyro_bias_walk(intervals: int, samples: int, gen: torch.Generator, start: float = 0.005,
                   walk: float = 0.0005) -> Tensor:
    """A gyroscope bias (intervals, samples, 3) in rad/s: ±``start`` per axis, then a random walk of
    ``walk`` rad/s/√s at ``IMU_RATE``."""
    b0 = (torch.randint(0, 2, (3,), generator=gen).float() * 2 - 1) * start
    steps = torch.randn(intervals * samples, 3, generator=gen) * (walk / IMU_RATE ** 0.5)
    return (b0 + steps.cumsum(0)).view(intervals, samples, 3)


def imu_noise(imu: Tensor, hits: Tensor, gen: torch.Generator, accel_noise: float = 0.5,
              gyro_bias: float = 0.005, gyro_walk: float = 0.0005) -> Tensor:
    """Accelerometer + N(0, accel_noise² (m/s²)²) in hit intervals; gyroscope + :func:`gyro_bias_walk` in
    every interval. imu (F−1, S, 6) in network units."""
    t, s, _ = imu.shape
    noise = torch.randn(t, s, 3, generator=gen) * (accel_noise * ACCEL_SCALE) * hits[:, None, None]
    bias = gyro_bias_walk(t, s, gen, gyro_bias, gyro_walk) * GYRO_SCALE
    return imu + torch.cat([noise, bias], -1).to(imu)


def drop_imu(imu: Tensor, hits: Tensor, gen: torch.Generator, fraction: float = 0.5) -> Tensor:
    """In hit intervals a ``fraction`` of the samples is lost; every lost sample is re-interpolated linearly
    (per channel, over the whole stream) from the samples that arrived. imu (F−1, S, 6)."""
    t, s, c = imu.shape
    lost = (torch.rand(t, s, generator=gen) < fraction) & hits[:, None]
    if not lost.any():
        return imu.clone()
    stream = imu.reshape(t * s, c).double().numpy()
    kept = ~lost.flatten().numpy()
    x = np.arange(t * s)
    filled = np.stack([np.interp(x, x[kept], stream[kept, k]) for k in range(c)], 1)
    return torch.from_numpy(filled).to(imu.dtype).view(t, s, c)


@dataclass(frozen=True)
class Hits:
    """What a degradation touched in one sequence of F frames: frame masks (F,) for the image corruptions,
    interval masks (F−1,) for the IMU ones. ``interval(name)`` gives any of them per relative pose."""

    occlusion: Tensor
    noise_blur: Tensor
    missing_images: Tensor
    imu_noise: Tensor
    missing_imu: Tensor

    def interval(self, name: str = "any") -> Tensor:
        """(F−1,) bool: relative poses touched by corruption ``name`` (a field, ``vision``, ``inertial`` or
        ``any``); an image corruption touches the two intervals its frame belongs to."""
        groups = {"vision": ("occlusion", "noise_blur", "missing_images"), "inertial": ("imu_noise", "missing_imu"),
                  "any": tuple(f.name for f in fields(self))}
        names = groups.get(name, (name,))
        out = torch.zeros(len(self.imu_noise), dtype=torch.bool)
        for n in names:
            m = getattr(self, n)
            out |= (m[:-1] | m[1:]) if len(m) == len(out) + 1 else m
        return out


@dataclass(frozen=True)
class Degradation:
    """Probabilities per frame (0 = off) and intensities of every corruption; :meth:`apply` applies them."""

    occlusion: float = 0.0
    noise_blur: float = 0.0
    missing_images: float = 0.0
    imu_noise: float = 0.0
    missing_imu: float = 0.0
    salt_pepper_amount: float = 0.05
    blur_sigma: float = 4.0         # px at KITTI's resolution
    accel_noise: float = 0.5        # m/s²
    gyro_bias: float = 0.005        # rad/s, initial
    gyro_walk: float = 0.0005       # rad/s/√s
    imu_drop_fraction: float = 0.5
    occlusion_side: float = OCCLUSION_SIDE  # px at KITTI's resolution
    occlusion_burst: int = 5        # frames per burst: dust or an object stays in view
    noise_blur_burst: int = 3       # a stretch of fast motion or bad light
    missing_burst: int = 3          # a disconnection or a tunnel

    @property
    def touches_vision(self) -> bool:
        """Whether any image corruption (occlusion, noise + blur, missing images) is on."""
        return self.occlusion > 0 or self.noise_blur > 0 or self.missing_images > 0

    @property
    def touches_imu(self) -> bool:
        """Whether any IMU corruption (noise, missing samples) is on."""
        return self.imu_noise > 0 or self.missing_imu > 0

    def apply(self, images: Tensor, imu: Tensor, gen: torch.Generator) -> tuple[Tensor, Tensor, Hits]:
        """Degrade one sequence: images (F, 3, H, W) uint8, imu (F−1, S, 6) → the same shapes and the hits."""
        f, t = len(images), len(imu)
        occluded, occlusion_burst = bursts(f, self.occlusion, self.occlusion_burst, gen)
        hits = Hits(occluded, bursts(f, self.noise_blur, self.noise_blur_burst, gen)[0],
                    bursts(f, self.missing_images, self.missing_burst, gen)[0],
                    _hit(t, self.imu_noise, gen), _hit(t, self.missing_imu, gen))
        hits.missing_images[0] = False
        if self.occlusion:
            images = occlude(images, hits.occlusion, gen, occlusion_burst, self.occlusion_side)
        if self.noise_blur:
            images = noise_blur(images, hits.noise_blur, gen, self.salt_pepper_amount, self.blur_sigma)
        if self.missing_images:
            images = repeat_missing(images, hits.missing_images)
        if self.imu_noise:
            imu = imu_noise(imu, hits.imu_noise, gen, self.accel_noise, self.gyro_bias, self.gyro_walk)
        if self.missing_imu:
            imu = drop_imu(imu, hits.missing_imu, gen, self.imu_drop_fraction)
        return images, imu, hits


def degrade_sequence(seq: SequenceTensors, degradation: Degradation, seed: int) -> tuple[SequenceTensors, Hits]:
    """A degraded copy of ``seq`` (same name, poses and targets) and its :class:`Hits`, seeded by ``seed``."""
    gen = torch.Generator().manual_seed(seed)
    images, imu, hits = degradation.apply(seq.images, seq.imu, gen)
    return replace(seq, images=images, imu=imu), hits


def degrade_split(data: dict[str, SequenceTensors], name: str, seed: int = 0
                  ) -> tuple[dict[str, SequenceTensors], dict[str, Hits]]:
    """Every sequence of ``data`` under degradation ``name`` (seeded per sequence by
    :func:`degradation_seed`), and their hits."""
    return degrade_with(data, get_degradation(name), name, seed)


def degrade_with(data: dict[str, SequenceTensors], degradation: Degradation, name: str, seed: int = 0
                 ) -> tuple[dict[str, SequenceTensors], dict[str, Hits]]:
    """Every sequence of ``data`` under ``degradation``, seeded per sequence by
    ``degradation_seed(name, sequence, seed)``, and their hits."""
    pairs = {n: degrade_sequence(s, degradation, degradation_seed(name, n, seed)) for n, s in data.items()}
    return {n: p[0] for n, p in pairs.items()}, {n: p[1] for n, p in pairs.items()}


_VISION = dict(occlusion=0.3, noise_blur=0.3, missing_images=0.1)
_INERTIAL = dict(imu_noise=0.5, missing_imu=0.2)
#: the presets of the paper's table
DEGRADATIONS = {
    "nominal": Degradation(),
    "inertial": Degradation(**_INERTIAL),
    "vision": Degradation(**_VISION),
    "all": Degradation(**_VISION, **_INERTIAL),
}
#: each vision corruption alone, at the ``vision`` preset's probability (the per-corruption report)
CORRUPTIONS = {
    "occlusion": Degradation(occlusion=_VISION["occlusion"]),
    "noise_blur": Degradation(noise_blur=_VISION["noise_blur"]),
    "missing_images": Degradation(missing_images=_VISION["missing_images"]),
}


@dataclass(frozen=True)
class SweepCorruption:
    """One corruption of the severity sweep: ``base`` (its probability, the other corruptions off) with the
    severity field ``field`` set to each of ``severities`` (the first is the preset's)."""

    base: Degradation
    field: str
    severities: tuple[float, ...]

    def at(self, value: float) -> Degradation:
        """The base degradation with this corruption's severity field set to ``value``."""
        return replace(self.base, **{self.field: value})


#: the severity sweep: each corruption alone, today's severity first, then harsher ones
SWEEP = {
    "occlusion": SweepCorruption(Degradation(occlusion=0.3), "occlusion_side", (200.0, 300.0, 376.0)),
    "noise_blur": SweepCorruption(Degradation(noise_blur=0.3), "blur_sigma", (4.0, 12.0, 24.0)),
    "missing_images": SweepCorruption(Degradation(missing_images=0.1), "missing_burst", (3, 6, 10)),
    "gyro_bias": SweepCorruption(Degradation(imu_noise=1.0, accel_noise=0.0), "gyro_bias", (0.005, 0.02, 0.05)),
    "accel_noise": SweepCorruption(Degradation(imu_noise=0.5, gyro_bias=0.0, gyro_walk=0.0), "accel_noise",
                                   (0.5, 2.0, 5.0)),
    "missing_imu": SweepCorruption(Degradation(missing_imu=0.2), "imu_drop_fraction", (0.5, 0.8, 0.95)),
}


def degradation_seed(name: str, sequence: str, seed: int = 0) -> int:
    """The seed of a (degradation, sequence) pair's corruption, so every model sees the same corrupted data;
    ``seed`` draws another world of corruptions. ``name``: a preset, or any other name (a sweep corruption)."""
    known = list({**DEGRADATIONS, **CORRUPTIONS})
    index = known.index(name) if name in known else 100 + zlib.crc32(name.encode()) % 800
    return 1_000_000 * seed + 1000 * index + zlib.crc32(sequence.encode()) % 1000


def get_degradation(name: str, **overrides) -> Degradation:
    """A named preset (``DEGRADATIONS`` or ``CORRUPTIONS``), optionally with fields replaced."""
    known = {**DEGRADATIONS, **CORRUPTIONS}
    if name not in known:
        raise ValueError(f"unknown degradation {name!r}; choose one of {list(known)}")
    return replace(known[name], **overrides)
