"""Each output's noise learned by the evidence against the ratios fixed at the MAP residuals.

Two outputs of one input with very different noise: y₁ = sin(x) + 0.05·ε₁, y₂ = cos(x) + 0.5·ε₂ on x ∈ [0, 8]
(160 training points), an MLP 1-50-2 (tanh) trained by MSE as ``bench_ood.py`` trains its own; test NLL per
output on 500 fresh points of the same range, and the learned noise standard deviations against the truth,
mean ± std over the seeds.

- "shared": the defaults, ``fit_laplace(model, train)`` (the ratios between the outputs' noise from the MAP
  residuals) and ``tune(post)`` (τ and the common level σ² by the evidence);
- "per output": ``fit_laplace(model, train, output_noise=True)`` and ``tune(post, noise="output")`` (τ and each
  output's σ_d² by the evidence);
- the same two from ``likelihood=GaussianLikelihood()`` (unit ratios, as a user who does not know them passes).

    python benchmarks/bench_output_noise.py --seeds 5
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from bench_ood import train  # noqa: E402
from common import print_two_column_table  # noqa: E402

import laplace_toolkit as lt  # noqa: E402

NOISE = (0.05, 0.5)
#: (label, fit_laplace keywords, tune keywords)
CONFIGS = [("shared", {}, {}), ("per output", {"output_noise": True}, {"noise": "output"})]


def data(seed: int, n: int = 160, n_test: int = 500):
    g = torch.Generator().manual_seed(seed)

    def draw(x):
        clean = torch.cat([torch.sin(x), torch.cos(x)], 1)
        return clean + torch.randn(clean.shape, generator=g) * torch.tensor(NOISE)
    x = torch.rand(n, 1, generator=g) * 8
    xt = torch.rand(n_test, 1, generator=g) * 8
    return x, draw(x), xt, draw(xt)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)  # small eigendecompositions: two threads on a loaded machine cost 100× one
    nll: dict[str, list[tuple[float, float]]] = {}
    sd: dict[str, list[tuple[float, float]]] = {}
    for seed in range(args.seeds):
        x, y, xt, yt = data(seed)
        model = train(x, y, seed)
        for structure, (label, fit_kw, tune_kw), unit in itertools.product(("auto", "kfac"), CONFIGS, (False, True)):
            like = {"likelihood": lt.GaussianLikelihood()} if unit else {}
            post = lt.fit_laplace(model, [(x, y)], structure=structure, progress=False, **fit_kw, **like)
            lt.tune(post, **tune_kw)
            p = post.predict(xt)
            per = lt.metrics.gaussian_nll(p.mean, p.total_variance, yt, per_dim=True)
            key = f"{label}, {structure} ({post.structure})" + (", unit ratios" if unit else "")
            nll.setdefault(key, []).append((float(per[0]), float(per[1])))
            sd.setdefault(key, []).append(tuple(post.noise_variance.sqrt().tolist()))
        print(f"seed {seed} done", flush=True)
    print(f"\ntest NLL per output, mean ± std over {args.seeds} seeds (lower is better)")
    print_two_column_table(nll, ("y1 (sd 0.05)", "y2 (sd 0.5)"), 44, (16, 16))
    print("\nlearned noise standard deviation per output (truth 0.05 / 0.5)")
    print_two_column_table(sd, ("y1", "y2"), 44, (16, 16))


if __name__ == "__main__":
    main()
