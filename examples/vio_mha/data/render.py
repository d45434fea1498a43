"""A vectorised pinhole renderer of a textured ground plane with vertical cylinders (poles, trees, pillars).

Enough geometry for visual odometry: the ground texture moves with translation and rotation, the cylinders
give parallax at many depths. World frame ENU (z up, ground plane ``z = 0``); camera frame as KITTI's
(x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

# rotation body (forward-left-up) ← camera (right-down-forward) and the camera's place on the vehicle
BODY_FROM_CAMERA = np.array([
    [0.0, 0.0, 1.0, 0.27],
    [-1.0, 0.0, 0.0, 0.0],
    [0.0, -1.0, 0.0, 0.72],
    [0.0, 0.0, 0.0, 1.0],
])
KITTI_FX_OVER_WIDTH = 718.856 / 1241.0  # KITTI's focal length relative to the image width
SKY_TOP, SKY_HORIZON = np.array([0.35, 0.55, 0.85]), np.array([0.85, 0.88, 0.92])
FOG_DISTANCE = 90.0
VIEW_DISTANCE = 70.0


def intrinsics(size: tuple[int, int]) -> np.ndarray:
    """3×3 pinhole matrix for an image of ``size = (H, W)`` with KITTI's field of view."""
    h, w = size
    f = KITTI_FX_OVER_WIDTH * w
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


@dataclass
class World:
    """Ground texture (sum of plane waves) and cylinders (M, 8): x, y, radius, height, r, g, b, stripe freq."""

    wave_dirs: np.ndarray    # (K, 2) unit vectors × spatial frequency (cycles / m)
    wave_phase: np.ndarray   # (K,)
    wave_amp: np.ndarray     # (K,)
    cylinders: np.ndarray    # (M, 8)

    def __post_init__(self):
        self._tree = cKDTree(self.cylinders[:, :2]) if len(self.cylinders) else None


def random_world(path_xy: np.ndarray, rng: np.random.Generator) -> World:
    """Texture and cylinders placed beside the path (n, 2) (never on it)."""
    k = 28
    freq = np.exp(rng.uniform(np.log(1 / 10.0), np.log(1 / 0.3), k))
    theta = rng.uniform(0, np.pi, k)
    dirs = np.stack([np.cos(theta), np.sin(theta)], 1) * freq[:, None]
    amp = rng.uniform(0.5, 1.0, k) / np.sqrt(k)
    # sample the path every ~4 m
    seg = np.linalg.norm(np.diff(path_xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    stations = np.interp(np.arange(0.0, s[-1], 4.0), s, np.arange(len(path_xy)))
    idx = np.clip(stations.astype(int), 0, len(path_xy) - 2)
    pts = path_xy[idx]
    tangent = path_xy[idx + 1] - path_xy[idx]
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True) + 1e-12
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    cyl = []
    for side in (-1.0, 1.0):
        poles = rng.random(len(pts)) < 0.55
        off = rng.uniform(4.5, 13.0, len(pts))
        centers = pts + side * off[:, None] * normal + tangent * rng.uniform(-1.5, 1.5, (len(pts), 1))
        n = poles.sum()
        cyl.append(np.column_stack([centers[poles], rng.uniform(0.2, 0.7, n), rng.uniform(3.0, 9.0, n),
                                    rng.uniform(0.2, 0.9, (n, 3)), rng.uniform(0.5, 2.0, n)]))
        big = rng.random(len(pts)) < 0.12
        off = rng.uniform(13.0, 26.0, len(pts))
        centers = pts + side * off[:, None] * normal
        n = big.sum()
        cyl.append(np.column_stack([centers[big], rng.uniform(2.0, 5.0, n), rng.uniform(6.0, 16.0, n),
                                    rng.uniform(0.3, 0.8, (n, 3)), rng.uniform(0.2, 0.6, n)]))
    cyl = np.concatenate(cyl)
    # keep the road clear: no cylinder within radius + 3 m of any path point
    dist, _ = cKDTree(path_xy).query(cyl[:, :2])
    cyl = cyl[dist > cyl[:, 2] + 3.0]
    return World(dirs, rng.uniform(0, 2 * np.pi, k), amp, cyl)


def _ground_colour(world: World, xy: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Texture colour (n, 3) at ground points (n, 2); waves finer than the pixel footprint (m) fade out.

    The (n, K) wave terms are float32: a 64×192 frame renders in 15.8 ms against 24.0 in float64, and the
    images differ by at most one grey level in 0.05 % of the pixels. The two-column product is written out
    (a matrix product with an inner dimension of 2 is slower than the broadcast)."""
    xy32, dirs = xy.astype(np.float32), (world.wave_dirs * (2 * np.pi)).astype(np.float32)
    phase = xy32[:, :1] * dirs[:, 0] + xy32[:, 1:] * dirs[:, 1] + world.wave_phase.astype(np.float32)
    freq = np.linalg.norm(world.wave_dirs, axis=1).astype(np.float32)
    atten = np.exp(-(2.0 * freq[None, :] * footprint.astype(np.float32)[:, None]) ** 2)
    v = (np.cos(phase) * (world.wave_amp.astype(np.float32) * atten)).sum(1, dtype=np.float32)
    v = np.tanh(4.0 * v).astype(np.float64)
    base = np.array([0.42, 0.40, 0.36])
    return base + v[:, None] * np.array([0.36, 0.34, 0.30])


def render(world: World, world_from_camera: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Image (H, W, 3) uint8 seen by a camera at ``world_from_camera`` (4×4, KITTI camera axes)."""
    h, w = size
    k = intrinsics(size)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d_cam = np.stack([(u.ravel() - k[0, 2]) / k[0, 0], (v.ravel() - k[1, 2]) / k[1, 1], np.ones(h * w)], 1)
    rot, origin = world_from_camera[:3, :3], world_from_camera[:3, 3]
    d = d_cam @ rot.T  # (n, 3), depth along the optical axis = ray parameter
    n = len(d)
    depth = np.full(n, np.inf)
    colour = np.zeros((n, 3))
    # ground plane
    down = d[:, 2] < -1e-6
    t_g = np.where(down, -origin[2] / np.where(down, d[:, 2], -1.0), np.inf)
    t_g[t_g <= 0] = np.inf
    hit = np.isfinite(t_g)
    if hit.any():
        xy = origin[:2] + t_g[hit, None] * d[hit, :2]
        colour[hit] = _ground_colour(world, xy, t_g[hit] / k[0, 0] / np.maximum(-d[hit, 2], 0.05))
        depth[hit] = t_g[hit]
    # cylinders near the camera
    if world._tree is not None:
        near = world._tree.query_ball_point(origin[:2], VIEW_DISTANCE)
        cyl = world.cylinders[near]
        # keep the cylinders inside the horizontal field of view (plus their angular radius and a margin)
        forward = rot[:2, 2] / (np.linalg.norm(rot[:2, 2]) + 1e-12)
        rel = cyl[:, :2] - origin[:2]
        dist = np.linalg.norm(rel, axis=1) + 1e-9
        cos_off = (rel @ forward) / dist
        half_fov = np.arctan(0.5 * w / k[0, 0]) + 0.1
        cyl = cyl[np.arccos(np.clip(cos_off, -1, 1)) < half_fov + np.arcsin(np.clip(cyl[:, 2] / dist, 0, 1))]
        if len(cyl):
            oc = origin[None, :2] - cyl[:, :2]                     # (M, 2)
            a = (d[:, :2] ** 2).sum(1)[:, None]                     # (n, 1)
            b = 2 * d[:, :2] @ oc.T                                 # (n, M)
            c = (oc ** 2).sum(1)[None, :] - cyl[:, 2] ** 2
            disc = b * b - 4 * a * c
            # the rest only where the ray meets the cylinder's circle (disc > 0: a few columns per cylinder)
            rows, cols = np.nonzero(disc > 0)
            t_hit = (-b[rows, cols] - np.sqrt(disc[rows, cols])) / (2 * a[rows, 0] + 1e-12)
            z = origin[2] + t_hit * d[rows, 2]
            ok = (t_hit > 0) & (z >= 0) & (z <= cyl[cols, 3])
            t = np.full(disc.shape, np.inf)
            t[rows[ok], cols[ok]] = t_hit[ok]
            j = t.argmin(1)
            tc = t[np.arange(n), j]
            front = tc < depth
            if front.any():
                jj, tt = j[front], tc[front]
                p = origin + tt[:, None] * d[front]
                normal = (p[:, :2] - cyl[jj, :2]) / cyl[jj, 2:3]
                shade = 0.55 + 0.45 * np.clip(normal @ np.array([0.6, 0.8]), -1, 1)
                ang = np.arctan2(normal[:, 1], normal[:, 0])
                stripes = 0.8 + 0.2 * np.sign(np.sin(ang * np.round(6 * cyl[jj, 2] + 2)))
                bands = 0.85 + 0.15 * np.sign(np.sin(p[:, 2] * cyl[jj, 7] * 2 * np.pi))
                colour[front] = cyl[jj, 4:7] * (shade * stripes * bands)[:, None]
                depth[front] = tt
    # sky and fog
    elevation = np.clip(d[:, 2] / np.linalg.norm(d, axis=1), 0, 1)[:, None]
    sky = SKY_HORIZON + (SKY_TOP - SKY_HORIZON) * np.sqrt(elevation)
    fog = np.where(np.isfinite(depth), np.exp(-depth / FOG_DISTANCE), 0.0)[:, None]
    out = colour * fog + sky * (1 - fog)
    return (np.clip(out, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(h, w, 3)
