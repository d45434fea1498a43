"""Smoke benchmark: a diagonal Laplace fit of the paper-preset MHA network (60,019,638 parameters) on the CPU,
then a streamed MC prediction, with the peak resident memory of each step.

    python benchmarks/bench_vio_memory.py --windows 2 --frames 3

Bounded memory means: the fit holds the parameters, their Fisher diagonal and one batch's activations and
per-sample kernels; the prediction holds ``--chunk`` parameter sets at a time (``predict(chunk_size=…)``),
never ``--samples`` of them.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import laplace_toolkit as lt  # noqa: E402
from examples.vio_mha.models import build_model, count_parameters, get_preset  # noqa: E402
from examples.vio_mha.train import pose_likelihood  # noqa: E402


def peak_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20  # Linux: KiB


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=2, help="windows in the training loader (one per batch)")
    ap.add_argument("--frames", type=int, default=3, help="relative poses per window")
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--chunk", type=int, default=1)
    args = ap.parse_args()
    torch.manual_seed(0)
    preset = get_preset("paper")
    model = build_model("mha", preset).eval()
    p = count_parameters(model)
    h, w = preset.image_size
    g = torch.Generator().manual_seed(0)
    loader = [((torch.rand(1, args.frames + 1, 3, h, w, generator=g) - 0.5, torch.randn(1, args.frames, 10, 6,
                                                                                         generator=g)),
               torch.randn(1, args.frames, 6, generator=g) * 0.1) for _ in range(args.windows)]
    base = peak_gib()
    print(f"paper MHA: {p:,} parameters = {p * 4 / 2 ** 30:.2f} GiB in float32; peak RSS after building "
          f"model and data {base:.2f} GiB")
    t = time.perf_counter()
    post = lt.fit_laplace(model, loader, likelihood=pose_likelihood(), structure="diag", fisher="mc", progress=False)
    fit_s = time.perf_counter() - t
    after_fit = peak_gib()
    print(f"diag MC fit over {args.windows} windows × {args.frames} frames: {fit_s:.0f} s, peak RSS "
          f"{after_fit:.2f} GiB (+{after_fit - base:.2f} GiB = {(after_fit - base) / (p * 4 / 2 ** 30):.1f}× the "
          f"parameters)")
    post.prior_precision = 1e4
    t = time.perf_counter()
    pred, _ = post.predict_loader(loader, n_samples=args.samples, chunk_size=args.chunk, method="mc")
    pred_s = time.perf_counter() - t
    after_pred = peak_gib()
    print(f"streamed predict_loader, {args.samples} samples in chunks of {args.chunk}: {pred_s:.0f} s, peak RSS "
          f"{after_pred:.2f} GiB (+{after_pred - after_fit:.2f} GiB over the fit); output std "
          f"{pred.std.mean():.3g}")


if __name__ == "__main__":
    main()
