"""Euler round trip (gimbal lock included), relative poses and integration as exact inverses."""

import math

import pytest
import torch

from examples.vio_mha.geometry import (
    euler_to_matrix,
    integrate,
    inverse,
    matrix_to_euler,
    matrix_to_pose,
    pose_to_matrix,
    relative_poses,
    rotation_angle,
)


def _random_rotations(n, gen):
    q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1).view(n, 3, 3)


def test_matrix_is_product_of_axis_rotations():
    a = torch.tensor([0.3, -0.7, 1.9], dtype=torch.float64)
    c, s = torch.cos(a), torch.sin(a)
    rx = torch.tensor([[1, 0, 0], [0, c[0], -s[0]], [0, s[0], c[0]]], dtype=torch.float64)
    ry = torch.tensor([[c[1], 0, s[1]], [0, 1, 0], [-s[1], 0, c[1]]], dtype=torch.float64)
    rz = torch.tensor([[c[2], -s[2], 0], [s[2], c[2], 0], [0, 0, 1]], dtype=torch.float64)
    torch.testing.assert_close(euler_to_matrix(a), rz @ ry @ rx)


def test_matrix_round_trip_random_rotations():
    gen = torch.Generator().manual_seed(0)
    r = _random_rotations(20000, gen)
    torch.testing.assert_close(euler_to_matrix(matrix_to_euler(r)), r, atol=1e-12, rtol=0)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_round_trip_at_and_near_gimbal_lock(sign):
    gen = torch.Generator().manual_seed(1)
    n = 2000
    rx = (torch.rand(n, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
    rz = (torch.rand(n, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
    for offset in (0.0, 1e-15, 1e-12, 1e-9, 1e-6, 1e-3):
        ry = torch.full((n,), sign * (math.pi / 2 - offset), dtype=torch.float64)
        r = euler_to_matrix(torch.stack([rx, ry, rz], 1))
        back = matrix_to_euler(r)
        torch.testing.assert_close(euler_to_matrix(back), r, atol=1e-12, rtol=0)
        if offset >= 1e-6:  # off the lock the angles themselves come back
            torch.testing.assert_close(back, torch.stack([rx, ry, rz], 1), atol=1e-7, rtol=0)


def test_angle_round_trip_inside_ranges():
    gen = torch.Generator().manual_seed(2)
    n = 20000
    a = torch.stack([(torch.rand(n, generator=gen) * 2 - 1) * math.pi,
                     (torch.rand(n, generator=gen) * 2 - 1) * (math.pi / 2 - 1e-3),
                     (torch.rand(n, generator=gen) * 2 - 1) * math.pi], 1).double()
    torch.testing.assert_close(matrix_to_euler(euler_to_matrix(a)), a, atol=1e-9, rtol=0)


def test_inverse_and_pose_round_trip():
    gen = torch.Generator().manual_seed(3)
    p = torch.randn(50, 6, generator=gen, dtype=torch.float64)
    p[:, 4] = p[:, 4].clamp(-1.5, 1.5)
    t = pose_to_matrix(p)
    torch.testing.assert_close(inverse(t) @ t, torch.eye(4, dtype=torch.float64).expand(50, 4, 4))
    torch.testing.assert_close(pose_to_matrix(matrix_to_pose(t)), t)


def test_integrate_inverts_relative_poses_batched():
    gen = torch.Generator().manual_seed(4)
    rel = torch.randn(3, 40, 6, generator=gen, dtype=torch.float64) * 0.3
    traj = integrate(rel)
    assert traj.shape == (3, 41, 4, 4)
    torch.testing.assert_close(relative_poses(traj), rel)
    torch.testing.assert_close(integrate(relative_poses(traj))[..., :3, :], traj[..., :3, :])


def test_rotation_angle():
    a = torch.tensor([[0.0, 0.0, 0.4], [0.2, 0.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(rotation_angle(euler_to_matrix(a)), torch.tensor([0.4, 0.2], dtype=torch.float64))
