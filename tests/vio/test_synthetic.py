"""The synthetic world: its IMU integrates back to its trajectory, its images move with the camera, the
reader loads its tree, and it is deterministic and cached."""

import numpy as np
import pytest

from examples.vio_mha.data.kitti import load_sequence
from examples.vio_mha.data.render import BODY_FROM_CAMERA, World, intrinsics, render
from examples.vio_mha.data.synthetic import SyntheticConfig, generate
from examples.vio_mha.data.trajectory import euler_zyx, integrate_imu, random_trajectory


def test_imu_integrates_back_to_the_trajectory():
    """Strapdown integration of the noise-free IMU against the spline trajectory.

    Bound: the trapezoid rule on a = R f + g has local error h³/12·|ȧ| per step, so over T seconds the
    velocity error is ≤ T·h²/12·J (J = max jerk) and the position error ≤ T²·h²/12·J. The attitude update
    with the mean rate is second order too: heading error ≤ T·h²/12·max|ω̈|, which tilts gravity into a
    position error ≤ g·T²/2 times that. The test allows twice the sum and checks the h² convergence.
    """
    traj = random_trajectory(25.0, np.random.default_rng(3))
    T = 20.0
    errors = []
    for h in (0.01, 0.005):
        t = np.arange(0.0, T + 1e-9, h)
        poses = traj.pose(t)
        pos = integrate_imu(traj.imu(t), h, poses[0, :3, 3], traj.velocity(t[:1])[0], poses[0, :3, :3])
        errors.append(np.abs(pos - poses[:, :3, 3]).max())
    fine = np.arange(0.0, T, 1e-3)
    jerk = np.abs(traj.position(fine, 3)).max()
    omega = traj.imu(fine)[:, 3:]
    omega_dd = np.abs(np.diff(omega, 2, axis=0)).max() / 1e-6
    h = 0.01
    bound = T ** 2 * h ** 2 / 12 * jerk + 9.81 * T ** 2 / 2 * (T * h ** 2 / 12 * omega_dd)
    assert errors[0] < 2 * bound, (errors, bound)
    assert 3.0 < errors[0] / errors[1] < 5.0  # second order


def test_specific_force_at_rest_is_gravity_up():
    traj = random_trajectory(5.0, np.random.default_rng(0))
    t = np.linspace(0, 5, 50)
    f = traj.imu(t)[:, :3]
    rot = euler_zyx(traj.angles(t))
    # R f + g = p̈ for every sample
    acc = np.einsum("nij,nj->ni", rot, f) + np.array([0, 0, -9.81])
    np.testing.assert_allclose(acc, traj.position(t, 2), atol=1e-9)


def _ground_world():
    dirs = np.array([[0.7, 0.3], [-0.2, 0.9], [0.35, -0.4]])
    return World(dirs, np.array([0.1, 1.0, 2.0]), np.array([0.6, 0.5, 0.4]), np.zeros((0, 8)))


def test_image_motion_matches_the_ground_plane_homography():
    """Moving the camera 0.5 m forward and turning it 2° warps the ground by the plane-induced
    homography H = K (R − t nᵀ / d) K⁻¹ (pixels of image 0 → image 1); the rendered second image must match
    the first one warped by it far better than the unwarped first one."""
    size = (96, 288)
    k = intrinsics(size)
    world = _ground_world()
    body0 = np.eye(4)
    body0[2, 3] = 0.93
    cam0 = body0 @ BODY_FROM_CAMERA
    yaw = np.radians(2.0)
    body1 = body0.copy()
    body1[:3, :3] = euler_zyx(np.array([0.0, 0.0, yaw]))
    body1[:3, 3] = [0.5, 0.0, 0.93]
    cam1 = body1 @ BODY_FROM_CAMERA
    im0 = render(world, cam0, size).astype(float)
    im1 = render(world, cam1, size).astype(float)
    # x1 = R10 x0 + t10; ground points satisfy nᵀx0 = −d (n: the up normal in camera 0, d: camera height)
    inv1_0 = np.linalg.inv(cam1) @ cam0
    r10, t10 = inv1_0[:3, :3], inv1_0[:3, 3]
    normal = cam0[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    d = cam0[2, 3]
    homography = k @ (r10 - np.outer(t10, normal) / d) @ np.linalg.inv(k)
    # sample the lower half of image 1 (ground, near) and look up where it came from in image 0
    v, u = np.mgrid[size[0] * 3 // 4:size[0] - 2, 10:size[1] - 10]
    p1 = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    p0 = np.linalg.inv(homography) @ p1
    p0 = p0[:2] / p0[2]
    inside = (p0[0] > 0) & (p0[0] < size[1] - 1) & (p0[1] > size[0] // 2 + 2) & (p0[1] < size[0] - 1)
    x, y = p0[0, inside], p0[1, inside]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    bil = (im0[y0, x0] * ((1 - fx) * (1 - fy))[:, None] + im0[y0, x0 + 1] * (fx * (1 - fy))[:, None]
           + im0[y0 + 1, x0] * ((1 - fx) * fy)[:, None] + im0[y0 + 1, x0 + 1] * (fx * fy)[:, None])
    target = im1[v.ravel()[inside], u.ravel()[inside]]
    warped_err = np.abs(bil - target).mean()
    static_err = np.abs(im0[v.ravel()[inside], u.ravel()[inside]] - target).mean()
    assert inside.mean() > 0.8
    assert warped_err < 0.15 * static_err, (warped_err, static_err)


def test_cylinder_appears_where_it_projects():
    size = (64, 192)
    k = intrinsics(size)
    cyl = np.array([[12.0, -1.5, 0.5, 6.0, 1.0, 0.0, 0.0, 1.0]])  # red pole 12 m ahead, 1.5 m to the right
    world = World(np.zeros((1, 2)), np.zeros(1), np.zeros(1), cyl)
    body = np.eye(4)
    body[2, 3] = 0.93
    cam = body @ BODY_FROM_CAMERA
    im = render(world, cam, size).astype(int)
    empty = render(World(np.zeros((1, 2)), np.zeros(1), np.zeros(1), np.zeros((0, 8))), cam, size).astype(int)
    cols = np.nonzero((np.abs(im - empty) > 3).any(-1).any(0))[0]
    centre = np.linalg.inv(cam) @ np.array([12.0, -1.5, 2.0, 1.0])
    u = k[0, 0] * centre[0] / centre[2] + k[0, 2]
    half = k[0, 0] * 0.5 / centre[2]
    assert abs(cols.mean() - u) < 1.0 and abs((cols.max() - cols.min() + 1) - 2 * half) < 2.0


@pytest.fixture(scope="module")
def tiny_tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    cfg = SyntheticConfig(frames={"04": 40, "07": 30}, image_size=(32, 96), seed=5)
    generate(root, cfg, progress=False, workers=2)
    return root, cfg


def test_reader_loads_the_synthetic_tree(tiny_tree):
    root, cfg = tiny_tree
    for name, frames in cfg.frames.items():
        oxts = load_sequence(root, name, imu="oxts")
        mat = load_sequence(root, name, imu="mat")
        assert oxts.frames == frames and oxts.imu.shape == ((frames - 1) * 10 + 1, 6)
        # the raw stream has cfg.oxts_dropouts gaps of 50 ms: flagged, and elsewhere the same as the .mat form
        assert 1 <= oxts.imu_gaps.sum() <= 2 * cfg.oxts_dropouts
        rows = np.repeat(~oxts.imu_gaps, 10)
        np.testing.assert_allclose(oxts.imu[:-1][rows], mat.imu[:-1][rows], atol=1e-6)
        assert not np.allclose(oxts.imu[:-1][~rows], mat.imu[:-1][~rows], atol=1e-6)
        # poses start at the identity and move ~forward (camera z) at driving speed
        assert np.allclose(oxts.poses[0], np.eye(4))
        step = np.linalg.norm(np.diff(oxts.poses[:, :3, 3], axis=0), axis=1)
        assert 0.25 < step.mean() < 1.4


def test_the_gyroscope_yaw_is_the_true_yaw_of_the_synthetic_world(tmp_path):
    """Geometry oracle for the noise model's gyroscope agreement: on the synthetic tree (noisy IMU, the camera
    looking forward) the gyroscope's yaw of every interval (:func:`gyroscope_yaw`: the camera's rotation about
    its y axis, down, is the body's −z rate times 0.1 s) matches the ground-truth relative yaw to within the
    IMU's noise and bias — RMS difference under 5 % of the RMS yaw — where the opposite sign misses by 200 %."""
    from examples.vio_mha.data.windows import sequence_tensors
    from examples.vio_mha.models.networks import gyroscope_yaw

    cfg = SyntheticConfig(frames={"03": 150}, image_size=(8, 24), seed=0)
    generate(tmp_path, cfg, progress=False, workers=1)
    for name in cfg.frames:
        seq = sequence_tensors(load_sequence(tmp_path, name, imu="mat"), cfg.image_size)
        yaw, psi = seq.targets[:, 4].double(), gyroscope_yaw(seq.imu).double()
        rms = yaw.pow(2).mean().sqrt()
        assert rms > 1e-3  # the drive turns
        assert (psi - yaw).pow(2).mean().sqrt() < 0.05 * rms
        assert (psi + yaw).pow(2).mean().sqrt() > 1.5 * rms


def test_generation_is_deterministic_and_cached(tiny_tree, tmp_path):
    root, cfg = tiny_tree
    other = tmp_path / "again"
    generate(other, cfg, progress=False, workers=1)
    for rel in ("poses/04.txt", "sequences/07/image_2/000012.png", "sequences/04/times.txt"):
        assert (root / rel).read_bytes() == (other / rel).read_bytes()
    np.testing.assert_array_equal(load_sequence(root, "04", imu="mat").imu, load_sequence(other, "04", imu="mat").imu)
    stamp = (other / "poses/04.txt").stat().st_mtime_ns
    generate(other, cfg, progress=False)
    assert (other / "poses/04.txt").stat().st_mtime_ns == stamp  # re-used, not rewritten


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_drives_are_half_straight_with_zero_yaw_rate_and_turns_no_tighter_than_15_m(seed):
    """The documented road: on straights the heading does not change at all (so the IMU's turn cue is gone),
    they take about half of a long drive, and the curvature |ψ̇| / v never exceeds 1 / 15 m."""
    traj = random_trajectory(300.0, np.random.default_rng(seed))
    t = np.arange(0.0, 299.0, 0.01)
    yaw_rate = traj.angles(t, 1)[:, 2]
    speed = np.linalg.norm(traj.velocity(t)[:, :2], axis=1)
    straight = np.abs(yaw_rate) < 1e-9
    assert 0.3 < straight.mean() < 0.7
    assert (np.abs(yaw_rate) / speed).max() <= 1 / 15 + 1e-3
    assert 3.0 - 1e-9 <= speed.min() and speed.max() <= 13.0 + 1e-6
