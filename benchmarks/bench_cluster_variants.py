"""Variants of ``tune(post, objective="cluster_loo")`` that were measured and not adopted, on ``bench_uci.py``'s
networks and splits: test NLL of the default (low-rank) posterior's GLM predictive at the (τ, σ², N) each chooses.

- ``loo`` and ``cluster_loo``: ``tune(post, objective=...)`` as the library runs them (5 clusters, σ² ≥ the MAP's
  training residual σ²).
- ``clusters=K``: the same with ``laplace_toolkit.loo_tuning.CLUSTER_FOLDS = K``.
- ``N learned``: ``cluster_loo`` at N = n·10^d for d in ``SCALE_DECADES``, the N whose likelihood is the largest.
- ``noise from points``: τ from ``cluster_loo``, then σ² maximising the single-sample likelihood at that τ (each
  hyperparameter from the likelihood that identifies it: a far cluster fixes the prior's width, a near point the
  noise).
- ``noise from the evidence``: σ² at the evidence's maximum (``lt.interpolation_ratio(post)`` × the training
  residual σ², ``RSS / (n − γ)`` at its stationary point), then τ maximising the cluster likelihood at that σ².
- ``alternating``: the same two one-dimensional maximisations repeated ``ROUNDS`` times from ``loo``'s σ², σ² never
  below the training residual σ².

    python benchmarks/bench_cluster_variants.py [--splits 4] [--networks housing:2x100 concrete:2x100
        housing:1x50 concrete:1x50] [--clusters 20 50]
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
from laplace_toolkit.leave_one_out import LeaveOneOut, leave_one_out  # noqa: E402

#: N = n·10^d tried by ``N learned``
SCALE_DECADES = (-1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0, 3.0)
#: the one-dimensional maximisations run over this log10 grid
GRID = torch.arange(-6.0, 6.001, 0.05)
#: rounds of ``alternating``
ROUNDS = 6


def argmax_over(loo: LeaveOneOut, fixed: float, which: str) -> float:
    """The τ (``which="tau"``, σ² = ``fixed``) or σ² (``"noise"``, τ = ``fixed``) on :data:`GRID` that maximises
    ``loo``."""
    values = (10.0 ** GRID).tolist()
    ll = loo.log_likelihoods(values, [fixed] * len(values)) if which == "tau" else \
        loo.log_likelihoods([fixed] * len(values), values)
    return values[int(torch.argmax(ll))]


def one_split(x_all, y_all, split: int, depth: int, width: int, clusters: list[int]) -> dict[str, float]:
    x, y, _, _, xt, yt, ys = bench_uci.split_data(x_all, y_all, split)
    model = bench_uci.train(x, y, split, width=width, depth=depth)
    post = lt.fit_laplace(model, [(x, y)], progress=False)
    n, floor = post.num_train, post.residual_noise_scale()

    def nll(tau: float, noise: float, scale: float | None = None) -> float:
        post.prior_precision, post.noise_scale, post.scale = tau, noise, float(n if scale is None else scale)
        p = post.predict(xt, method="glm")
        return bench_uci.scores(p.mean, p.total_variance, yt, ys)[0]

    row: dict[str, float] = {}
    loo = lt.tune(post, objective="loo", seed=split, progress=False)
    row["loo"] = nll(loo.prior_precision, loo.noise_scale)
    default = lt.loo_tuning.CLUSTER_FOLDS
    for k in [default, *clusters]:
        lt.loo_tuning.CLUSTER_FOLDS = k
        try:
            r = lt.tune(post, objective="cluster_loo", seed=split, progress=False)
        finally:
            lt.loo_tuning.CLUSTER_FOLDS = default
        row["cluster_loo" if k == default else f"clusters={k}"] = nll(r.prior_precision, r.noise_scale)
        if k == default:
            tau_c = r.prior_precision
    best = None
    for d in SCALE_DECADES:
        post.scale = n * 10.0 ** d
        r = lt.tune(post, objective="cluster_loo", seed=split, progress=False)
        if best is None or r.value < best[0]:
            best = (r.value, post.scale, r.prior_precision, r.noise_scale)
    assert best is not None
    row["N learned"] = nll(best[2], best[3], best[1])
    post.scale = float(n)
    points, folds = leave_one_out(post), leave_one_out(post, default)
    row["noise from points"] = nll(tau_c, argmax_over(points, tau_c, "noise"))
    noise_evidence = lt.interpolation_ratio(post) * floor
    row["noise from the evidence"] = nll(argmax_over(folds, noise_evidence, "tau"), noise_evidence)
    tau, noise = tau_c, loo.noise_scale
    for _ in range(ROUNDS):
        noise = max(floor, argmax_over(points, tau, "noise"))
        tau = argmax_over(folds, noise, "tau")
    row["alternating"] = nll(tau, noise)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--splits", type=int, default=4)
    parser.add_argument("--networks", nargs="+",
                        default=["housing:2x100", "concrete:2x100", "housing:1x50", "concrete:1x50"],
                        help="DATASET:DEPTHxWIDTH")
    parser.add_argument("--clusters", nargs="*", type=int, default=[20, 50])
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(2)
    start = time.perf_counter()
    for spec in args.networks:
        name, net = spec.split(":")
        depth, width = map(int, net.split("x"))
        x_all, y_all = bench_uci.load(name)
        rows = [one_split(x_all, y_all, s, depth, width, args.clusters) for s in range(args.splits)]
        cells = "  ".join(f"{k} {statistics.mean(r[k] for r in rows):.3f}" for k in rows[0])
        print(f"{name} {net} ({args.splits} splits, test NLL): {cells}", flush=True)
    print(f"{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
