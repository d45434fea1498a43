"""Tuning benchmark: one trial against one ``predict`` over the same validation set.

    python benchmarks/bench_tuning.py [--repeats 7]

Workload: the core benchmark's MLP (16→256→256→6, tanh) with a diagonal MC-Fisher posterior and a
2,048-point validation set in 8 batches; T = 30. A trial is
``ValidationEvaluator.evaluate(N, τ)`` (re-scaled fixed noise, one pass, the NLL); the floor is
``post.predict_loader`` over the same batches. Both are medians; the ratio is from this one run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from bench_core import mlp_workload  # noqa: E402
from common import median_time  # noqa: E402

import laplace_toolkit as lt  # noqa: E402
from laplace_toolkit.tuning import ValidationEvaluator  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    model, loader, Xt = mlp_workload()
    with torch.no_grad():
        Yt = model(Xt) + 0.1 * torch.randn(Xt.shape[0], 6)
    val = [(Xt[i:i + 256], Yt[i:i + 256]) for i in range(0, 2048, 256)]
    for structure in ("diag", "kfac"):
        post = lt.fit_laplace(model, loader, structure=structure, progress=False)
        for method in ("mc", "glm"):
            ev = ValidationEvaluator(post, val, n_samples=30, seed=0, method=method)
            t_pred = median_time(lambda: post.predict_loader(val, n_samples=30, method=method), args.repeats)
            t_trial = median_time(lambda: ev.evaluate(123.0, 4.5), args.repeats)
            print(f"{structure}, {method}: one trial {t_trial * 1e3:.1f} ms, one predict over the validation set "
                  f"{t_pred * 1e3:.1f} ms: {t_trial / t_pred:.2f}× (target ≤ 1.2×)")


if __name__ == "__main__":
    main()
