"""When does ``tune(post)`` warn, where it tunes by the evidence, that the MAP interpolates? The ratio of the
evidence's σ² to the MAP's training residual σ² (``lt.InterpolationWarning`` from
``laplace_toolkit.tuning.INTERPOLATION_RATIO`` up) with the default posterior tuned by ``objective="evidence"``,
on the MAP networks of ``bench_ood.py`` (laplace-torch's 1-D showcase) and ``bench_uci.py``.

    python benchmarks/bench_interpolation.py [--seeds 5] [--splits 2] [--width 100 --depth 2]
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
import bench_ood  # noqa: E402
import bench_uci  # noqa: E402

import laplace_toolkit as lt  # noqa: E402


def ratio(model, x, y) -> tuple[float, bool]:
    """(evidence σ² / training residual σ², whether ``tune(post)`` warned)."""
    post = lt.fit_laplace(model, [(x, y)], progress=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        lt.tune(post, objective="evidence", progress=False)
    return post.noise_scale / post.residual_noise_scale(), any(
        issubclass(w.category, lt.InterpolationWarning) for w in caught)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=5, help="seeds of the 1-D showcase (0: skip it)")
    parser.add_argument("--splits", type=int, default=2, help="UCI splits per dataset")
    parser.add_argument("--width", type=int, default=50)
    parser.add_argument("--depth", type=int, default=1)
    args = parser.parse_args()
    print(f"{'problem':<34} {'σ² / residual σ²':>17}  warned")
    for seed in range(args.seeds):
        x, y, _, _ = bench_ood.data(seed)
        train, _ = lt.region_split(torch.rand(len(x), generator=torch.Generator().manual_seed(seed)), 0.2)
        r, warned = ratio(bench_ood.train(x[train], y[train], seed), x[train], y[train])
        print(f"{f'1-D showcase, seed {seed}':<34} {r:>17.3g}  {warned}", flush=True)
    for name in bench_uci.DATASETS:
        x_all, y_all = bench_uci.load(name)
        for split in range(args.splits):
            x, y, *_ = bench_uci.split_data(x_all, y_all, split)
            model = bench_uci.train(x, y, split, width=args.width, depth=args.depth)
            r, warned = ratio(model, x, y)
            print(f"{f'{name} {args.depth} × {args.width}, split {split}':<34} {r:>17.3g}  {warned}", flush=True)


if __name__ == "__main__":
    main()
