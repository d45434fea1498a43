"""Run under torchrun by test_ddp.py: two training steps of the tiny MHA model on this rank's share."""

import sys

import torch

from examples.vio_mha.distributed import init_from_env, wrap
from examples.vio_mha.train import pose_likelihood, train_step
from tests.vio.ddp_problem import batches, model


def main(out: str) -> None:
    rank, world = init_from_env("cpu")
    m = model()
    net = wrap(m)
    opt = torch.optim.SGD(m.parameters(), lr=0.05)  # Adam would amplify float noise in ~0 gradients
    for images, imu, y in batches():
        train_step(net, opt, pose_likelihood(), images, imu, y)
    if rank == 0:
        torch.save(m.state_dict(), f"{out}/ddp.pt")


if __name__ == "__main__":
    main(sys.argv[1])
