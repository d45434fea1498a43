"""A regressor that predicts its own noise: heteroscedastic Laplace against the homoscedastic posterior.

1-D data whose noise grows with |x|: ``y = sin(x) + σ(x)·ε``, ``σ(x) = 0.05 + 0.2·|x|``, x uniform on [−4, 4]
(400 training points), test NLL on 2,000 fresh points from the same range. Two MLPs of the same size
(1-50-50-out, tanh, Adam 2,000 full-batch steps): one trained by MSE with one output (its posterior has a
noise level learned by the evidence), one trained by the Gaussian NLL with a mean and a log-variance output
(``HeteroscedasticGaussianLikelihood``). Both: the library's defaults, ``tune(post)``. Also: Spearman
correlation of the predicted total std with the true noise std. Several seeds.

    python benchmarks/bench_heteroscedastic.py --seeds 5
"""

from __future__ import annotations

import argparse
import statistics

import torch
from scipy import stats
from torch import nn

import laplace_toolkit as lt


def noise_std(x: torch.Tensor) -> torch.Tensor:
    return 0.05 + 0.2 * x.abs()


def data(seed: int, n: int):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=g) * 8 - 4
    return x, torch.sin(x) + noise_std(x) * torch.randn(x.shape, generator=g)


def train(x, y, outputs: int, likelihood, seed: int, steps: int = 2000) -> nn.Module:
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(1, 50), nn.Tanh(), nn.Linear(50, 50), nn.Tanh(), nn.Linear(50, outputs))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(steps):
        opt.zero_grad()
        likelihood.loss(model(x), y).backward()
        opt.step()
    return model


def evaluate(post: lt.Posterior, x, y) -> tuple[float, float]:
    pred = post.predict(x)
    nll = float(lt.metrics.gaussian_nll(pred.mean, pred.total_variance, y))
    rho = float(stats.spearmanr(pred.std[:, 0].numpy(), noise_std(x)[:, 0].numpy())[0])
    return nll, rho


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(2)
    rows: dict[str, list[tuple[float, float]]] = {}
    for seed in range(args.seeds):
        x, y = data(seed, 400)
        xt, yt = data(1000 + seed, 2000)
        homo = lt.GaussianLikelihood()
        het = lt.HeteroscedasticGaussianLikelihood()
        for label, outputs, lik in (("homoscedastic (MSE-trained, learned noise level)", 1, homo),
                                    ("heteroscedastic (NLL-trained, mean + log-variance)", 2, het)):
            model = train(x, y, outputs, lik, seed)
            post = lt.fit_laplace(model, [(x, y)], likelihood=lik, progress=False)
            lt.tune(post)
            rows.setdefault(f"{label}, {post.structure}", []).append(evaluate(post, xt, yt))
        print(f"seed {seed} done", flush=True)
    print(f"\ntest NLL and Spearman(predicted std, true noise std), mean ± std over {args.seeds} seeds")
    for label, vals in rows.items():
        cols = []
        for j in range(2):
            v = [r[j] for r in vals]
            cols.append(f"{statistics.mean(v):7.3f} ± {statistics.stdev(v) if len(v) > 1 else 0:5.3f}")
        print(f"{label:<62} NLL {cols[0]}   Spearman {cols[1]}")


if __name__ == "__main__":
    main()
