"""The KITTI odometry devkit's metric (``evaluate_odometry.cpp``) and the KITTI pose file format.

For every first frame ``f`` (every 10th frame) and segment length ``L ∈ {100, …, 800} m``, the last frame
``l`` is the first whose cumulative ground-truth path length exceeds ``dist[f] + L``. The error pose is
``E = inv(inv(P_f)·P_l) · inv(G_f)·G_l`` (``P`` estimated, ``G`` ground truth); the segment's errors are
``angle(E)/L`` and ``‖t(E)‖/L``. ``t_rel`` (%) and ``r_rel`` (°/100 m) are plain means over all segments
(pooled over sequences by concatenating their segments, as the devkit does).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)
STEP_SIZE = 10


def read_poses(path: str | Path) -> np.ndarray:
    """Read a KITTI pose file (12 numbers per line, row-major 3×4) → (n, 4, 4) float64.

    Raises ``ValueError`` naming the file and line of the first malformed row.
    """
    path = Path(path)
    rows = []
    with open(path) as fh:
        for lineno, line in enumerate(fh, 1):
            if not line.strip():
                continue
            parts = line.split()
            if len(parts) != 12:
                raise ValueError(f"{path}:{lineno}: a KITTI pose line has 12 numbers, found {len(parts)}")
            try:
                rows.append([float(p) for p in parts])
            except ValueError as err:
                raise ValueError(f"{path}:{lineno}: not a number ({err})") from None
    if not rows:
        raise ValueError(f"{path}: no poses")
    poses = np.zeros((len(rows), 4, 4))
    poses[:, :3, :] = np.asarray(rows).reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    return poses


def write_poses(path: str | Path, poses: np.ndarray) -> None:
    """Write (n, 4, 4) or (n, 3, 4) poses as a KITTI pose file."""
    poses = np.asarray(poses, dtype=np.float64)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, poses[:, :3, :].reshape(len(poses), 12), fmt="%.9e")


def trajectory_distances(poses: np.ndarray) -> np.ndarray:
    """Cumulative path length (n,) of the positions of (n, 4, 4) poses, starting at 0."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def _inv(t: np.ndarray) -> np.ndarray:
    out = np.zeros_like(t)
    rt = np.swapaxes(t[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, t[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


@dataclass
class SegmentErrors:
    """Per-segment errors of one or more sequences: arrays of shape (segments,)."""

    first_frame: np.ndarray
    length: np.ndarray      # m
    t_err: np.ndarray       # translation error / length (m/m)
    r_err: np.ndarray       # rotation error / length (rad/m)
    sequence: list[str] = field(default_factory=list)

    @property
    def count(self) -> int:
        """The number of segments."""
        return len(self.length)

    @property
    def t_rel(self) -> float:
        """Mean translation error in %; NaN when there is no segment."""
        return float(self.t_err.mean() * 100) if self.count else math.nan

    @property
    def r_rel(self) -> float:
        """Mean rotation error in °/100 m; NaN when there is no segment."""
        return float(np.degrees(self.r_err.mean()) * 100) if self.count else math.nan

    def by_length(self) -> dict[int, tuple[int, float, float]]:
        """``{L: (segments, t_rel %, r_rel °/100 m)}`` for every length that has segments."""
        out = {}
        for length in LENGTHS:
            m = self.length == length
            if m.any():
                out[length] = (int(m.sum()), float(self.t_err[m].mean() * 100),
                               float(np.degrees(self.r_err[m].mean()) * 100))
        return out

    @staticmethod
    def concat(parts: list["SegmentErrors"]) -> "SegmentErrors":
        """Pool segments of several sequences (the devkit's overall average)."""
        if not parts:
            return SegmentErrors(*(np.zeros(0) for _ in range(4)))
        return SegmentErrors(*(np.concatenate([getattr(p, k) for p in parts])
                               for k in ("first_frame", "length", "t_err", "r_err")),
                             sequence=[s for p in parts for s in p.sequence])


def segment_errors(gt: np.ndarray, est: np.ndarray, lengths=LENGTHS, step: int = STEP_SIZE,
                   name: str = "") -> SegmentErrors:
    """The devkit's ``calcSequenceErrors``. ``gt``, ``est``: (n, 4, 4) poses of the same frames."""
    gt, est = np.asarray(gt, dtype=np.float64), np.asarray(est, dtype=np.float64)
    if gt.shape != est.shape or gt.ndim != 3 or gt.shape[1:] != (4, 4):
        raise ValueError(f"gt and est must both be (n, 4, 4) with the same n, got {gt.shape} and {est.shape}")
    dist = trajectory_distances(gt)
    firsts, lens, lasts = [], [], []
    for first in range(0, len(gt), step):
        for length in lengths:
            # the first frame whose distance exceeds dist[first] + length (devkit: strictly greater)
            last = int(np.searchsorted(dist, dist[first] + length, side="right"))
            if last >= len(gt):
                continue
            firsts.append(first)
            lens.append(length)
            lasts.append(last)
    f, l_ = np.asarray(firsts, dtype=int), np.asarray(lasts, dtype=int)
    length = np.asarray(lens, dtype=np.float64)
    if len(f) == 0:
        return SegmentErrors(f, length, np.zeros(0), np.zeros(0), [])
    delta_gt = _inv(gt[f]) @ gt[l_]
    delta_est = _inv(est[f]) @ est[l_]
    err = _inv(delta_est) @ delta_gt
    cos = np.clip(0.5 * (np.trace(err[:, :3, :3], axis1=1, axis2=2) - 1.0), -1.0, 1.0)
    r_err = np.arccos(cos) / length
    t_err = np.linalg.norm(err[:, :3, 3], axis=1) / length
    return SegmentErrors(f, length, t_err, r_err, [name] * len(f))


def ate_rmse(gt: np.ndarray, est: np.ndarray) -> float:
    """Absolute trajectory error: RMSE of position differences, no alignment (both start at the same pose)."""
    d = np.asarray(gt)[:, :3, 3] - np.asarray(est)[:, :3, 3]
    return float(np.sqrt((d ** 2).sum(1).mean()))


@dataclass
class SequenceResult:
    """KITTI metrics of one sequence (or of several pooled)."""

    name: str
    t_rel: float
    r_rel: float
    ate: float
    segments: SegmentErrors

    def as_dict(self) -> dict:
        """The result as JSON-ready values: t_rel, r_rel, ATE, the segment count and the errors per segment
        length."""
        return {"sequence": self.name, "t_rel": self.t_rel, "r_rel": self.r_rel, "ate_rmse": self.ate,
                "segments": self.segments.count,
                "by_length": {str(k): {"segments": n, "t_rel": t, "r_rel": r}
                              for k, (n, t, r) in self.segments.by_length().items()}}


def evaluate_sequence(gt: np.ndarray, est: np.ndarray, name: str = "") -> SequenceResult:
    """t_rel (%), r_rel (°/100 m) and ATE-RMSE (m) of one estimated trajectory against its ground truth."""
    seg = segment_errors(gt, est, name=name)
    return SequenceResult(name, seg.t_rel, seg.r_rel, ate_rmse(gt, est), seg)


def evaluate_sequences(pairs: dict[str, tuple[np.ndarray, np.ndarray]]) -> tuple[list[SequenceResult], SequenceResult]:
    """Per-sequence results and the pooled one (``name="all"``; its ATE is the mean of the sequences')."""
    results = [evaluate_sequence(g, e, name) for name, (g, e) in pairs.items()]
    pooled = SegmentErrors.concat([r.segments for r in results])
    ate = float(np.mean([r.ate for r in results])) if results else math.nan
    return results, SequenceResult("all", pooled.t_rel, pooled.r_rel, ate, pooled)


def json_safe(obj):
    """A copy for JSON: NaN / inf (an undefined t_rel, r_rel) become null, tuples become lists."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def format_result(result: SequenceResult) -> str:
    """The text form of ``kitti-eval``: totals and the per-length breakdown."""
    seg = result.segments
    if seg.count == 0:
        return (f"{result.name or 'sequence'}: no segment of 100 m or more (the ground-truth path is "
                f"shorter than 100 m); t_rel and r_rel are undefined. ATE-RMSE {result.ate:.3f} m")
    lines = [f"{result.name or 'sequence'}: t_rel {result.t_rel:.3f} %  r_rel {result.r_rel:.3f} deg/100m  "
             f"ATE-RMSE {result.ate:.3f} m  ({seg.count} segments)",
             f"{'length (m)':>10} {'segments':>9} {'t_rel (%)':>10} {'r_rel (deg/100m)':>17}"]
    for length, (n, t, r) in seg.by_length().items():
        lines.append(f"{length:>10} {n:>9} {t:>10.3f} {r:>17.3f}")
    return "\n".join(lines)
