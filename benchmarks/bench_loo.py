"""Leave-one-out criteria for ``tune(post)`` without validation data, on the over-parameterised UCI networks of
``bench_uci.py`` (2 × 100 ReLU, ``--width`` / ``--depth`` for others): (τ, σ²) chosen over a log grid by a
leave-one-out likelihood of the *training* data, then the low-rank posterior's GLM predictive at that (τ, σ²) on the
test split.

- ``gp``: the library's exact leave-one-out likelihood of the linearised network
  (:mod:`laplace_toolkit.leave_one_out`), on the grid — what ``tune(post)`` maximises by Nelder–Mead.
- ``leverage``: the MAP's residual ``r_i / (1 − h_i)``, variance ``σ² / (1 − h_i)``, ``h_i = J_i Σ J_iᵀ / σ²`` (exact
  when θ* is the linear model's posterior mean, which an interpolating MAP is not).

Beside them ``tune(post)`` (``"loo"``), ``tune(post, objective="evidence")`` and ``tune(post, val)`` on the same
posterior.

    python benchmarks/bench_loo.py [--splits 4] [--datasets housing concrete] [--width 100 --depth 2]
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
import bench_uci  # noqa: E402

import laplace_toolkit as lt  # noqa: E402
from laplace_toolkit.leave_one_out import leave_one_out  # noqa: E402

TAUS = torch.logspace(-3, 4, 29).tolist()
NOISES = torch.logspace(-5, 0.5, 23).tolist()


def criteria(post, model, x, y) -> dict:
    """{name: (τ, σ²) ↦ leave-one-out log likelihood of the training data} from the low-rank block's rows."""
    block, n = post.blocks[0], x.shape[0]
    J = block.U.double() * math.sqrt(n)  # the rows are sqrt(1/n) J_i for one output at unit precision
    with torch.no_grad():
        r = y.double().reshape(-1) - model(x).double().reshape(-1)
    a = J @ block.W
    rest = ((J ** 2).sum(1) - (a ** 2).sum(1)).clamp_min(0.0)
    loo = leave_one_out(post)

    def gaussian(mean_residual, var) -> float:
        return float((-0.5 * torch.log(2 * math.pi * var) - 0.5 * mean_residual ** 2 / var).sum())

    def leverage(tau, s2):
        v = (a ** 2) @ (1.0 / (n / s2 * block.lam + tau)) + rest / tau
        h = (v / s2).clamp(max=1 - 1e-12)
        return gaussian(r / (1 - h), s2 / (1 - h))
    return {"gp": loo.log_likelihood, "leverage": leverage}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    bench_uci.add_data_arguments(parser, splits=4, width=100, depth=2)
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(2)
    for name in args.datasets:
        x_all, y_all = bench_uci.load(name)
        rows: dict[str, list[float]] = {}
        for split in range(args.splits):
            x, y, xv, yv, xt, yt, ys = bench_uci.split_data(x_all, y_all, split)
            model = bench_uci.train(x, y, split, width=args.width, depth=args.depth)
            post = lt.fit_laplace(model, [(x, y)], structure="lowrank", fisher="exact", progress=False)

            def test_nll() -> float:
                p = post.predict(xt)
                return bench_uci.scores(p.mean, p.total_variance, yt, float(ys))[0]
            for label, loo in criteria(post, model, x, y).items():
                _, tau, s2 = max((loo(t, s), t, s) for t in TAUS for s in NOISES)
                post.prior_precision, post.noise_scale = tau, s2
                rows.setdefault(f"leave-one-out ({label}) on the training data", []).append(test_nll())
            lt.tune(post, progress=False)
            rows.setdefault("tune(post) (the leave-one-out likelihood)", []).append(test_nll())
            lt.tune(post, objective="evidence", progress=False)
            rows.setdefault("tune(post, objective='evidence')", []).append(test_nll())
            lt.tune(post, [(xv, yv)], progress=False)
            rows.setdefault("tune(post, val)", []).append(test_nll())
        print(f"\nUCI {name}, {args.depth} × {args.width} ReLU, low-rank posterior, test NLL per split (mean)")
        for label, values in rows.items():
            print(f"{label:<44} " + " ".join(f"{v:7.3f}" for v in values) + f"   ({sum(values) / len(values):.3f})")


if __name__ == "__main__":
    main()
