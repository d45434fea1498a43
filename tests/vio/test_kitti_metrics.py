"""The devkit metric on hand-built trajectories with known errors, file format and the CLI."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from examples.vio_mha.geometry import integrate
from examples.vio_mha.kitti_metrics import evaluate_sequence, read_poses, segment_errors, write_poses


def straight(n, step=1.0):
    rel = torch.zeros(n - 1, 6, dtype=torch.float64)
    rel[:, 2] = step
    return integrate(rel).numpy()


def test_scale_drift_gives_its_percentage():
    gt = straight(1001)
    est = gt.copy()
    est[:, :3, 3] *= 1.03  # 3 % too long everywhere
    res = evaluate_sequence(gt, est)
    # a segment of length L ends L + 1 m after its first frame (the first frame strictly beyond L)
    seg = res.segments
    assert res.t_rel == pytest.approx(100 * np.mean(0.03 * (seg.length + 1) / seg.length), rel=1e-9)
    assert 3.0 < res.t_rel < 3.03
    assert res.r_rel == pytest.approx(0.0, abs=1e-6)
    assert set(res.segments.by_length()) == {100, 200, 300, 400, 500, 600, 700, 800}


def test_constant_yaw_drift_gives_its_rate():
    # the estimate turns 0.001 rad per metre on a straight road: rotation error angle = 0.001·L exactly
    n = 1001
    gt = straight(n)
    rel = torch.zeros(n - 1, 6, dtype=torch.float64)
    rel[:, 2] = 1.0
    rel[:, 4] = 0.001
    est = integrate(rel).numpy()
    seg = segment_errors(gt, est)
    # the devkit's last frame is the first with distance > first + L: L + 1 steps of 1 m
    expected_r = 0.001 * (seg.length + 1) / seg.length
    np.testing.assert_allclose(seg.r_err, expected_r, rtol=1e-9)
    # translation error of an arc of L+1 steps vs a straight line, computed independently in 2-D
    for k in np.unique(seg.length):
        m = int(k) + 1
        ang = 0.001 * np.arange(m)
        end = np.array([np.sum(np.sin(ang)), np.sum(np.cos(ang))])  # x, z of the estimate after m steps
        chord = np.array([0.0, m])
        # error pose = inv(est_delta) · gt_delta; its translation norm equals |R_estᵀ (gt_t − est_t)| = |gt_t − est_t|
        err = np.linalg.norm(chord - end) / k
        np.testing.assert_allclose(seg.t_err[seg.length == k], err, rtol=1e-9)


def test_first_frames_every_ten_and_segment_count():
    gt = straight(351)  # 350 m: lengths 100, 200, 300 fit
    seg = segment_errors(gt, gt.copy())
    assert set(np.unique(seg.first_frame) % 10) == {0}
    # frame f has a 100 m segment when f + 101 ≤ 350
    assert (seg.length == 100).sum() == len(range(0, 350 - 100, 10))
    assert seg.t_rel == pytest.approx(0.0, abs=1e-12)


def test_short_trajectory_has_no_segment():
    gt = straight(60)
    res = evaluate_sequence(gt, gt.copy(), "short")
    assert res.segments.count == 0 and math.isnan(res.t_rel) and math.isnan(res.r_rel)


def test_pose_file_round_trip_and_errors(tmp_path):
    gt = straight(20)
    write_poses(tmp_path / "p.txt", gt)
    np.testing.assert_allclose(read_poses(tmp_path / "p.txt"), gt)
    (tmp_path / "bad.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 2 3\n")
    with pytest.raises(ValueError, match=r"bad.txt:2: .*12 numbers, found 3"):
        read_poses(tmp_path / "bad.txt")


def test_kitti_eval_cli(tmp_path):
    gt = straight(401)
    est = gt.copy()
    est[:, :3, 3] *= 0.98
    write_poses(tmp_path / "gt.txt", gt)
    write_poses(tmp_path / "est.txt", est)
    cmd = [sys.executable, "-m", "examples.vio_mha", "kitti-eval", "--gt", str(tmp_path / "gt.txt"),
           "--est", str(tmp_path / "est.txt")]
    out = subprocess.run(cmd + ["--json"], capture_output=True, text=True, check=True).stdout
    data = json.loads(out)
    lengths = np.array([k for first in range(0, 401, 10) for k in range(100, 900, 100) if first + k + 1 <= 400])
    assert data["t_rel"] == pytest.approx(100 * np.mean(0.02 * (lengths + 1) / lengths), rel=1e-9)
    assert data["segments"] == len(lengths)
    text = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    assert "length (m)" in text and "300" in text
    write_poses(tmp_path / "short.txt", gt[:50])
    short = subprocess.run([sys.executable, "-m", "examples.vio_mha", "kitti-eval", "--gt", str(tmp_path / "short.txt"),
                            "--est", str(tmp_path / "short.txt")], capture_output=True, text=True, check=True).stdout
    assert "no segment" in short
