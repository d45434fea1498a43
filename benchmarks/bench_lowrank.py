"""What ``structure="lowrank"`` costs beside KFAC on the over-parameterised UCI network of ``bench_uci.py``
(2 × 100 ReLU, 11,601 parameters, split 0's 411 training points of housing): the fit, ``tune(post)``,
``tune(post, val)`` and a GLM prediction of the 50 test points, medians in one process (the MAP network is
``bench_uci.py``'s, trained here). ``--samples n`` measures the same on n synthetic points of 13 inputs
(``y = sin x₁ + 0.1 ε``, the network trained 300 epochs) instead, up to the low-rank row limit (n × 11,601 row
elements ≤ 8,192², n ≤ 5,784); ``tune(post, val)`` then uses 200 more such points.

    python benchmarks/bench_lowrank.py [--repeats 5] [--samples 4096]
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
import bench_uci  # noqa: E402
from common import median_time  # noqa: E402

import laplace_toolkit as lt  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--samples", type=int, help="synthetic training points instead of housing's split 0")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(2)
    if args.samples:
        g = torch.Generator().manual_seed(0)
        x_all = torch.randn(args.samples + 250, 13, generator=g)
        y_all = torch.sin(x_all[:, :1]) + 0.1 * torch.randn(len(x_all), 1, generator=g)
        n = args.samples
        x, y, xv, yv, xt = x_all[:n], y_all[:n], x_all[n:n + 200], y_all[n:n + 200], x_all[n + 200:]
        model = bench_uci.train(x, y, 0, epochs=300, width=100, depth=2)
    else:
        x_all, y_all = bench_uci.load("housing")
        x, y, xv, yv, xt, _, _ = bench_uci.split_data(x_all, y_all, 0)
        model = bench_uci.train(x, y, 0, width=100, depth=2)
    print(f"{len(x)} training points")
    print(f"{'structure':<16} {'fit':>8} {'tune(post)':>11} {'tune(post, val)':>16} {'predict':>8}   (seconds)")
    for structure, fisher in (("lowrank", "exact"), ("kfac", "mc")):
        def fit():
            return lt.fit_laplace(model, [(x, y)], structure=structure, fisher=fisher, progress=False)
        post = fit()
        fit_s = median_time(fit, args.repeats, warmup=0)
        tune_s = median_time(lambda: lt.tune(post, progress=False), args.repeats, warmup=0)
        val_s = median_time(lambda: lt.tune(post, [(xv, yv)], progress=False), args.repeats, warmup=0)
        pred_s = median_time(lambda: post.predict(xt), args.repeats, warmup=0)
        print(f"{structure + ' ' + fisher:<16} {fit_s:8.3f} {tune_s:11.2f} {val_s:16.2f} {pred_s:8.3f}")


if __name__ == "__main__":
    main()
