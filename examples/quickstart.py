"""One-minute tour: a 1-D regression with a gap, a small MLP, its Laplace posterior, tuning, two PNGs.

    python examples/quickstart.py [--out quickstart.png] [--landscape quickstart_tuning.png]

Trains ``1 → 50 → 50 → 1`` (tanh) on ``sin(x) + noise`` for x in [0, 3] ∪ [5, 8], fits a KFAC posterior
over the last layer (with one output, its Kronecker factors are the exact last-layer Laplace),
predicts with T = 30 samples and plots mean ± 2σ over [-3, 11]. With the default N and τ the
uncertainty grows in the gap and outside the data. Then N and τ are tuned with Optuna on a validation
split from the *same* regions: the validation NLL drops, and the posterior collapses onto the noise
level — in-range NLL rewards sharpness and never sees the gap (the second panel shows it).
"""

from __future__ import annotations

import argparse
import time
from collections import OrderedDict
from pathlib import Path

import matplotlib.pyplot as plt  # noqa: E402
import torch
from torch import nn

import laplace_toolkit as lt
from laplace_toolkit.plots import plot_band, plot_tuning_landscape


def make_data(n: int = 300, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.cat([torch.rand(n // 2, 1, generator=g) * 3, torch.rand(n - n // 2, 1, generator=g) * 3 + 5])
    y = torch.sin(x) + 0.1 * torch.randn(x.shape, generator=g)
    return x, y


def split_validation(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """``(x_train, y_train, x_val, y_val)``: every fourth point, from the same regions, for tuning."""
    is_val = torch.arange(len(x)) % 4 == 1
    return x[~is_val], y[~is_val], x[is_val], y[is_val]


def train(x: torch.Tensor, y: torch.Tensor, epochs: int = 1500, seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    model = nn.Sequential(OrderedDict(
        fc1=nn.Linear(1, 50), act1=nn.Tanh(), fc2=nn.Linear(50, 50), act2=nn.Tanh(), head=nn.Linear(50, 1)))
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    lik = lt.GaussianLikelihood(1.0)
    for _ in range(epochs):
        opt.zero_grad()
        lik.loss(model(x), y).backward()
        opt.step()
    return model


def loader(x: torch.Tensor, y: torch.Tensor, batch: int = 64) -> list:
    return [(x[i:i + batch], y[i:i + batch]) for i in range(0, len(x), batch)]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("quickstart.png"), help="band figure (PNG)")
    ap.add_argument("--landscape", type=Path, default=Path("quickstart_tuning.png"),
                    help="tuning landscape figure (PNG)")
    ap.add_argument("--trials", type=int, default=40, help="Optuna trials for N and tau")
    args = ap.parse_args(argv)
    start = time.perf_counter()
    x, y, xv, yv = split_validation(*make_data(400))
    model = train(x, y)
    post = lt.fit_laplace(model, loader(x, y), structure="kfac", subset="head", progress=False)
    grid = torch.linspace(-3, 11, 400)[:, None]
    g = grid[:, 0]
    regions = {"data": ((g > 0.2) & (g < 2.8)) | ((g > 5.2) & (g < 7.8)), "gap": (g > 3.5) & (g < 4.5),
               "outside": (g < -1.5) | (g > 9.5)}
    default = post.predict(grid, n_samples=30, seed=0)
    result = lt.tune(post, loader(xv, yv), n_trials=args.trials, objective="nll", progress=False)
    tuned = post.predict(grid, n_samples=30, seed=0)
    print(f"validation NLL at the defaults (N={len(x)}, tau=1): {result.initial_value:.3f}; "
          f"tuned (N={result.scale:.3g}, tau={result.prior_precision:.3g}): {result.value:.3f}")
    report = {"nll_default": result.initial_value, "nll_tuned": result.value}
    for label, pred in (("default", default), ("tuned", tuned)):
        std = pred.std[:, 0]
        for r, mask in regions.items():
            report[f"std_{r}_{label}"] = std[mask].mean().item()
        print(f"{label:>8}: mean predictive std  data {report[f'std_data_{label}']:.3f}  "
              f"gap {report[f'std_gap_{label}']:.3f}  outside {report[f'std_outside_{label}']:.3f}")
    fig, axes = plt.subplots(1, 2, figsize=(13, 4), sharey=True)
    for ax, pred, title in ((axes[0], default, f"defaults: N = {len(x)}, τ = 1"),
                            (axes[1], tuned, f"tuned on validation NLL: N = {result.scale:.3g}, "
                                             f"τ = {result.prior_precision:.3g}")):
        plot_band(g, pred.mean[:, 0], pred.std[:, 0], x_train=x[:, 0], y_train=y[:, 0], truth=torch.sin(g),
                  title=title, ax=ax)
    axes[1].set_ylim(-4, 4)
    fig.suptitle("Last-layer KFAC Laplace posterior, predictive mean ± 2σ")
    fig.tight_layout()
    fig.savefig(args.out, dpi=120, bbox_inches="tight")
    plot_tuning_landscape(result.study).savefig(args.landscape, dpi=120, bbox_inches="tight")
    print(f"wrote {args.out} and {args.landscape}  ({time.perf_counter() - start:.1f} s)")
    return report


if __name__ == "__main__":
    main()
