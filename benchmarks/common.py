"""Helpers shared by the benchmark scripts: medians over repeats, laplace-torch's marglik recipe, tables."""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Callable


def median_time(fn: Callable[[], object], repeats: int = 5, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` over ``repeats`` runs after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def laplace_torch_marglik(model, x, y, structure: str, steps: int = 100):
    """laplace-torch 0.5.1 fitted on ``(x, y)`` with its README recipe: Adam on the log marginal likelihood over
    prior precision and noise σ. Returns ``(la, σ²)``."""
    import torch
    from laplace import Laplace

    loader = torch.utils.data.DataLoader(torch.utils.data.TensorDataset(x, y), batch_size=len(x))
    la = Laplace(model, "regression", subset_of_weights="all", hessian_structure=structure)
    la.fit(loader)
    log_prior, log_sigma = torch.ones(1, requires_grad=True), torch.ones(1, requires_grad=True)
    opt = torch.optim.Adam([log_prior, log_sigma], lr=1e-1)
    for _ in range(steps):
        opt.zero_grad()
        (-la.log_marginal_likelihood(log_prior.exp(), log_sigma.exp())).backward()
        opt.step()
    return la, float(log_sigma.exp()) ** 2


def print_two_column_table(results: dict, headers: tuple[str, str], label_width: int, widths: tuple[int, int],
                           standard_error: bool = False) -> None:
    """Rows ``{label: [(a, b), …]}`` (one pair per seed or split) as ``mean ± spread`` columns; the spread is the
    standard deviation, or the standard error with ``standard_error``. A row whose first value is a string
    (a peer that is not installed) prints that string."""
    import math
    import statistics

    print(f"{'configuration':<{label_width}} {headers[0]:>{widths[0]}} {headers[1]:>{widths[1]}}")
    for label, vals in results.items():
        if isinstance(vals[0][0], str):
            print(f"{label:<{label_width}} {vals[0][0]}")
            continue
        cols = []
        for j in range(2):
            v = [r[j] for r in vals]
            spread = statistics.stdev(v) if len(v) > 1 else math.nan
            if standard_error:
                spread /= math.sqrt(len(v))
            cols.append(f"{statistics.mean(v):8.3f} ± {spread:5.3f}")
        print(f"{label:<{label_width}} {cols[0]:>{widths[0]}} {cols[1]:>{widths[1]}}")



def vio_demo(description: str, configs: list[str]) -> tuple[argparse.Namespace, object, list]:
    """Parse the arguments of a benchmark that reads a finished VIO demo (``--data-root``, ``--checkpoints``,
    ``--uncertainty``, default ``CHECKPOINTS/../uncertainty``, and ``--samples``), on 2 threads; returns
    ``(args, data, runs)``: the demo's world (``pipeline.Data``, tiny preset) and ``sweep.load_runs`` of
    ``configs`` — (configuration, model, posterior) each."""
    import torch

    from examples.vio_mha.pipeline import Data
    from examples.vio_mha.sweep import load_runs

    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--data-root", default="vio_out/synthetic")
    ap.add_argument("--checkpoints", default="vio_out/checkpoints")
    ap.add_argument("--uncertainty", default=None, help="default: CHECKPOINTS/../uncertainty")
    ap.add_argument("--samples", type=int, default=10)
    args = ap.parse_args()
    torch.set_num_threads(2)
    checkpoints = Path(args.checkpoints)
    data = Data.load(args.data_root, "tiny", progress=False)
    return args, data, load_runs(checkpoints, Path(args.uncertainty or checkpoints.parent / "uncertainty"), configs)
