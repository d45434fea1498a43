"""A synthetic KITTI-format driving world, written in KITTI's on-disk layout so ``kitti.py`` reads it unchanged.

Per sequence: a smooth random drive (``trajectory.py``), the exact 100 Hz IMU with noise and drifting biases,
10 Hz camera images of a textured ground plane with poles and pillars (``render.py``), KITTI poses of the
camera, ``times.txt``, raw OXTS files of the drive named in ``KITTI_DRIVES`` and the ``imus/XX.mat`` form.
Deterministic for a seed; a finished tree carries ``synthetic.json`` and is re-used when it matches.

Like real KITTI, the camera times jitter (``camera_jitter``), the raw drive exists twice — ``_sync`` with the
image timestamps the devkit's frame ranges index, ``_extract`` with the 100 Hz OXTS and image rows that
start ``extract_offset`` frames earlier (frames the synced drive dropped) — and the OXTS stream has
``oxts_dropouts`` gaps of 50 ms, so the demo runs the reader's alignment and gap handling.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.io import savemat
from tqdm.auto import tqdm

from ..kitti_metrics import write_poses
from .kitti import KITTI_DRIVES, synchronise_imu
from .render import BODY_FROM_CAMERA, random_world, render
from .trajectory import IMU_RATE, IMUNoise, random_trajectory

FORMAT_VERSION = 3
CAMERA_RATE = 10.0
# frames per sequence (KITTI's lengths divided by about 5, at least 300 so every test sequence has 100 m segments)
DEFAULT_FRAMES = {"00": 900, "01": 300, "02": 900, "03": 300, "04": 271, "05": 600, "06": 400, "07": 400,
                  "08": 800, "09": 500, "10": 500}
QUICK_FRAMES = {"00": 160, "01": 120, "02": 160, "04": 140, "05": 120, "06": 140, "07": 140, "08": 120,
                "09": 120, "10": 140}
TRAIN_SEQUENCES = ("00", "01", "02", "05", "08", "09")
TEST_SEQUENCES = ("04", "06", "07", "10")


@dataclass
class SyntheticConfig:
    """What to generate. ``frames``: {sequence: frame count}; ``image_size``: (H, W) of the written PNGs."""

    frames: dict[str, int] = field(default_factory=lambda: dict(DEFAULT_FRAMES))
    image_size: tuple[int, int] = (64, 192)
    seed: int = 0
    noise: IMUNoise = field(default_factory=IMUNoise)
    camera_jitter: float = 0.002   # s, uniform, on every frame time but the first
    extract_offset: int = 3        # extra image rows at the start of the extract drive
    oxts_dropouts: int = 2         # 50 ms OXTS gaps per sequence

    def as_json(self) -> dict:
        """The configuration as JSON-ready values, with the format version."""
        d = asdict(self)
        d["image_size"] = list(self.image_size)
        d["version"] = FORMAT_VERSION
        return d


def _timestamp(base: np.datetime64, seconds: np.ndarray) -> list[str]:
    stamps = base + (np.round(seconds * 1e9)).astype("timedelta64[ns]")
    return [str(s).replace("T", " ") for s in stamps]


def _oxts_lines(pose: np.ndarray, vel_w: np.ndarray, imu: np.ndarray, angles: np.ndarray) -> list[str]:
    """30-field OXTS lines (lat, lon, alt, roll, pitch, yaw, vn, ve, vf, vl, vu, ax, ay, az, af, al, au,
    wx, wy, wz, wf, wl, wu, pos_acc, vel_acc, navstat, numsats, posmode, velmode, orimode)."""
    lat0, lon0, r_earth = 49.0, 8.4, 6378137.0
    lat = lat0 + np.degrees(pose[:, 1, 3] / r_earth)
    lon = lon0 + np.degrees(pose[:, 0, 3] / (r_earth * np.cos(np.radians(lat0))))
    vel_b = np.einsum("nji,nj->ni", pose[:, :3, :3], vel_w)
    lines = []
    for i in range(len(pose)):
        fields = [lat[i], lon[i], pose[i, 2, 3], *angles[i], vel_w[i, 1], vel_w[i, 0], *vel_b[i],
                  *imu[i, :3], *imu[i, :3], *imu[i, 3:], *imu[i, 3:], 0.05, 0.02, 4, 10, 5, 5, 6]
        lines.append(" ".join(f"{x:.10g}" for x in fields))
    return lines


def write_sequence(root: Path, name: str, frames: int, config: SyntheticConfig, rng: np.random.Generator,
                   bar: tqdm | None = None) -> None:
    """Generate and write one sequence (images, poses, times, raw OXTS and imus/XX.mat) under ``root``."""
    duration = (frames - 1) / CAMERA_RATE
    traj = random_trajectory(duration + 0.5, rng)
    t_imu = np.arange(0, round(duration * IMU_RATE) + 6) / IMU_RATE  # 50 ms past the last frame
    t_cam = np.arange(frames) / CAMERA_RATE
    t_cam[1:] += rng.uniform(-config.camera_jitter, config.camera_jitter, frames - 1)
    body = traj.pose(t_cam)
    cam = body @ BODY_FROM_CAMERA
    world = random_world(traj.position(np.arange(0, traj.duration, 0.1))[:, :2], rng)
    seq_dir = root / "sequences" / name
    (seq_dir / "image_2").mkdir(parents=True, exist_ok=True)
    for i in range(frames):
        Image.fromarray(render(world, cam[i], config.image_size)).save(seq_dir / "image_2" / f"{i:06d}.png")
        if bar is not None:
            bar.update(1)
    np.savetxt(seq_dir / "times.txt", t_cam, fmt="%.9f")
    write_poses(root / "poses" / f"{name}.txt", np.linalg.inv(cam[0]) @ cam)
    imu = config.noise.apply(traj.imu(t_imu), rng)
    (root / "imus").mkdir(exist_ok=True)
    # the pre-synchronised form: the complete 100 Hz stream interpolated at 10 samples per frame interval
    savemat(root / "imus" / f"{name}.mat", {"imu_data_interp": synchronise_imu(t_imu, imu, t_cam)[0]})
    if name not in KITTI_DRIVES:  # like KITTI's 03: no raw drive
        return
    date, drive, first, _ = KITTI_DRIVES[name]
    drive_dir = root / "raw" / date / f"{date}_drive_{drive}_extract"
    sync_dir = root / "raw" / date / f"{date}_drive_{drive}_sync"
    (drive_dir / "oxts" / "data").mkdir(parents=True, exist_ok=True)
    (drive_dir / "image_02").mkdir(parents=True, exist_ok=True)
    (sync_dir / "image_02").mkdir(parents=True, exist_ok=True)
    base = np.datetime64(f"{date.replace('_', '-')}T12:00:00", "ns")
    # raw image rows before the odometry range exist in KITTI; their times precede the OXTS recording
    synced = np.concatenate([np.arange(-first, 0) / CAMERA_RATE, t_cam])
    extract = np.concatenate([(np.arange(-config.extract_offset, 0) - first) / CAMERA_RATE, synced])
    (sync_dir / "image_02" / "timestamps.txt").write_text("\n".join(_timestamp(base, synced)) + "\n")
    (drive_dir / "image_02" / "timestamps.txt").write_text("\n".join(_timestamp(base, extract)) + "\n")
    keep = np.ones(len(t_imu), dtype=bool)
    for start in rng.integers(20, max(21, len(t_imu) - 20), config.oxts_dropouts):
        keep[start:start + 5] = False  # 5 samples lost: a 60 ms step between the samples around them
    t_out = t_imu[keep]
    (drive_dir / "oxts" / "timestamps.txt").write_text("\n".join(_timestamp(base, t_out)) + "\n")
    pose_imu = traj.pose(t_out)
    lines = _oxts_lines(pose_imu, traj.velocity(t_out), imu[keep], traj.angles(t_out))
    for i, line in enumerate(lines):
        (drive_dir / "oxts" / "data" / f"{i:010d}.txt").write_text(line + "\n")


def _write_one(root: Path, name: str, config: SyntheticConfig, bar: tqdm | None = None) -> None:
    write_sequence(root, name, config.frames[name], config, np.random.default_rng([config.seed, int(name)]), bar)


def generate(root: str | Path, config: SyntheticConfig | None = None, progress: bool = True,
             force: bool = False, workers: int | None = None) -> Path:
    """Write the synthetic world to ``root`` (re-used when ``root/synthetic.json`` matches ``config``).

    Sequences render in ``workers`` processes (default: the CPU count, at most 4); the result does not
    depend on it (every sequence has its own seed).
    """
    workers = min(4, os.cpu_count() or 1) if workers is None else workers
    root = Path(root)
    config = config or SyntheticConfig()
    stamp = root / "synthetic.json"
    if not force and stamp.is_file() and json.loads(stamp.read_text()) == config.as_json():
        return root
    if root.exists():
        for sub in ("sequences", "poses", "imus", "raw"):
            shutil.rmtree(root / sub, ignore_errors=True)
        stamp.unlink(missing_ok=True)
    root.mkdir(parents=True, exist_ok=True)
    total = sum(config.frames.values())
    names = sorted(config.frames, key=lambda n: -config.frames[n])  # longest first balances the workers
    with tqdm(total=total, desc="rendering synthetic world", unit="frame", disable=not progress) as bar:
        if workers <= 1:
            for name in names:
                _write_one(root, name, config, bar)
        else:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
                futures = {pool.submit(_write_one, root, name, config): name for name in names}
                for fut in as_completed(futures):
                    fut.result()
                    bar.update(config.frames[futures[fut]])
    stamp.write_text(json.dumps(config.as_json(), indent=1))
    return root
