"""What the VIO noise model's two fits see on a demo's output: the penalties of the noise head, and the
correlation of the standardised residuals along a path.

    python benchmarks/bench_vio_noise_fit.py --data-root vio_out/synthetic --checkpoints vio_out/checkpoints

**Penalties** (``noise_head``): on the mixed validation windows ``mha_nll``'s noise head is refitted from, the
leave-one-sequence-out NLL (``held_out_nll``, lower is better) per penalty and output, for the motion and
sensor features under one shared penalty, and for the sensor features alone; and each output's RMS error on
repeated frames over the rest, what a repeated-frame gain could honestly raise the std by.

**Correlation along a path** (``uncertainty.fit_noise_correlation``): ``mha_nll``'s residuals standardised by
its own noise, z = r / sqrt(var), on the nominal validation and test sequences; per block length L the mean
of (Σ z)² / L over non-overlapping blocks (1 for independent noise; an AR(1) levels off at (1 + ρ)/(1 − ρ), a
bias that persists along a path keeps it growing with L), and the (ρ, β) fitted on each split.

**Calibration per sequence**: the mean of z² per output (1 for a calibrated noise; ``z_rms`` is its root) on each
nominal validation and test sequence, and over the mixed validation windows with each sequence predicted by the
noise refitted without it (``fit_motion_noise`` on the others, every choice made again): how far one
sequence's error level strays from a noise fitted on the rest.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from examples.vio_mha.evaluate import window_batches  # noqa: E402
from examples.vio_mha.noise_head import (  # noqa: E402
    PENALTIES,
    _standardise,
    fit_motion_noise,
    held_out_nll,
    motion_features,
    noise_fit_data,
    sensor_fit_data,
    sequence_groups,
)
from examples.vio_mha.pipeline import Data  # noqa: E402
from examples.vio_mha.train import eval_loader, get_train_config, load_model  # noqa: E402
from examples.vio_mha.uncertainty import fit_noise_correlation  # noqa: E402

LABELS = ("tx", "ty", "tz", "pitch", "yaw", "roll")


def _row(values) -> str:
    return " ".join(f"{v:9.2f}" for v in values)


def penalties(model, data: Data) -> None:
    cfg = get_train_config("tiny")
    loader = eval_loader(data.mixed("val"), cfg.val_window, cfg.batch_size)
    _, mu, sq = noise_fit_data(model, loader)
    sensors, groups = sensor_fit_data(loader, mu), sequence_groups(loader)
    repeated = sensors[:, 0] > 0
    print(f"validation frames {len(mu)}, sequences {groups.unique().numel()}, "
          f"repeated {float(repeated.double().mean()):.3f}")
    ratio = (sq[repeated].mean(0) / sq[~repeated].mean(0)).sqrt()
    print("RMS error on repeated frames / the rest:  " + " ".join(f"{n} {v:.2f}" for n, v in zip(LABELS, ratio)))
    floor = 0.01 * mu.abs().mean(0)
    for name, x in (("motion + sensors, one penalty", torch.cat([motion_features(mu, floor), sensors], 1)),
                    ("sensors alone", sensors)):
        scores = held_out_nll(_standardise(x)[0], sq, groups)
        print(f"held-out NLL, {name} (rows: penalty; columns: {' '.join(LABELS)})")
        for p, row in zip(PENALTIES, scores):
            print(f"  {p:7g} {_row(row.tolist())}")


@torch.no_grad()
def standardised(model, seqs: dict) -> list[torch.Tensor]:
    out = []
    for seq in seqs.values():
        o = torch.cat([model(i, u).flatten(0, 1) for (i, u), _, _ in window_batches(seq, 10, 16)])
        out.append(((model.poses(o) - seq.targets) / o[:, 6:].exp().sqrt()).double())
    return out


def correlation(model, data: Data) -> None:
    for split in ("val", "test"):
        z = standardised(model, getattr(data, split))
        print(f"{split}: sequence lengths {[len(s) for s in z]}; mean (Σ z)² / L per output ({' '.join(LABELS)})")
        for L in (10, 20, 40, 80, 160, 320):
            sums = [s[i:i + L].sum(0) for s in z for i in range(0, len(s) - L + 1, L)]
            if len(sums) >= 2:
                print(f"  L = {L:3d} ({len(sums):3d} blocks) {_row(((torch.stack(sums) ** 2).mean(0) / L).tolist())}")
        fitted = fit_noise_correlation(z)
        print(f"  fitted ρ {_row(fitted.rho.tolist())}\n  fitted β {_row(fitted.bias.tolist())}")


def calibration(model, data: Data) -> None:
    for split in ("val", "test"):
        print(f"{split}: mean z² per nominal sequence ({' '.join(LABELS)})")
        for name, z in zip(getattr(data, split), standardised(model, getattr(data, split))):
            print(f"  {name:8s} {_row((z ** 2).mean(0).tolist())}")
        z = torch.cat(standardised(model, getattr(data, split)))
        print(f"  {'all':8s} {_row((z ** 2).mean(0).tolist())}")
    cfg = get_train_config("tiny")
    loader = eval_loader(data.mixed("val"), cfg.val_window, cfg.batch_size)
    _, mu, sq = noise_fit_data(model, loader)
    sensors, groups = sensor_fit_data(loader, mu), sequence_groups(loader)
    held = torch.empty_like(sq)
    for g in groups.unique().tolist():
        out = groups == g
        floor, gain, constant, _ = fit_motion_noise(mu[~out], sq[~out], groups[~out], sensors=sensors[~out])
        s = torch.cat([motion_features(mu[out], floor), sensors[out]], 1) @ gain.T + constant
        held[out] = sq[out] * torch.exp(-s)
    print(f"mixed validation, each sequence by the noise fitted without it: mean z² {_row(held.mean(0).tolist())}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-root", default="vio_out/synthetic")
    ap.add_argument("--checkpoints", default="vio_out/checkpoints")
    args = ap.parse_args()
    torch.set_num_threads(1)
    data = Data.load(args.data_root, "tiny", progress=False)
    model = load_model(Path(args.checkpoints) / "mha_nll.pt")
    penalties(model, data)
    correlation(model, data)
    calibration(model, data)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
