"""``tune(post)`` without validation data: single samples or clusters of them left out, by the interpolation ratio.

For each network and dataset, 10 splits of ``bench_uci.py``'s protocol: the ratio of the evidence's σ² to the
MAP's training residual σ² (``lt.interpolation_ratio``), and the test NLL of the default posterior tuned by
``objective="loo"`` and by ``objective="cluster_loo"``; then ``tune(post)``'s choice between them (``"cluster_loo"``
from ``lt.tuning.CLUSTER_RATIO`` up, applied to each split's two results) and on how many splits it takes the
clusters, and the same rule at other thresholds, chosen on housing and concrete and scored on Auto MPG, which was
held out of the choice.

    python benchmarks/bench_loo_choice.py [--splits 10] [--networks 1x50 2x100 1x100 2x50 1x200 3x50]
        [--datasets housing concrete auto]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
import bench_uci  # noqa: E402

import laplace_toolkit as lt  # noqa: E402

#: the thresholds the rule is scored at
THRESHOLDS = (2.0, 3.0, 4.0, 4.5, 5.0, 6.0, 8.0, 10.0, 15.0)
#: the datasets the threshold is chosen on; the others score it
CHOSEN_ON = ("housing", "concrete")


def one_split(x_all, y_all, split: int, depth: int, width: int) -> dict[str, float]:
    """The split's ratio and the test NLL of ``"loo"`` and ``"cluster_loo"`` (the default posterior, GLM)."""
    x, y, _, _, xt, yt, ys = bench_uci.split_data(x_all, y_all, split)
    model = bench_uci.train(x, y, split, width=width, depth=depth)
    row = {}
    for objective in ("loo", "cluster_loo"):
        post = lt.fit_laplace(model, [(x, y)], progress=False)
        if objective == "loo":
            row["ratio"] = lt.interpolation_ratio(post)
        lt.tune(post, objective=objective, seed=split, progress=False)
        p = post.predict(xt, n_samples=100, seed=split, method="glm")
        row[objective] = bench_uci.scores(p.mean, p.total_variance, yt, ys)[0]
    return row


def rule(rows: list[dict[str, float]], threshold: float) -> float:
    """The mean test NLL when ``"cluster_loo"`` is taken from ``threshold`` up."""
    return statistics.mean(r["cluster_loo"] if r["ratio"] >= threshold else r["loo"] for r in rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--splits", type=int, default=10)
    parser.add_argument("--networks", nargs="+", default=["1x50", "2x100", "1x100", "2x50", "1x200", "3x50"],
                        help="DEPTHxWIDTH ReLU networks")
    parser.add_argument("--datasets", nargs="+", default=["housing", "concrete", "auto"],
                        choices=[*bench_uci.DATASETS, *bench_uci.MORE_DATASETS])
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(2)
    results: dict[tuple[str, str], list[dict[str, float]]] = {}
    start = time.perf_counter()
    print(f"{'network':<8} {'dataset':<9} {'ratio: median (range)':>22} {'loo':>7} {'cluster_loo':>11} "
          f"{'tune(post)':>10}  clusters taken on  cluster_loo better on", flush=True)
    for name in args.datasets:
        x_all, y_all = bench_uci.load(name)
        for net in args.networks:
            depth, width = map(int, net.split("x"))
            rows = [one_split(x_all, y_all, split, depth, width) for split in range(args.splits)]
            results[(net, name)] = rows
            ratios = [r["ratio"] for r in rows]
            loo, cluster = (statistics.mean(r[k] for r in rows) for k in ("loo", "cluster_loo"))
            wins = sum(r["cluster_loo"] < r["loo"] for r in rows)
            taken = sum(r["ratio"] >= lt.tuning.CLUSTER_RATIO for r in rows)
            default = rule(rows, lt.tuning.CLUSTER_RATIO)
            print(f"{net:<8} {name:<9} {statistics.median(ratios):>8.2f} ({min(ratios):5.2f}–{max(ratios):5.2f}) "
                  f"{loo:7.3f} {cluster:11.3f} {default:10.3f}  {taken:>7} of {len(rows):<8}{wins} of {len(rows)}",
                  flush=True)
    print(f"\n{time.perf_counter() - start:.0f} s. The rule at other thresholds: mean over networks of (its test NLL − "
          f"\"loo\"'s), and the worst network")
    groups = {"chosen on " + " + ".join(CHOSEN_ON): [k for k in results if k[1] in CHOSEN_ON],
              "held out": [k for k in results if k[1] not in CHOSEN_ON]}
    for threshold in THRESHOLDS:
        cells = []
        for label, keys in groups.items():
            if keys:
                gains = [rule(results[k], threshold) - statistics.mean(r["loo"] for r in results[k]) for k in keys]
                cells.append(f"{label}: {statistics.mean(gains):+.4f} (worst {max(gains):+.3f})")
        mark = "  ← CLUSTER_RATIO" if threshold == lt.tuning.CLUSTER_RATIO else ""
        print(f"ratio ≥ {threshold:<5} " + "; ".join(cells) + mark)


if __name__ == "__main__":
    main()
