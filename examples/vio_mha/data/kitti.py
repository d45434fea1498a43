"""Reader for KITTI odometry trees, with IMU from raw KITTI OXTS files or the pre-synchronised ``.mat`` form.

Layout read (``root`` is the odometry tree; raw drives default to ``root/raw``)::

    root/sequences/XX/image_2/NNNNNN.png      10 Hz camera images
    root/sequences/XX/times.txt               one time (s) per image
    root/poses/XX.txt                         KITTI pose per image (12 numbers, row-major 3×4)
    root/imus/XX.mat                          optional: key imu_data_interp, ((frames−1)·10+1) × 6
    raw/DATE/DATE_drive_DDDD_extract/oxts/data/NNNNNNNNNN.txt       30 fields, ~100 Hz
    raw/DATE/DATE_drive_DDDD_extract/oxts/timestamps.txt
    raw/DATE/DATE_drive_DDDD_sync/image_02/timestamps.txt           synced image times (required for OXTS)

The odometry devkit's frame ranges (``KITTI_DRIVES``) index the *synced* raw frames, so odometry frame k
is row ``first + k`` of the synced drive's ``image_02/timestamps.txt``; the extract drive's image rows can
include frames the synced one dropped (sequence 04's drive starts three frames earlier there), so they
are never used. The mapped frame times are cross-checked against ``times.txt``: their differences must
agree within ``MAX_TIME_MISMATCH``, else the reader refuses, naming the file and the frame offset that
would fit.

The IMU of a sequence is one array of ``(frames − 1)·S + 1`` rows (S = 10 samples per frame interval,
channels ax, ay, az [m/s²], wx, wy, wz [rad/s] in the body frame); interval ``k`` is rows
``k·S … k·S + S − 1``. Synthetic trees (``synthetic.py``) have the same layout.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..kitti_metrics import read_poses

# The odometry devkit's mapping from odometry sequence to raw drive and frame range (inclusive).
KITTI_DRIVES: dict[str, tuple[str, str, int, int]] = {
    "00": ("2011_10_03", "0027", 0, 4540),
    "01": ("2011_10_03", "0042", 0, 1100),
    "02": ("2011_10_03", "0034", 0, 4660),
    "04": ("2011_09_30", "0016", 0, 270),
    "05": ("2011_09_30", "0018", 0, 2760),
    "06": ("2011_09_30", "0020", 0, 1100),
    "07": ("2011_09_30", "0027", 0, 1100),
    "08": ("2011_09_30", "0028", 1100, 5170),
    "09": ("2011_09_30", "0033", 0, 1590),
    "10": ("2011_09_30", "0034", 0, 1200),
}
OXTS_FIELDS = 30
ACCEL_FIELDS = slice(11, 14)  # ax, ay, az
GYRO_FIELDS = slice(17, 20)   # wx, wy, wz
SAMPLES_PER_FRAME = 10
# an IMU interval is flagged when two consecutive OXTS samples are further apart than this (s)
MAX_OXTS_GAP = 0.025
# the synced image times and times.txt (written from them, to the µs) must agree in their frame-to-frame
# differences within this (s); a whole-frame offset shows wherever the camera times jitter by more
MAX_TIME_MISMATCH = 0.001


def drive_dir(raw_root: str | Path, sequence: str, kind: str = "extract") -> Path:
    """Raw drive folder of an odometry sequence, e.g. ``raw/2011_10_03/2011_10_03_drive_0027_extract``
    (``kind="sync"``: the synced drive)."""
    if sequence not in KITTI_DRIVES:
        raise ValueError(f"sequence {sequence!r} has no public raw drive (KITTI's 03 has none); "
                         f"use --imu mat or one of {sorted(KITTI_DRIVES)}")
    date, drive, _, _ = KITTI_DRIVES[sequence]
    return Path(raw_root) / date / f"{date}_drive_{drive}_{kind}"


def read_times(path: str | Path) -> np.ndarray:
    """One float per line (s); must increase strictly. Raises naming the file and line."""
    path = Path(path)
    values = []
    with open(path) as fh:
        for lineno, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                values.append(float(line))
            except ValueError:
                raise ValueError(f"{path}:{lineno}: not a time in seconds: {line.strip()!r}") from None
            _check_increasing(values, path, lineno)
    return np.asarray(values)


def read_timestamps(path: str | Path, drop_non_increasing: bool = False) -> tuple[np.ndarray, int]:
    """KITTI raw timestamps (``2011-10-03 12:55:34.123456789``) → (seconds since the first (n,), first in ns).

    Non-increasing times raise, naming the line; with ``drop_non_increasing`` they become NaN instead (the
    caller drops those samples).
    """
    path = Path(path)
    stamps = []
    with open(path) as fh:
        for lineno, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                stamps.append(np.datetime64(line.strip().replace(" ", "T"), "ns"))
            except ValueError:
                raise ValueError(f"{path}:{lineno}: not a timestamp: {line.strip()!r}") from None
    if not stamps:
        raise ValueError(f"{path}: no timestamps")
    ns = np.asarray(stamps, dtype="datetime64[ns]").astype(np.int64)
    seconds = (ns - ns[0]) * 1e-9
    if drop_non_increasing:
        running = np.maximum.accumulate(seconds)
        keep = np.concatenate([[True], seconds[1:] > running[:-1]])
        return np.where(keep, seconds, np.nan), ns[0]
    bad = np.nonzero(np.diff(seconds) <= 0)[0]
    if len(bad):
        raise ValueError(f"{path}:{bad[0] + 2}: timestamps must increase strictly")
    return seconds, ns[0]


def _check_increasing(values: list[float], path: Path, lineno: int) -> None:
    if len(values) > 1 and values[-1] <= values[-2]:
        raise ValueError(f"{path}:{lineno}: times must increase strictly ({values[-2]} then {values[-1]})")


def read_oxts(drive: str | Path) -> tuple[np.ndarray, int, np.ndarray]:
    """All OXTS samples of a raw drive → (times (n,) s since the first, first time (ns), imu (n, 6)).

    A sample whose time does not increase on every earlier one is dropped, with a warning that counts them.
    """
    drive = Path(drive)
    times, t0 = read_timestamps(drive / "oxts" / "timestamps.txt", drop_non_increasing=True)
    files = sorted((drive / "oxts" / "data").glob("*.txt"))
    if len(files) != len(times):
        raise ValueError(f"{drive / 'oxts'}: {len(files)} data files but {len(times)} timestamps")
    imu = np.empty((len(files), 6))
    for i, f in enumerate(files):
        parts = f.read_text().split()
        if len(parts) != OXTS_FIELDS:
            raise ValueError(f"{f}:1: an OXTS line has {OXTS_FIELDS} fields, found {len(parts)}")
        values = np.asarray(parts, dtype=np.float64)
        imu[i, :3] = values[ACCEL_FIELDS]
        imu[i, 3:] = values[GYRO_FIELDS]
    keep = ~np.isnan(times)
    if not keep.all():
        warnings.warn(f"{drive / 'oxts' / 'timestamps.txt'}: dropped {int((~keep).sum())} OXTS samples whose time "
                      "does not increase", stacklevel=2)
    return times[keep], t0, imu[keep]


def frame_offset(times: np.ndarray, candidates: np.ndarray, first: int, max_shift: int = 10) -> tuple[int, float]:
    """The row r (|r − first| ≤ ``max_shift``) from which the differences of ``candidates`` best match those
    of ``times``, and the largest difference mismatch (s) there."""
    best = (first, np.inf)
    d = np.diff(times)
    for r in range(max(0, first - max_shift), first + max_shift + 1):
        if r + len(times) > len(candidates):
            break
        err = float(np.abs(np.diff(candidates[r:r + len(times)]) - d).max())
        if err < best[1]:
            best = (r, err)
    return best


def synced_frame_times(raw_root: str | Path, name: str, times: np.ndarray, times_file: Path) -> tuple[np.ndarray, int]:
    """Times (s, on the synced drive's clock) and that clock's origin (ns) of the odometry frames of sequence
    ``name``: rows ``first …`` of the synced drive's ``image_02/timestamps.txt``, checked against ``times``
    (``times_file``). Raises, naming the files and the frame offset, when they disagree."""
    first = KITTI_DRIVES[name][2]
    stamp_file = drive_dir(raw_root, name, "sync") / "image_02" / "timestamps.txt"
    if not stamp_file.is_file():
        raise ValueError(f"{stamp_file}: missing; the devkit's frame range {first}–{KITTI_DRIVES[name][3]} of "
                         f"sequence {name} indexes the synced raw drive, whose image timestamps place the frames "
                         "in time (the extract drive's rows can be offset by dropped frames), or use --imu mat")
    stamps, t0 = read_timestamps(stamp_file)
    if len(stamps) < first + len(times):
        raise ValueError(f"{stamp_file}: {len(stamps)} timestamps, sequence {name} needs rows {first}–"
                         f"{first + len(times) - 1}")
    mapped = stamps[first:first + len(times)]
    mismatch = float(np.abs(np.diff(mapped) - np.diff(times)).max()) if len(times) > 1 else 0.0
    if mismatch > MAX_TIME_MISMATCH:
        k, err = frame_offset(times, stamps, first)
        hint = (f"; rows {k}… fit within {err * 1e3:.1f} ms, an offset of {k - first:+d} frames"
                if err <= MAX_TIME_MISMATCH else "")
        raise ValueError(f"{stamp_file}: rows {first}–{first + len(times) - 1} disagree with {times_file} by up to "
                         f"{mismatch * 1e3:.1f} ms between frames (allowed {MAX_TIME_MISMATCH * 1e3:g} ms){hint}")
    return mapped, t0


def synchronise_imu(imu_times: np.ndarray, imu: np.ndarray, frame_times: np.ndarray,
                    samples: int = SAMPLES_PER_FRAME, max_gap: float = MAX_OXTS_GAP) -> tuple[np.ndarray, np.ndarray]:
    """Resample IMU to exactly ``samples`` per frame interval by linear interpolation.

    ``imu_times`` (n,), ``imu`` (n, 6), ``frame_times`` (F,) on the same clock → (((F−1)·S+1, 6) IMU at
    ``t_k + j·(t_{k+1} − t_k)/S``, (F−1,) bool: True where the interval had an OXTS gap > ``max_gap`` s or
    was not covered by the OXTS samples).
    """
    frame_times = np.asarray(frame_times, dtype=np.float64)
    frac = np.arange(samples) / samples
    query = (frame_times[:-1, None] + np.diff(frame_times)[:, None] * frac).ravel()
    query = np.concatenate([query, frame_times[-1:]])
    out = np.stack([np.interp(query, imu_times, imu[:, c]) for c in range(6)], axis=1)
    gaps = np.zeros(len(frame_times) - 1, dtype=bool)
    big = np.nonzero(np.diff(imu_times) > max_gap)[0]
    for i in big:  # OXTS interval (t_i, t_{i+1}) overlaps frame intervals
        lo, hi = imu_times[i], imu_times[i + 1]
        gaps |= (frame_times[:-1] < hi) & (frame_times[1:] > lo)
    gaps |= (frame_times[:-1] < imu_times[0] - 1e-6) | (frame_times[1:] > imu_times[-1] + 1e-6)
    return out, gaps


def read_imu_mat(path: str | Path, frames: int, samples: int = SAMPLES_PER_FRAME) -> np.ndarray:
    """The pre-synchronised ``imus/XX.mat`` (key ``imu_data_interp``) → ((frames−1)·S+1, 6)."""
    from scipy.io import loadmat

    data = loadmat(str(path))
    if "imu_data_interp" not in data:
        keys = sorted(k for k in data if not k.startswith("__"))
        raise ValueError(f"{path}: no key 'imu_data_interp' (found {keys})")
    imu = np.asarray(data["imu_data_interp"], dtype=np.float64)
    want = ((frames - 1) * samples + 1, 6)
    if imu.shape != want:
        raise ValueError(f"{path}: imu_data_interp has shape {imu.shape}, expected {want} for {frames} frames")
    return imu


@dataclass
class Sequence:
    """One odometry sequence held in memory (images are loaded on demand by ``images``)."""

    name: str
    image_paths: list[Path]
    times: np.ndarray                 # (F,)
    poses: np.ndarray                 # (F, 4, 4) camera poses in the first camera frame
    imu: np.ndarray                   # ((F−1)·S+1, 6)
    imu_gaps: np.ndarray = field(default=None)  # (F−1,) bool

    @property
    def frames(self) -> int:
        """The number of images."""
        return len(self.image_paths)

    def __post_init__(self):
        if self.imu_gaps is None:
            self.imu_gaps = np.zeros(self.frames - 1, dtype=bool)


def load_image(path: str | Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """An image file → (3, H, W) uint8, resized (bilinear) to ``size = (H, W)`` when given."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            im = im.convert("RGB")
            if size is not None and im.size != (size[1], size[0]):
                im = im.resize((size[1], size[0]), Image.BILINEAR)
            arr = np.asarray(im)
    except (FileNotFoundError, OSError) as err:
        raise ValueError(f"{path}: cannot read image ({err})") from None
    return np.ascontiguousarray(arr.transpose(2, 0, 1))


def load_sequence(root: str | Path, name: str, imu: str = "oxts", raw_root: str | Path | None = None,
                  samples: int = SAMPLES_PER_FRAME) -> Sequence:
    """Read sequence ``name`` of the odometry tree at ``root``.

    ``imu="oxts"`` reads the raw drive's OXTS (``raw_root``, default ``root/raw``) and interpolates it at the
    frame times of :func:`synced_frame_times`; ``imu="mat"`` reads ``root/imus/XX.mat``.
    """
    root = Path(root)
    seq_dir = root / "sequences" / name
    if not seq_dir.is_dir():
        raise ValueError(f"{seq_dir}: no such sequence folder")
    times = read_times(seq_dir / "times.txt")
    poses = read_poses(root / "poses" / f"{name}.txt")
    image_dir = seq_dir / "image_2"
    paths = [image_dir / f"{i:06d}.png" for i in range(len(times))]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise ValueError(f"{missing[0]}: missing image ({len(missing)} of {len(paths)} missing)")
    if len(poses) != len(times):
        raise ValueError(f"{root / 'poses' / f'{name}.txt'}: {len(poses)} poses but {len(times)} times in "
                         f"{seq_dir / 'times.txt'}")
    if imu == "mat":
        data = read_imu_mat(root / "imus" / f"{name}.mat", len(times), samples)
        return Sequence(name, paths, times, poses, data)
    if imu != "oxts":
        raise ValueError(f"imu must be 'oxts' or 'mat', got {imu!r}")
    raw_root = raw_root or root / "raw"
    imu_times, imu_t0, values = read_oxts(drive_dir(raw_root, name))
    first, last = KITTI_DRIVES[name][2:]
    if len(times) > last - first + 1:
        raise ValueError(f"sequence {name} has {len(times)} frames, its raw drive range {first}–{last} fewer")
    mapped, img_t0 = synced_frame_times(raw_root, name, times, seq_dir / "times.txt")
    frame_times = mapped + (img_t0 - imu_t0) * 1e-9
    data, gaps = synchronise_imu(imu_times, values, frame_times, samples)
    return Sequence(name, paths, times, poses, data, gaps)
