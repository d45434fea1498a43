"""Robust regression: UCI housing with 5 % of the training targets shifted by +10 σ, Student-t posterior beside the
Gaussian one, test NLL on the clean test split.

The protocol of ``bench_uci.py`` (its data, splits and network): random 90/10 splits, standardised on the
training part, one hidden layer of 50 ReLU units. Then 5 % of the training (and validation) targets, chosen at
random, are shifted by +10 (standardised units, i.e. +10 σ); the test split stays clean. Per split:

- Gaussian: the network trained by mean squared error, ``GaussianLikelihood()``;
- Student-t: the network trained by the t's negative log likelihood (ν = 4) with its scale s learned alongside,
  ``StudentTLikelihood(4, precision=1/s²)``;

each ``fit_laplace`` with its defaults, tuned by ``tune(post)`` (the evidence) or ``tune(post, val)``, the GLM
predictive. Columns: the Gaussian NLL of the predictive moments (``lt.metrics.gaussian_nll(mean,
total_variance)``, what ``tune``'s ``"nll"`` computes) and the NLL of each posterior's own predictive density
(for the t: ``∫ N(f; μ, v) t_ν(y; f, s²) df`` by 64-point Gauss–Hermite; for the Gaussian the same as the first
column), in the target's units; mean ± standard error over splits. ``--clean`` adds the Gaussian on
uncorrupted data, for reference.

    python benchmarks/bench_robust.py --splits 5
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).parent))
from bench_uci import load, scores, split_data, train  # noqa: E402
from common import print_two_column_table  # noqa: E402

import laplace_toolkit as lt  # noqa: E402

DF = 4.0
OUTLIER_FRACTION = 0.05
SHIFT = 10.0


def corrupt(y: torch.Tensor, seed: int) -> torch.Tensor:
    """``y`` with a random ``OUTLIER_FRACTION`` of its rows shifted by ``+SHIFT``."""
    g = torch.Generator().manual_seed(10_000 + seed)
    idx = torch.randperm(len(y), generator=g)[: max(1, round(OUTLIER_FRACTION * len(y)))]
    out = y.clone()
    out[idx] += SHIFT
    return out


def train_student_t(x, y, seed: int) -> tuple[nn.Module, lt.StudentTLikelihood]:
    """The network and the scale s of ``y ~ f(x) + s·t_ν``, trained together on the t's NLL."""
    log_s = nn.Parameter(torch.zeros(()))

    def nll(out, target):
        return -torch.distributions.StudentT(DF, out, log_s.exp()).log_prob(target).mean()

    model = train(x, y, seed, loss=nll, extra=[log_s])
    return model, lt.StudentTLikelihood(DF, precision=float(torch.exp(-2 * log_s.detach())))


def t_predictive_nll(mean, var, noise_scale2, y, y_std) -> float:
    """``−mean log ∫ N(f; μ, v) t_ν(y; f, s²) df`` (Gauss–Hermite), in the target's units."""
    nodes, weights = np.polynomial.hermite.hermgauss(64)
    nodes, weights = torch.as_tensor(nodes, dtype=torch.float64), torch.as_tensor(weights, dtype=torch.float64)
    f = mean.double()[..., None] + math.sqrt(2) * var.double().sqrt()[..., None] * nodes
    logp = torch.distributions.StudentT(DF, f, math.sqrt(noise_scale2)).log_prob(y.double()[..., None])
    density = (torch.logsumexp(logp + torch.log(weights), -1) - 0.5 * math.log(math.pi))
    return float(-density.mean()) + math.log(y_std)


def evaluate(model, likelihood, x, y, val, xt, yt, y_std, seed) -> dict[str, tuple[float, float]]:
    out = {}
    name = type(likelihood).__name__.replace("Likelihood", "")
    for how, val_loader in (("tune(post)", None), ("tune(post, val)", [val])):
        post = lt.fit_laplace(model, [(x, y)], likelihood=likelihood, progress=False)
        lt.tune(post, val_loader, seed=seed, progress=False)
        p = post.predict(xt)
        moments_nll = scores(p.mean, p.total_variance, yt, y_std)[0]
        if isinstance(likelihood, lt.StudentTLikelihood):
            s2 = post.noise_scale / float(likelihood.precision)
            own = t_predictive_nll(p.mean, p.variance, s2, yt, y_std)
        else:
            own = moments_nll
        out[f"{name}, {how}"] = (moments_nll, own)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--splits", type=int, default=10)
    parser.add_argument("--clean", action="store_true", help="also the Gaussian on uncorrupted data")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(2)
    x_all, y_all = load("housing")
    results: dict[str, list[tuple[float, float]]] = {}
    start = time.perf_counter()
    for split in range(args.splits):
        x, y, xv, yv, xt, yt, ys = split_data(x_all, y_all, split)
        rows = {}
        if args.clean:
            clean = evaluate(train(x, y, split), lt.GaussianLikelihood(), x, y, (xv, yv), xt, yt, ys, split)
            rows.update({f"clean {k}": v for k, v in clean.items()})
        y_bad, yv_bad = corrupt(y, split), corrupt(yv, split + 1000)
        rows.update(evaluate(train(x, y_bad, split), lt.GaussianLikelihood(), x, y_bad, (xv, yv_bad), xt, yt, ys,
                             split))
        model, t_lik = train_student_t(x, y_bad, split)
        rows.update(evaluate(model, t_lik, x, y_bad, (xv, yv_bad), xt, yt, ys, split))
        for k, v in rows.items():
            results.setdefault(k, []).append(v)
    print(f"\nUCI housing, {OUTLIER_FRACTION:.0%} of the training targets shifted by +{SHIFT:g} σ, clean test split; "
          f"{args.splits} splits ({time.perf_counter() - start:.0f} s); mean ± standard error")
    print_two_column_table(results, ("NLL (moments)", "NLL (own density)"), 36, (18, 18), standard_error=True)


if __name__ == "__main__":
    main()
