"""One-minute tour: a 1-D regression with a gap, a small MLP, its Laplace posterior, a PNG.

    python examples/quickstart.py [--out quickstart.png]

Trains ``1 → 50 → 50 → 1`` (tanh) on ``sin(x) + noise`` for x in [0, 3] ∪ [5, 8], fits a KFAC posterior
over the last layer (with one output, its Kronecker factors are the exact last-layer Laplace),
predicts with T = 30 samples and plots mean ± 2σ over [-3, 11]: the uncertainty grows in the gap and
outside the data.
"""

from __future__ import annotations

import argparse
import time
from collections import OrderedDict
from pathlib import Path

import torch
from torch import nn

import laplace_toolkit as lt
from laplace_toolkit.plots import plot_band


def make_data(n: int = 300, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.cat([torch.rand(n // 2, 1, generator=g) * 3, torch.rand(n - n // 2, 1, generator=g) * 3 + 5])
    y = torch.sin(x) + 0.1 * torch.randn(x.shape, generator=g)
    return x, y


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
    ap.add_argument("--out", type=Path, default=Path("quickstart.png"))
    args = ap.parse_args(argv)
    start = time.perf_counter()
    x, y = make_data()
    model = train(x, y)
    post = lt.fit_laplace(model, loader(x, y), structure="kfac", subset="head", progress=False)
    grid = torch.linspace(-3, 11, 400)[:, None]
    pred = post.predict(grid, n_samples=30, seed=0)
    std = pred.std[:, 0]
    g = grid[:, 0]
    inside = ((g > 0.2) & (g < 2.8)) | ((g > 5.2) & (g < 7.8))
    gap = (g > 3.5) & (g < 4.5)
    outside = (g < -1.5) | (g > 9.5)
    report = {"std_data": std[inside].mean().item(), "std_gap": std[gap].mean().item(),
              "std_outside": std[outside].mean().item()}
    print(f"posterior: {post}")
    print("mean predictive std  data: {std_data:.3f}  gap: {std_gap:.3f}  outside: {std_outside:.3f}"
          .format(**report))
    fig = plot_band(grid[:, 0], pred.mean[:, 0], std, x_train=x[:, 0], y_train=y[:, 0],
                    truth=torch.sin(grid[:, 0]), title="Last-layer KFAC Laplace posterior, mean ± 2σ")
    fig.savefig(args.out, dpi=120, bbox_inches="tight")
    print(f"wrote {args.out}  ({time.perf_counter() - start:.1f} s)")
    return report


if __name__ == "__main__":
    main()
