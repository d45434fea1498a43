"""Windows of consecutive frames, and the tensors a network eats.

A window ``(sequence, start, length)`` covers frames ``start … start + length`` (``length`` relative poses).
``WindowData`` holds one sequence's images (uint8, at the model's size), IMU and relative poses in memory
and cuts windows out of them:

- images (T+1, 3, H, W) float in [−0.5, 0.5]
- imu (T, S, 6): accelerometer in g (``ACCEL_SCALE``) and gyroscope in rad per 0.1 s (``GYRO_SCALE``), so both
  channels are of order one
- targets (T, 6): relative poses ``inv(P_{i−1})·P_i`` as ``[tx, ty, tz, rx, ry, rz]``
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..geometry import relative_poses
from .kitti import Sequence, load_image

GRAVITY = 9.81
MIX_SEP = "|"  # a sequence's degraded copies are keyed name|preset
ACCEL_SCALE = 1.0 / GRAVITY  # network units per m/s²
GYRO_SCALE = 10.0            # network units per rad/s


@dataclass
class SequenceTensors:
    """A sequence ready for windowing: images (F, 3, H, W) uint8, imu (F−1, S, 6), targets (F−1, 6)."""

    name: str
    images: Tensor
    imu: Tensor
    targets: Tensor
    poses: np.ndarray    # (F, 4, 4) ground truth
    imu_gaps: np.ndarray  # (F−1,) bool

    @property
    def frames(self) -> int:
        """The number of images F."""
        return self.images.shape[0]

    def window(self, start: int, length: int) -> tuple[tuple[Tensor, Tensor], Tensor]:
        """((images (T+1, 3, H, W), imu (T, S, 6)), targets (T, 6)) for frames ``start … start + length``."""
        if start < 0 or length < 1 or start + length >= self.frames:
            raise ValueError(f"window start={start} length={length} does not fit {self.frames} frames of {self.name}")
        images = self.images[start:start + length + 1].float() / 255.0 - 0.5
        return (images, self.imu[start:start + length]), self.targets[start:start + length]


def sequence_tensors(seq: Sequence, image_size: tuple[int, int], samples: int = 10) -> SequenceTensors:
    """Load the images of ``seq`` at ``image_size`` (progress-free; a few ms per frame) and cut its IMU."""
    images = torch.from_numpy(np.stack([load_image(p, image_size) for p in seq.image_paths]))
    imu = np.asarray(seq.imu, dtype=np.float32)[:-1].reshape(seq.frames - 1, samples, 6).copy()
    imu[..., :3] *= ACCEL_SCALE
    imu[..., 3:] *= GYRO_SCALE
    targets = relative_poses(torch.from_numpy(seq.poses)).float()
    return SequenceTensors(seq.name, images, torch.from_numpy(imu), targets, seq.poses, seq.imu_gaps)


def contiguous_windows(frames: int, length: int) -> list[tuple[int, int]]:
    """(start, length) windows covering all ``frames − 1`` relative poses once, the last one shorter."""
    steps = frames - 1
    return [(s, min(length, steps - s)) for s in range(0, steps, length)]


def random_windows(frames: int, lengths: tuple[int, int], rng: np.random.Generator, count: int | None = None
                   ) -> list[tuple[int, int]]:
    """``count`` (default: about one pass over the sequence) windows of random length in ``lengths``."""
    lo, hi = lengths
    if lo < 1 or hi < lo or hi >= frames:
        raise ValueError(f"window lengths {lengths} must satisfy 1 ≤ min ≤ max < frames ({frames})")
    count = count or max(1, (frames - 1) * 2 // (lo + hi))
    out = []
    for _ in range(count):
        length = int(rng.integers(lo, hi + 1))
        out.append((int(rng.integers(0, frames - length)), length))
    return out


def stack_windows(items: list[tuple[tuple[Tensor, Tensor], Tensor]]) -> tuple[tuple[Tensor, Tensor], Tensor]:
    """Batch windows of equal length: ((B, T+1, 3, H, W), (B, T, S, 6)), (B, T, 6)."""
    images = torch.stack([i[0][0] for i in items])
    imu = torch.stack([i[0][1] for i in items])
    return (images, imu), torch.stack([i[1] for i in items])


class WindowLoader:
    """An iterable of ``((images, imu), targets)`` batches over fixed windows; every batch has one length.

    Windows are grouped by length (so they stack), then cut into batches of ``batch_size``; ``shuffle`` with
    ``seed`` reorders them each epoch (``set_epoch``). Degraded data is degraded sequences
    (``degrade.degrade_sequence``), so windows that share a frame agree on it.
    """

    def __init__(self, data: dict[str, SequenceTensors], windows: list[tuple[str, int, int]], batch_size: int = 8,
                 shuffle: bool = False, seed: int = 0):
        self.data, self.windows, self.batch_size = data, list(windows), batch_size
        self.shuffle, self.seed, self.epoch = shuffle, seed, 0

    def set_epoch(self, epoch: int) -> None:
        """Set the epoch that, with the seed, orders the shuffled batches (one order per epoch)."""
        self.epoch = epoch

    def batches(self) -> list[list[tuple[str, int, int]]]:
        """The windows ``(sequence, start, length)`` grouped into batches of one length, shuffled by (seed, epoch)
        when asked."""
        by_len: dict[int, list] = {}
        for w in self.windows:
            by_len.setdefault(w[2], []).append(w)
        bs = self.batch_size
        out = [ws[i:i + bs] for _, ws in sorted(by_len.items()) for i in range(0, len(ws), bs)]
        if self.shuffle:
            rng = np.random.default_rng([self.seed, self.epoch])
            out = [out[i] for i in rng.permutation(len(out))]
        return out

    def __len__(self) -> int:
        return len(self.batches())

    def __iter__(self):
        for group in self.batches():
            yield stack_windows([self.data[s].window(st, ln) for s, st, ln in group])
