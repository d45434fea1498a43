"""Turns beyond the training range: where the VIO network's yaw saturates, and what each std does there.

    python benchmarks/bench_vio_turns.py --data-root vio_out/synthetic --checkpoints vio_out/checkpoints
        [--uncertainty vio_out/uncertainty] [--samples 10]

Printed, on a demo's output:

- per split and sequence, the largest relative yaw per interval of each sign (the camera's rotation about its y
  axis, down, in rad): the training sequences' range of each sign;
- per test sequence, its intervals whose yaw lies beyond the training range of its sign ("beyond"), and on them
  against the rest of the same sequence: the MAP's RMS error ratio (``mha_nll``'s means), the ratio of its noise
  std (``e^{s/2}``, RMS), and for each saved posterior (``main``, ``paper``) the ratio of its RMS epistemic std
  over ``--samples`` parameter sets; the mean network yaw, the mean gyroscope yaw
  (``models.networks.gyroscope_yaw``) and the mean true yaw on them;
- per test sequence, the mean z² of ``mha_nll``'s noise alone per output (1 for a calibrated noise).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import vio_demo  # noqa: E402

from examples.vio_mha.evaluate import window_batches  # noqa: E402
from examples.vio_mha.models.networks import YAW_OUTPUT, gyroscope_yaw  # noqa: E402
from examples.vio_mha.train import load_model  # noqa: E402
from examples.vio_mha.uncertainty import sample_sequence  # noqa: E402

LABELS = ("tx", "ty", "tz", "pitch", "yaw", "roll")


def _row(values, digits: int = 2) -> str:
    return " ".join(f"{v:.{digits}f}" for v in values)


def rms(x: torch.Tensor) -> torch.Tensor:
    """Root mean square over dimension 0: (n, 6) → (6,)."""
    return x.pow(2).mean(0).sqrt()


@torch.no_grad()
def outputs(model, seq) -> torch.Tensor:
    """The network's outputs over contiguous windows of ``seq``: (F−1, 6) poses, or (F−1, 12) for ``mha_nll``
    (the six means, then the six log-variances)."""
    return torch.cat([model(i, u).flatten(0, 1) for (i, u), _, _ in window_batches(seq, 10, 16)]).double()


def main() -> int:
    args, data, runs = vio_demo(__doc__.split("\n\n")[0], ["main", "paper"])
    print("largest relative yaw per interval of each sign (rad)")
    for split in ("train", "val", "test"):
        for name, seq in getattr(data, split).items():
            yaw = seq.targets[:, YAW_OUTPUT]
            print(f"  {split:5s} {name:7s} {float(yaw.max()):+.4f} {float(yaw.min()):+.4f}")
    train_yaw = torch.cat([s.targets[:, YAW_OUTPUT] for s in data.train.values()])
    top, bottom = float(train_yaw.max()), float(train_yaw.min())
    print(f"training range {bottom:+.4f} … {top:+.4f}")

    model = load_model(Path(args.checkpoints) / "mha_nll.pt").eval()
    for name, seq in data.test.items():
        y = seq.targets.double()
        out = outputs(model, seq)
        error, noise = out[:, :6] - y, out[:, 6:].exp()
        beyond = (y[:, YAW_OUTPUT] > top) | (y[:, YAW_OUTPUT] < bottom)
        z2 = (error.pow(2) / noise).mean(0)
        print(f"test {name}: noise alone, mean z² ({' '.join(LABELS)}) {_row(z2.tolist())}")
        if int(beyond.sum()) < 5 or int((~beyond).sum()) < 5:
            print(f"  {int(beyond.sum())} intervals beyond the training range: too few to compare")
            continue
        psi = gyroscope_yaw(seq.imu).double()
        where = beyond.nonzero().flatten()
        print(f"  {len(where)} of {len(y)} intervals beyond the training range ({int(where[0])} … {int(where[-1])}); "
              f"on them mean yaw: true {float(y[beyond, YAW_OUTPUT].mean()):+.4f}, network "
              f"{float(out[beyond, YAW_OUTPUT].mean()):+.4f}, gyroscope {float(psi[beyond].mean()):+.4f}")
        print(f"  beyond / rest, RMS: mha_nll's MAP error {_row((rms(error[beyond]) / rms(error[~beyond])).tolist())}")
        std = noise.sqrt()
        print(f"                      its noise std       {_row((rms(std[beyond]) / rms(std[~beyond])).tolist())}")
        for config, net, post in runs:
            own_error = outputs(net.eval(), seq)[:, :6] - y
            epistemic = sample_sequence(post, seq, args.samples).mean.double().var(0)
            ratio = rms(epistemic[beyond].sqrt()) / rms(epistemic[~beyond].sqrt())
            scale = rms(epistemic[beyond].sqrt()) / rms(own_error[beyond])
            grows = rms(own_error[beyond]) / rms(own_error[~beyond])
            print(f"  {config.name:5s} ({config.checkpoint}): MAP error {_row(grows.tolist())}; epistemic std "
                  f"{_row(ratio.tolist())}; beyond, epistemic std / its MAP error {_row(scale.tolist(), 4)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
