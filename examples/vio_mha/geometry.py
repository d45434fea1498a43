"""SE(3) geometry for odometry: one Euler convention with an exact inverse, relative poses, integration.

Conventions (every function below):

- A rotation from Euler angles ``(rx, ry, rz)`` is ``R = Rz(rz) · Ry(ry) · Rx(rx)`` (about x first,
  then y, then z, all about the *fixed* axes). In KITTI's camera frame (x right, y down, z forward) these
  are pitch (rx), yaw (ry) and roll (rz), the names the rest of the showcase uses. ``matrix_to_euler`` returns
  ``ry ∈ [−π/2, π/2]`` and ``rx, rz ∈ (−π, π]``; at gimbal lock (``|ry| = π/2``) it puts ``rz = 0``.
  ``euler_to_matrix(matrix_to_euler(R)) == R`` for every rotation, and
  ``matrix_to_euler(euler_to_matrix(a)) == a`` for every ``a`` inside those ranges off the lock.
- A 6-vector pose is ``[tx, ty, tz, rx, ry, rz]``; its matrix is ``[[R, t], [0, 1]]`` (4×4).
- The relative pose of frame ``i`` is ``inv(T_{i−1}) · T_i``: the motion from frame ``i−1`` to ``i``
  expressed in frame ``i−1``. ``integrate`` is its exact inverse.

All functions are pure and batched over leading dimensions (``...``).
"""

from __future__ import annotations

import torch
from torch import Tensor

# below this |cos(ry)| the decomposition treats the rotation as gimbal-locked
_LOCK_EPS = 1e-12


def euler_to_matrix(angles: Tensor) -> Tensor:
    """Rotation matrices ``Rz(rz)·Ry(ry)·Rx(rx)``. ``angles``: (..., 3) as ``(rx, ry, rz)`` → (..., 3, 3)."""
    rx, ry, rz = angles.unbind(-1)
    cx, sx = torch.cos(rx), torch.sin(rx)
    cy, sy = torch.cos(ry), torch.sin(ry)
    cz, sz = torch.cos(rz), torch.sin(rz)
    rows = [
        cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx,
        sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx,
        -sy, cy * sx, cy * cx,
    ]
    return torch.stack(rows, dim=-1).reshape(*angles.shape[:-1], 3, 3)


def matrix_to_euler(rotation: Tensor) -> Tensor:
    """Inverse of ``euler_to_matrix``. ``rotation``: (..., 3, 3) → (..., 3) as ``(rx, ry, rz)``.

    ``ry = atan2(−R20, √(R00² + R10²))``; off the lock ``rx = atan2(R21, R22)``, ``rz = atan2(R10, R00)``;
    at the lock ``rz = 0`` and ``rx = atan2(−R12, R11)``, which is exact there because then
    ``R = Ry(±π/2)·Rx(rx)``.
    """
    r = rotation
    cos_y = torch.sqrt(r[..., 0, 0] ** 2 + r[..., 1, 0] ** 2)
    ry = torch.atan2(-r[..., 2, 0], cos_y)
    locked = cos_y < _LOCK_EPS
    rx = torch.where(locked, torch.atan2(-r[..., 1, 2], r[..., 1, 1]), torch.atan2(r[..., 2, 1], r[..., 2, 2]))
    rz = torch.where(locked, torch.zeros_like(ry), torch.atan2(r[..., 1, 0], r[..., 0, 0]))
    return torch.stack([rx, ry, rz], dim=-1)


def pose_to_matrix(pose: Tensor) -> Tensor:
    """``[tx, ty, tz, rx, ry, rz]`` (..., 6) → homogeneous transforms (..., 4, 4)."""
    out = torch.zeros(*pose.shape[:-1], 4, 4, dtype=pose.dtype, device=pose.device)
    out[..., :3, :3] = euler_to_matrix(pose[..., 3:])
    out[..., :3, 3] = pose[..., :3]
    out[..., 3, 3] = 1.0
    return out


def matrix_to_pose(transform: Tensor) -> Tensor:
    """Homogeneous transforms (..., 4, 4) (or 3×4) → ``[tx, ty, tz, rx, ry, rz]`` (..., 6)."""
    return torch.cat([transform[..., :3, 3], matrix_to_euler(transform[..., :3, :3])], dim=-1)


def inverse(transform: Tensor) -> Tensor:
    """Exact inverse of rigid transforms: ``[[Rᵀ, −Rᵀt], [0, 1]]``. (..., 4, 4) → (..., 4, 4)."""
    rt = transform[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(transform)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ transform[..., :3, 3:4]).squeeze(-1)
    out[..., 3, 3] = 1.0
    return out


def relative_poses(transforms: Tensor) -> Tensor:
    """Relative poses ``inv(T_{i−1})·T_i`` as 6-vectors. ``transforms``: (..., n, 4, 4) → (..., n−1, 6)."""
    if transforms.shape[-3] < 2:
        raise ValueError(f"relative_poses needs at least 2 poses, got {transforms.shape[-3]}")
    return matrix_to_pose(inverse(transforms[..., :-1, :, :]) @ transforms[..., 1:, :, :])


def integrate(relative: Tensor, start: Tensor | None = None) -> Tensor:
    """Compose relative poses into absolute ones: ``T_0 = start``, ``T_i = T_{i−1}·pose_to_matrix(rel_i)``.

    ``relative``: (..., n, 6); ``start``: (..., 4, 4) or None (identity) → (..., n+1, 4, 4). A batch of
    sampled relative-pose sequences (S, n, 6) gives S sampled trajectories.
    """
    steps = pose_to_matrix(relative)
    if start is None:
        start = torch.eye(4, dtype=relative.dtype, device=relative.device).expand(*relative.shape[:-2], 4, 4)
    out = [start]
    for i in range(relative.shape[-2]):
        out.append(out[-1] @ steps[..., i, :, :])
    return torch.stack(out, dim=-3)


def rotation_angle(rotation: Tensor) -> Tensor:
    """Angle of rotations (..., 3, 3) → (...,): ``acos(clip((trace − 1)/2, −1, 1))`` (the devkit's formula)."""
    trace = rotation[..., 0, 0] + rotation[..., 1, 1] + rotation[..., 2, 2]
    return torch.acos(torch.clamp(0.5 * (trace - 1.0), -1.0, 1.0))


def wrap_angle(angle: Tensor) -> Tensor:
    """Angles mapped to (−π, π]."""
    return torch.pi - torch.remainder(torch.pi - angle, 2 * torch.pi)


def position_covariance(trajectories: Tensor) -> tuple[Tensor, Tensor]:
    """Mean position and per-axis variance of sampled trajectories.

    ``trajectories``: (S, n, 4, 4) → mean (n, 3), variance (n, 3) (unbiased over the S samples).
    """
    positions = trajectories[..., :3, 3]
    return positions.mean(0), positions.var(0, unbiased=trajectories.shape[0] > 1)
