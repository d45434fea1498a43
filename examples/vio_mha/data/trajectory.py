"""Smooth vehicle trajectories and the exact IMU they produce, for the synthetic world.

A trajectory is defined by cubic splines in time of the body position ``p(t)`` (world ENU, m) and the Euler
angles ``(roll, pitch, yaw)(t)`` of the body (forward-left-up) frame, ``R_wb = Rz(yaw)·Ry(pitch)·Rx(roll)``.
Because the splines are the ground truth, their derivatives give the exact IMU:

- specific force ``f_b = R_wbᵀ (p̈ − g)`` with ``g = (0, 0, −9.81)`` (at rest ``f_b = (0, 0, 9.81)``)
- body angular rate ``ω_b = E(roll, pitch) · (roll̇, pitcḣ, yaẇ)`` with the ZYX rate matrix ``E``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

GRAVITY_W = np.array([0.0, 0.0, -9.81])
IMU_RATE = 100.0  # Hz
FINE_RATE = 1000.0  # Hz used to integrate the heading into positions


def euler_zyx(angles: np.ndarray) -> np.ndarray:
    """``Rz(yaw)·Ry(pitch)·Rx(roll)`` for angles (..., 3) as (roll, pitch, yaw) → (..., 3, 3)."""
    r, p, y = angles[..., 0], angles[..., 1], angles[..., 2]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    out = np.empty(angles.shape[:-1] + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    out[..., 2, 0], out[..., 2, 1], out[..., 2, 2] = -sp, cp * sr, cp * cr
    return out


@dataclass
class Trajectory:
    """Body trajectory as splines over ``[0, duration]`` s."""

    position: CubicSpline  # t → (3,)
    angles: CubicSpline    # t → (roll, pitch, yaw)
    duration: float

    def pose(self, t: np.ndarray) -> np.ndarray:
        """World-from-body transforms (n, 4, 4) at times ``t`` (n,)."""
        out = np.zeros((len(t), 4, 4))
        out[:, :3, :3] = euler_zyx(self.angles(t))
        out[:, :3, 3] = self.position(t)
        out[:, 3, 3] = 1.0
        return out

    def imu(self, t: np.ndarray) -> np.ndarray:
        """Noise-free IMU (n, 6) at times ``t``: specific force (m/s²) and angular rate (rad/s), body frame."""
        ang, rates = self.angles(t), self.angles(t, 1)
        rot = euler_zyx(ang)
        acc = self.position(t, 2) - GRAVITY_W
        force = np.einsum("nji,nj->ni", rot, acc)
        r, p = ang[:, 0], ang[:, 1]
        dr, dp, dy = rates[:, 0], rates[:, 1], rates[:, 2]
        omega = np.stack([dr - np.sin(p) * dy,
                          np.cos(r) * dp + np.sin(r) * np.cos(p) * dy,
                          -np.sin(r) * dp + np.cos(r) * np.cos(p) * dy], axis=1)
        return np.concatenate([force, omega], axis=1)

    def velocity(self, t: np.ndarray) -> np.ndarray:
        """Velocity ``[len(t), 3]`` (m/s) at times ``t`` (s): the position's first derivative."""
        return self.position(t, 1)


def _smooth(rng: np.random.Generator, duration: float, spacing: float, draw, t: np.ndarray) -> np.ndarray:
    """A smooth random signal: values ``draw(k)`` at knots every ``spacing`` s, cubic-interpolated at ``t``."""
    knots = np.arange(0.0, duration + 2 * spacing, spacing)
    return CubicSpline(knots, draw(len(knots)), bc_type="natural")(t)


def _piecewise_curvature(duration: float, rng: np.random.Generator, t: np.ndarray, ramp: float = 1.5) -> np.ndarray:
    """Curvature (1/m) at ``t``: stretches of 3–9 s, half of them straight (exactly 0), the others arcs of
    radius 15–100 m to either side; a moving average over ``ramp`` s turns each step into a linear ramp (a
    clothoid, as roads are built)."""
    edges = np.concatenate([[-ramp], np.cumsum(rng.uniform(3.0, 9.0, int(duration / 3.0) + 3)) - ramp])
    turn = rng.random(len(edges)) < 0.5
    value = np.where(turn, rng.choice([-1.0, 1.0], len(edges)) / rng.uniform(15.0, 100.0, len(edges)), 0.0)
    dt = t[1] - t[0]
    padded = np.arange(t[0] - ramp, t[-1] + ramp + dt / 2, dt)
    steps = value[np.clip(np.searchsorted(edges, padded, side="right") - 1, 0, len(value) - 1)]
    width = max(1, int(round(ramp / dt)))
    smooth = np.convolve(steps, np.ones(width) / width, mode="same")
    offset = int(round(ramp / dt))
    return smooth[offset:offset + len(t)]


def random_trajectory(duration: float, rng: np.random.Generator) -> Trajectory:
    """A drive of ``duration`` s: speed 3–13 m/s; straights (half the time, curvature exactly 0 — there the
    IMU says nothing of the speed) and turns of radius 15–100 m joined by clothoids; mild slopes and roll."""
    fine = np.arange(0.0, duration + 1.0 / FINE_RATE, 1.0 / FINE_RATE)

    speed = np.clip(_smooth(rng, duration, 6.0, lambda k: rng.uniform(4.0, 12.0, k), fine), 3.0, 13.0)
    kappa = _piecewise_curvature(duration, rng, fine)
    dt = 1.0 / FINE_RATE
    yaw_rate = speed * kappa
    yaw = rng.uniform(-np.pi, np.pi) + np.concatenate([[0.0], np.cumsum(0.5 * (yaw_rate[1:] + yaw_rate[:-1]) * dt)])
    pitch = _smooth(rng, duration, 10.0, lambda k: rng.normal(0.0, 0.006, k), fine)
    pitch -= pitch.mean()
    # banking into turns plus a little noise
    wobble = _smooth(rng, duration, 5.0, lambda k: rng.normal(0, 0.003, k), fine)
    roll = 0.02 * np.tanh(speed * speed * kappa / 9.81 * 3) + wobble
    angles = np.stack([roll, pitch, yaw], axis=1)
    forward = euler_zyx(angles)[:, :, 0]  # body x axis in the world
    vel = speed[:, None] * forward
    pos = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (vel[1:] + vel[:-1]) * dt, axis=0)])
    pos[:, 2] += 0.93  # the IMU rides 0.93 m above the ground plane, as KITTI's OXTS does
    step = int(FINE_RATE / IMU_RATE)
    t = fine[::step]
    return Trajectory(CubicSpline(t, pos[::step]), CubicSpline(t, angles[::step]), float(t[-1]))


@dataclass
class IMUNoise:
    """IMU error model: white noise (per 100 Hz sample) and random-walk biases (per √s).

    The defaults are an uncalibrated consumer-grade MEMS unit (turn-on accelerometer bias of 30 mg) on a car,
    not KITTI's survey-grade OXTS: the accelerometer cannot tell the speed from the centripetal acceleration
    of a gentle turn, so translation needs the camera, as it does on a real car.
    """

    accel_noise: float = 0.1        # m/s²
    gyro_noise: float = 0.003       # rad/s
    accel_bias: float = 0.3         # initial bias std, m/s²
    gyro_bias: float = 0.001        # rad/s
    accel_bias_walk: float = 0.01   # m/s² per √s
    gyro_bias_walk: float = 0.0001  # rad/s per √s

    def apply(self, imu: np.ndarray, rng: np.random.Generator, rate: float = IMU_RATE) -> np.ndarray:
        """Noisy copy of ``imu`` (n, 6)."""
        n = len(imu)
        scale_w = np.array([self.accel_noise] * 3 + [self.gyro_noise] * 3)
        b0 = rng.normal(0.0, 1.0, 6) * np.array([self.accel_bias] * 3 + [self.gyro_bias] * 3)
        walk = np.array([self.accel_bias_walk] * 3 + [self.gyro_bias_walk] * 3) / np.sqrt(rate)
        bias = b0 + np.cumsum(rng.normal(0.0, 1.0, (n, 6)) * walk, axis=0)
        return imu + bias + rng.normal(0.0, 1.0, (n, 6)) * scale_w


def integrate_imu(imu: np.ndarray, dt: float, p0: np.ndarray, v0: np.ndarray, r0: np.ndarray) -> np.ndarray:
    """Strapdown integration of IMU samples (n, 6) at spacing ``dt`` → positions (n, 3).

    Attitude: ``R_{k+1} = R_k · exp([ω̄ dt]×)`` with ``ω̄`` the mean of consecutive rates; velocity and position
    by the trapezoid rule on ``a = R f + g``. Second order: the error shrinks like ``dt²``.
    """
    n = len(imu)
    pos, vel, rot = np.empty((n, 3)), v0.astype(float).copy(), r0.astype(float).copy()
    pos[0] = p0
    acc_prev = rot @ imu[0, :3] + GRAVITY_W
    for k in range(n - 1):
        w = 0.5 * (imu[k, 3:] + imu[k + 1, 3:]) * dt
        angle = np.linalg.norm(w)
        kx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        if angle > 1e-12:
            step = np.eye(3) + np.sin(angle) / angle * kx + (1 - np.cos(angle)) / angle ** 2 * kx @ kx
        else:
            step = np.eye(3) + kx
        rot = rot @ step
        acc = rot @ imu[k + 1, :3] + GRAVITY_W
        pos[k + 1] = pos[k] + vel * dt + (2 * acc_prev + acc) / 6 * dt * dt
        vel = vel + 0.5 * (acc_prev + acc) * dt
        acc_prev = acc
    return pos
