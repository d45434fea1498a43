"""Two DDP processes (gloo, CPU) take the same training steps as one process on the global batches."""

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
        torch.testing.assert_close(ddp[k], v, rtol=1e-4, atol=1e-5, msg=k)
        moved += int(not torch.equal(v, start[k]))
    assert moved > 50  # the steps changed the parameters and the BatchNorm statistics
