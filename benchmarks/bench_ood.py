"""Uncertainty in and out of the training range: our configurations beside laplace-torch's.

laplace-torch's 1-D regression showcase: y = sin(x) + 0.3·ε on x ∈ [0, 8] (150 samples), an MLP 1-50-1
(tanh) trained by MSE, test NLL on x ∈ [0, 8] ("in") and x ∈ [8, 10] ("out"), several seeds.

Every method gets the same MAP network, trained on a random 80 % of the 150 samples (120); the other 30 are
the validation split of our NLL tuning (laplace-torch's marginal likelihood needs none).

Ours: the defaults and the main alternatives (structure, Fisher, predictive), each tuned by ``tune(post)`` (τ
and the noise by the evidence) and by ``tune(post, val)`` (the evidence plus the validation log likelihood),
and the paper's recipe (N, τ by validation NLL); ``prior='layer'`` rows learn one prior precision per layer by
the evidence (with validation data: the ratios between the layers by the evidence, the level by ``tune``).
laplace-torch: diag / kron / full GGN, prior precision and noise jointly by marginal likelihood (its README
recipe), GLM and MC predictives.

    python benchmarks/bench_ood.py --seeds 5 [--first-seed 0] [--no-peer]
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).parent))
from common import laplace_torch_marglik, print_two_column_table  # noqa: E402

import laplace_toolkit as lt  # noqa: E402

TRAIN_RANGE, OUT_RANGE = (0.0, 8.0), (8.0, 10.0)


def data(seed: int, n: int = 150, n_test: int = 500):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=g) * 8
    y = torch.sin(x) + 0.3 * torch.randn(n, 1, generator=g)
    x_in = torch.linspace(*TRAIN_RANGE, n_test)[:, None]
    x_out = torch.linspace(*OUT_RANGE, n_test)[:, None]
    noisy = lambda t: torch.sin(t) + 0.3 * torch.randn(t.shape, generator=g)  # noqa: E731
    return x, y, (x_in, noisy(x_in)), (x_out, noisy(x_out))


def train(x, y, seed: int, epochs: int = 1000) -> nn.Module:
    """The showcase's MAP network: 1-50-1 tanh (1-50-D for targets ``[n, D]``), full-batch Adam (lr 1e-2), MSE."""
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(1, 50), nn.Tanh(), nn.Linear(50, y.shape[1]))
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for _ in range(epochs):
        opt.zero_grad()
        nn.functional.mse_loss(model(x), y).backward()
        opt.step()
    return model


def nll(mean, var, y) -> float:
    return float(lt.metrics.gaussian_nll(mean, var, y))


#: our configurations: (label, fit_laplace keywords, predict method[, tune keywords]); each is tuned both ways
CONFIGS = [
    ("defaults", {}, None),
    ("defaults, prior='layer'", {}, None, {"prior": "layer"}),
    ("kfac exact glm, prior='layer'", {"structure": "kfac", "fisher": "exact"}, "glm", {"prior": "layer"}),
    ("full mc glm", {"structure": "full", "fisher": "mc"}, "glm"),
    ("kfac exact glm", {"structure": "kfac", "fisher": "exact"}, "glm"),
    ("kfac mc glm", {"structure": "kfac", "fisher": "mc"}, "glm"),
    ("full exact glm", {"structure": "full", "fisher": "exact"}, "glm"),
    ("diag mc mc (paper)", {"structure": "diag", "fisher": "mc"}, "mc"),
    ("diag exact glm", {"structure": "diag", "fisher": "exact"}, "glm"),
    ("defaults, cluster_loo", {}, None, {"objective": "cluster_loo"}),
]


def ours(model, x, y, val, tests, seed: int, configs=CONFIGS) -> dict[str, tuple[float, float]]:
    """Each configuration, tuned by ``tune(post)`` (evidence) and ``tune(post, val)`` → (NLL in, NLL out)."""
    out = {}
    for label, kw, method, *tune_kw in configs:
        for how, val_loader in (("tune(post)", None), ("tune(post, val)", [val])):
            if (tune_kw[0] if tune_kw else {}).get("objective") == "cluster_loo" and val_loader is not None:
                continue  # it scores the training data alone
            post = lt.fit_laplace(model, [(x, y)], progress=False, **kw)
            lt.tune(post, val_loader, method=method, seed=seed, progress=False, **(tune_kw[0] if tune_kw else {}))
            res = []
            for xt, yt in tests:
                p = post.predict(xt, n_samples=100, seed=seed, method=method)
                res.append(nll(p.mean, p.total_variance, yt))
            out[f"ours {label}, {how}"] = tuple(res)
    # a bound for every method that predicts with this MAP network's mean: the variance that minimises the
    # expected NLL at each test point, (mean − sin x)² + the true noise 0.09
    with torch.no_grad():
        out["oracle: MAP mean, variance (mean − truth)² + 0.09"] = tuple(
            nll(m, (m - torch.sin(xt)) ** 2 + 0.09, yt) for xt, yt in tests for m in [model(xt)])
    # the paper's recipe: N and τ by validation NLL alone (Optuna), diag MC
    post = lt.fit_laplace(model, [(x, y)], structure="diag", fisher="mc", progress=False)
    lt.tune(post, [val], objective="nll", method="mc", n_trials=30, seed=seed, progress=False)
    out["ours diag mc mc, N and tau by val NLL (paper)"] = tuple(
        nll(p.mean, p.total_variance, yt) for xt, yt in tests
        for p in [post.predict(xt, n_samples=100, seed=seed, method="mc")])
    return out


def laplace_torch(model, x, y, tests) -> dict[str, tuple[float, float]]:
    """laplace-torch 0.5.1: prior precision and σ by marginal likelihood, GLM and MC predictives."""
    try:
        import laplace  # noqa: F401
    except ImportError as err:
        return {"laplace-torch": (f"not installed ({err})",) * 2}
    out = {}
    for structure in ("diag", "kron", "full"):
        la, sigma2 = laplace_torch_marglik(model, x, y, structure)
        for pred_type, kwargs in (("glm", {}), ("nn", {"link_approx": "mc", "n_samples": 100})):
            res = []
            for xt, yt in tests:
                f_mu, f_var = la(xt, pred_type=pred_type, **kwargs)
                f_var = f_var.reshape(f_mu.shape) if f_var.dim() == f_mu.dim() else f_var.squeeze(-1)
                res.append(nll(f_mu.detach(), f_var.detach() + sigma2, yt))
            out[f"laplace-torch {structure} {pred_type} marglik"] = tuple(res)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=0, help="seeds first-seed … first-seed + seeds − 1")
    parser.add_argument("--no-peer", action="store_true", help="skip laplace-torch")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_default_dtype(torch.float32)
    results: dict[str, list[tuple[float, float]]] = {}
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        x, y, t_in, t_out = data(seed)
        train_idx, val_idx = lt.region_split(torch.rand(len(x), generator=torch.Generator().manual_seed(seed)), 0.2)
        xt, yt = x[train_idx], y[train_idx]
        model = train(xt, yt, seed)
        rows = ours(model, xt, yt, (x[val_idx], y[val_idx]), (t_in, t_out), seed)
        if not args.no_peer:
            rows.update(laplace_torch(model, xt, yt, (t_in, t_out)))
        for k, v in rows.items():
            results.setdefault(k, []).append(v)
        print(f"seed {seed} done", flush=True)
    print(f"\ntest NLL, mean ± std over {args.seeds} seeds (lower is better)")
    print_two_column_table(results, ("in range [0, 8]", "out of range [8, 10]"), 52, (18, 22))


if __name__ == "__main__":
    main()
