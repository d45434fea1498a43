"""How much of a VIO network's per-frame error is a slowly varying bias, per sequence and output.

    python benchmarks/bench_vio_error_structure.py --data-root vio_out/synthetic --checkpoints vio_out/checkpoints

For one checkpoint (default ``mha_nll``), deterministic forward passes over the nominal test sequences and the
nominal validation ends of the training sequences. Per sequence and output it prints the RMS error, the mean
error (a bias over the whole sequence) and the share of the error's mean square carried by its running mean
over ``2·half + 1`` frames (``--half``, default 25: 5 s at 10 Hz),

    slow share = mean(ē_t²) / mean(e_t²),   ē_t = mean of e over frames t − half … t + half (edges repeated),

and, pooled over the test sequences, the Spearman correlation of the absolute error with candidate per-frame
features: the predicted and the true |motion| of the same output, and the network's own noise std.

A share near 1 means the error is a drift that persists for seconds: no per-frame std can rank such errors
frame by frame, and a path band has to carry it as a correlated (or persistent) noise.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from scipy.stats import spearmanr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from examples.vio_mha.evaluate import window_batches  # noqa: E402
from examples.vio_mha.laplace_step import POSE_LABELS  # noqa: E402
from examples.vio_mha.pipeline import Data  # noqa: E402
from examples.vio_mha.train import load_model  # noqa: E402


def slow_share(e: torch.Tensor, half: int) -> torch.Tensor:
    """``mean(ē²) / mean(e²)`` per column of e (F, D), ē the running mean over 2·half + 1 frames."""
    padded = torch.nn.functional.pad(e.T[None], (half, half), mode="replicate")[0]  # (D, F + 2·half)
    running = padded.unfold(1, 2 * half + 1, 1).mean(-1).T  # (F, D)
    return running.pow(2).mean(0) / e.pow(2).mean(0)


@torch.no_grad()
def outputs(model, seq) -> torch.Tensor:
    """The network's raw outputs (F−1, 6 or 12) over contiguous windows of 10 frames."""
    return torch.cat([model(i, u).flatten(0, 1) for (i, u), _, _ in window_batches(seq, 10, 16)]).double()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-root", required=True)
    p.add_argument("--checkpoints", required=True)
    p.add_argument("--model", default="mha_nll")
    p.add_argument("--half", type=int, default=25)
    args = p.parse_args()
    data = Data.load(args.data_root, "tiny", progress=False)
    model = load_model(Path(args.checkpoints) / f"{args.model}.pt")
    print("per sequence and output (" + " ".join(POSE_LABELS) + "): RMS error | mean error | slow share")
    pooled = []
    for split, seqs in (("test", data.test), ("val", data.val)):
        for name, seq in seqs.items():
            out = outputs(model, seq)
            e = out[:, :6] - seq.targets.double()
            fmt = lambda v: " ".join(f"{x:.3g}" for x in v.tolist())  # noqa: E731
            print(f"  {split} {name}: {fmt(e.pow(2).mean(0).sqrt())} | {fmt(e.mean(0))} | "
                  f"{fmt(slow_share(e, args.half))}")
            if split == "test":
                pooled.append((e, out, seq.targets.double()))
    e = torch.cat([x[0] for x in pooled]).abs()
    out = torch.cat([x[1] for x in pooled])
    y = torch.cat([x[2] for x in pooled])
    print("Spearman(|error|, feature) on the nominal test frames, per output:")
    features = {"predicted |motion|": out[:, :6].abs(), "true |motion|": y.abs()}
    if out.shape[1] == 12:
        features["noise std"] = (0.5 * out[:, 6:]).exp()
    for label, f in features.items():
        rho = [spearmanr(e[:, d], f[:, d]).statistic for d in range(6)]
        print(f"  {label}: " + " ".join(f"{r:+.2f}" for r in rho))


if __name__ == "__main__":
    main()
