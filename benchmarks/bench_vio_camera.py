"""How much the VIO networks lean on the camera: per-frame errors with the camera corrupted or gone.

    python benchmarks/bench_vio_camera.py --data-root vio_out/synthetic --checkpoints vio_out/checkpoints

For each checkpoint (default: ``mha`` and ``mha_nll``), deterministic forward passes over the test sequences
(``--split train``: the training frames):

- per vision corruption (``occlusion``, ``noise_blur``, ``missing_images``, ``vision``), the mean absolute
  error per output on the intervals it hit, over the error on the same intervals undegraded; for a network
  that predicts its noise, also its predicted noise std there over nominal;
- the camera gone (every image the sequence's first frame): the error over the nominal error, per output,
  and the mean absolute errors themselves beside those of predicting the training mean motion;
- for a noise-predicting network, the std over all test frames of each predicted log-variance, and on the
  nominal test frames the Spearman correlation of its noise std with the absolute error and the root mean
  square z-score (the epistemic part left out).

An honest predictive std can only rise under a corruption by about as much as these error ratios.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import torch
from scipy.stats import spearmanr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from examples.vio_mha.data.degrade import CORRUPTIONS, degrade_split  # noqa: E402
from examples.vio_mha.evaluate import window_batches  # noqa: E402
from examples.vio_mha.pipeline import Data  # noqa: E402
from examples.vio_mha.train import load_model  # noqa: E402


@torch.no_grad()
def outputs(model, test: dict) -> dict[str, torch.Tensor]:
    return {n: torch.cat([model(i, u).flatten(0, 1) for (i, u), _, _ in window_batches(s, 10, 16)])
            for n, s in test.items()}


def fmt(t: torch.Tensor) -> str:
    return " ".join(f"{x:.2f}" for x in t.tolist())


def fmt4(t: torch.Tensor) -> str:
    return " ".join(f"{x:.4f}" for x in t.tolist())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-root", default="vio_out/synthetic")
    p.add_argument("--checkpoints", default="vio_out/checkpoints")
    p.add_argument("--models", default="mha,mha_nll")
    p.add_argument("--split", default="test", choices=["test", "train", "val"],
                   help="the sequences to measure on (train: the frames the networks were trained on)")
    args = p.parse_args(argv)
    data = Data.load(args.data_root, "tiny", progress=False)
    sequences = getattr(data, args.split)
    targets = torch.cat([s.targets for s in sequences.values()])
    print(f"training mean motion: mean absolute error per output {fmt4((targets - data.motion).abs().mean(0))}")
    for kind in args.models.split(","):
        model = load_model(Path(args.checkpoints) / f"{kind}.pt")
        nominal = outputs(model, sequences)
        print(f"{kind}: per output (tx ty tz rx ry rz)")
        for cond in (*CORRUPTIONS, "vision"):
            test, hits = degrade_split(sequences, cond)
            degraded = outputs(model, test)
            masks = {n: hits[n].interval("any") for n in test}
            err = {k: torch.cat([(o[n][masks[n], :6] - sequences[n].targets[masks[n]]).abs() for n in test]).mean(0)
                   for k, o in (("nominal", nominal), ("degraded", degraded))}
            line = f"  {cond:<15} error on hit intervals / same undegraded: {fmt(err['degraded'] / err['nominal'])}"
            if model.predicts_variance:
                std = {k: torch.cat([o[n][masks[n], 6:] for n in test]).exp().sqrt().mean(0)
                       for k, o in (("nominal", nominal), ("degraded", degraded))}
                line += f"; predicted noise std: {fmt(std['degraded'] / std['nominal'])}"
            print(line)
        frozen = {n: replace(s, images=s.images[:1].expand_as(s.images).clone()) for n, s in sequences.items()}
        blind = outputs(model, frozen)
        e0 = torch.cat([(nominal[n][:, :6] - s.targets).abs() for n, s in sequences.items()]).mean(0)
        e1 = torch.cat([(blind[n][:, :6] - s.targets).abs() for n, s in sequences.items()]).mean(0)
        print(f"  camera gone     error / nominal error: {fmt(e1 / e0)}")
        print(f"  mean absolute error, nominal {fmt4(e0)}; camera gone {fmt4(e1)}")
        if model.predicts_variance:
            s = torch.cat([o[:, 6:] for o in nominal.values()])
            print(f"  log-variance std over the frames: {' '.join(f'{x:.3f}' for x in s.std(0).tolist())}")
            err = torch.cat([(nominal[n][:, :6] - t.targets).abs() for n, t in sequences.items()])
            noise_std = s.exp().sqrt()
            rho = [spearmanr(err[:, d], noise_std[:, d])[0] for d in range(6)]
            print(f"  noise alone, nominal frames: Spearman(|error|, std) {fmt(torch.tensor(rho))}; "
                  f"rms z-score {fmt(((err / noise_std) ** 2).mean(0).sqrt())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
