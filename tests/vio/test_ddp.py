"""Two DDP processes (gloo, CPU) take the same training steps as one process on the global batches (float64)."""

import os
import subprocess
import sys
from pathlib import Path

import torch

from examples.vio_mha.train import pose_likelihood, train_step
from tests.vio.ddp_problem import batches, model

ROOT = Path(__file__).resolve().parents[2]


def test_two_process_ddp_steps_match_one_process(tmp_path):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           str(ROOT / "tests" / "vio" / "ddp_worker.py"), str(tmp_path)]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    subprocess.run(cmd, cwd=ROOT, check=True, timeout=300, env=env)
    ddp = torch.load(tmp_path / "ddp.pt", weights_only=True)
    m = model()
    opt = torch.optim.SGD(m.parameters(), lr=0.05)  # Adam would amplify float noise in ~0 gradients
    start = {k: v.clone() for k, v in m.state_dict().items()}
    for images, imu, y in batches():
        train_step(m, opt, pose_likelihood(), images, imu, y)
    moved = 0
    for k, v in m.state_dict().items():
        assert ddp[k].dtype == v.dtype, k
        torch.testing.assert_close(ddp[k], v, rtol=1e-9, atol=1e-12, msg=k)
        moved += int(not torch.equal(v, start[k]))
    assert moved > 50  # the steps changed the parameters and the BatchNorm statistics


def test_global_batchnorm_keeps_dtype_mode_and_frozen_flags():
    """convert_batchnorm replaces each BatchNorm2d by one of the same dtype, training flag and requires_grad."""
    from torch import nn

    from examples.vio_mha.distributed import GlobalBatchNorm2d, convert_batchnorm

    net = nn.Sequential(nn.Conv2d(1, 2, 1), nn.BatchNorm2d(2), nn.Sequential(nn.BatchNorm2d(2, affine=False))).double()
    net[1].running_mean.fill_(0.25)
    net[1].weight.requires_grad_(False)
    net[1].eval()
    convert_batchnorm(net)
    assert type(net[1]) is GlobalBatchNorm2d and type(net[2][0]) is GlobalBatchNorm2d
    assert net[1].weight.dtype == torch.float64 and net[1].running_mean.dtype == torch.float64
    assert net[2][0].running_var.dtype == torch.float64
    assert not net[1].training and net[2][0].training
    assert not net[1].weight.requires_grad and net[1].bias.requires_grad
    assert torch.equal(net[1].running_mean, torch.full((2,), 0.25, dtype=torch.float64))
