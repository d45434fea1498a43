"""One-minute tour: a 1-D regression with a gap, a small MLP, its Laplace posterior, tuning, two PNGs.

    python examples/quickstart.py [--out quickstart.png] [--landscape quickstart_tuning.png]

Trains ``1 → 50 → 50 → 1`` (tanh) on ``sin(x) + noise`` for x in [0, 3] ∪ [5, 8] and fits the library's
default posterior over every parameter (``structure="auto"``: dense for this 2,701-parameter model, the MC
Fisher, the linearised predictive). ``lt.tune(post, val_loader)`` then learns the prior precision τ and the
noise level σ² from the evidence of the training data plus the likelihood of a validation split from the
*same* regions: the band stays tight on the data and grows in the gap and outside. The third panel is the
paper's recipe for contrast (diagonal MC posterior, N and τ by validation NLL alone), which the in-range split
collapses onto the noise level. The second figure is the evidence landscape over (τ, σ²).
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
from laplace_toolkit.plots import plot_band, plot_evidence_landscape


def make_data(n: int = 300, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``x`` ``[n, 1]`` uniform on [0, 3] ∪ [5, 8] (half each) and ``y = sin(x) + 0.1·ε`` ``[n, 1]``."""
    g = torch.Generator().manual_seed(seed)
    x = torch.cat([torch.rand(n // 2, 1, generator=g) * 3, torch.rand(n - n // 2, 1, generator=g) * 3 + 5])
    y = torch.sin(x) + 0.1 * torch.randn(x.shape, generator=g)
    return x, y


def split_validation(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """``(x_train, y_train, x_val, y_val)``: every fourth point, from the same regions, for tuning."""
    is_val = torch.arange(len(x)) % 4 == 1
    return x[~is_val], y[~is_val], x[is_val], y[is_val]


def train(x: torch.Tensor, y: torch.Tensor, epochs: int = 1500, seed: int = 0) -> nn.Module:
    """The ``1 → 50 → 50 → 1`` tanh MLP trained full-batch by Adam on the Gaussian loss (the MAP the posterior
    is fitted around)."""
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
    """``(x, y)`` in batches of ``batch``: any iterable of ``(inputs, targets)`` is a loader to the library."""
    return [(x[i:i + batch], y[i:i + batch]) for i in range(0, len(x), batch)]


def test_nll(post: lt.Posterior, x: torch.Tensor, y: torch.Tensor, method: str | None = None) -> float:
    """Mean Gaussian NLL of ``y`` under the predictive ``N(mean, total_variance)`` at ``x``."""
    pred = post.predict(x, method=method)
    return float(lt.metrics.gaussian_nll(pred.mean, pred.total_variance, y))


def grid_best_nll(post: lt.Posterior, x: torch.Tensor, y: torch.Tensor, points: int = 15) -> float:
    """The best in-range test NLL over a log grid of (N, τ), 1e-4 … 1e10 each (σ² as tuned)."""
    from laplace_toolkit.tuning import ValidationEvaluator

    ev = ValidationEvaluator(post, [(x, y)])
    grid = torch.logspace(-4, 10, points).tolist()
    return min(ev.evaluate(n, t) for n in grid for t in grid)


def main(argv: list[str] | None = None) -> dict:
    """Train, fit, tune, draw both figures; returns the test NLLs and each panel's mean predictive std per region."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("quickstart.png"), help="band figure (PNG)")
    ap.add_argument("--landscape", type=Path, default=Path("quickstart_tuning.png"),
                    help="evidence landscape figure (PNG)")
    ap.add_argument("--trials", type=int, default=40, help="Optuna trials of the paper's recipe")
    args = ap.parse_args(argv)
    start = time.perf_counter()
    x, y, xv, yv = split_validation(*make_data(400))
    x_test, y_test = make_data(400, seed=1)  # fresh points from the training regions
    model = train(x, y)
    post = lt.fit_laplace(model, loader(x, y), progress=False)
    grid = torch.linspace(-3, 11, 400)[:, None]
    g = grid[:, 0]
    regions = {"data": ((g > 0.2) & (g < 2.8)) | ((g > 5.2) & (g < 7.8)), "gap": (g > 3.5) & (g < 4.5),
               "outside": (g < -1.5) | (g > 9.5)}
    untuned = post.predict(grid)
    result = lt.tune(post, loader(xv, yv))
    tuned = post.predict(grid)
    paper = lt.fit_laplace(model, loader(x, y), structure="diag", fisher="mc", progress=False)
    lt.tune(paper, loader(xv, yv), objective="nll", method="mc", n_trials=args.trials, progress=False)
    paper_pred = paper.predict(grid, method="mc")
    report = {"nll_test": test_nll(post, x_test, y_test), "nll_grid_best": grid_best_nll(post, x_test, y_test),
              "nll_test_paper": test_nll(paper, x_test, y_test, "mc")}
    print(f"{post.structure} posterior, {post.num_params} parameters; tune(post, val): "
          f"tau={result.prior_precision:.3g}, noise variance={result.noise_scale:.3g} (truth 0.01)")
    print(f"in-range test NLL: tuned {report['nll_test']:.3f}; best of a 15x15 (N, tau) grid "
          f"{report['nll_grid_best']:.3f}; paper's recipe {report['nll_test_paper']:.3f}")
    for label, pred in (("untuned", untuned), ("tuned", tuned), ("paper", paper_pred)):
        std = pred.std[:, 0]
        for r, mask in regions.items():
            report[f"std_{r}_{label}"] = std[mask].mean().item()
        print(f"{label:>8}: mean predictive std  data {report[f'std_data_{label}']:.3f}  "
              f"gap {report[f'std_gap_{label}']:.3f}  outside {report[f'std_outside_{label}']:.3f}")
    fig, axes = plt.subplots(1, 3, figsize=(18, 4), sharey=True)
    panels = ((untuned, "defaults, untuned: τ = 1, σ² from the residuals"),
              (tuned, f"lt.tune(post, val): τ = {result.prior_precision:.3g}, σ² = {result.noise_scale:.3g}"),
              (paper_pred, f"paper's recipe (diag, N and τ by val NLL): N = {paper.scale:.3g}, "
                           f"τ = {paper.prior_precision:.3g}"))
    for ax, (pred, title) in zip(axes, panels):
        plot_band(g, pred.mean[:, 0], pred.std[:, 0], x_train=x[:, 0], y_train=y[:, 0], truth=torch.sin(g),
                  title=title, ax=ax)
    axes[0].set_ylim(-4, 4)
    fig.suptitle(f"Laplace posterior ({post.structure}, all {post.num_params} parameters), "
                 "predictive mean ± 2σ")
    fig.tight_layout()
    fig.savefig(args.out, dpi=120, bbox_inches="tight")
    plot_evidence_landscape(post).savefig(args.landscape, dpi=120, bbox_inches="tight")
    print(f"wrote {args.out} and {args.landscape}  ({time.perf_counter() - start:.1f} s)")
    return report


if __name__ == "__main__":
    main()
