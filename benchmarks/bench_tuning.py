"""Tuning: which Optuna sampler the validation study should use, by cost per trial and by best value.

    python benchmarks/bench_tuning.py [--seeds 3] [--trials 40] [--samplers default,gp,tpe]

For each workload (the speed table's MLP with a diagonal and a KFAC posterior, GLM and MC predictive, and
the LSTM + attention sequence regressor), ``tune(post, val, objective="nll", n_trials=40)`` runs with each
candidate sampler and seed from the same start. Printed per sampler: the best NLL against the best point
of a 15 × 15 grid over (log N, log τ) on the default ranges (the gap as a percentage of |grid best|; the
target is ≤ 2 %), the mean wall time of a trial, one validation predict (``post.predict_loader``) and one
objective evaluation (``ValidationEvaluator.evaluate``) — so that a trial's overhead over its evaluation,
the sampler's share, can be read off. Timings are medians in this one process; the ranking by value
does not depend on the machine.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from pathlib import Path

import numpy as np
import optuna
import torch

sys.path.insert(0, str(Path(__file__).parent))
import workloads as W  # noqa: E402
from common import median_time  # noqa: E402

import laplace_toolkit as lt  # noqa: E402
from laplace_toolkit.tuning import DEFAULT_PRIOR_RANGE, DEFAULT_SCALE_RANGE, ValidationEvaluator  # noqa: E402

SAMPLERS = {
    "default": lambda seed: None,
    "gp": lambda seed: optuna.samplers.GPSampler(seed=seed),
    "gp-deterministic": lambda seed: optuna.samplers.GPSampler(seed=seed, deterministic_objective=True),
    "gp-budget": lambda seed: _budget_gp(seed, 256, 4),
    "gp-budget-deterministic": lambda seed: _budget_gp(seed, 256, 4, True),
    "tpe": lambda seed: optuna.samplers.TPESampler(seed=seed),
    "tpe-multivariate": lambda seed: optuna.samplers.TPESampler(seed=seed, multivariate=True),
    "tpe-ei64": lambda seed: optuna.samplers.TPESampler(seed=seed, n_ei_candidates=64),
    "tpe-multivariate-ei64": lambda seed: optuna.samplers.TPESampler(seed=seed, multivariate=True, n_ei_candidates=64),
    "tpe-startup5": lambda seed: optuna.samplers.TPESampler(seed=seed, n_startup_trials=5),
    "tpe-multivariate-startup5": lambda seed: optuna.samplers.TPESampler(seed=seed, multivariate=True,
                                                                          n_startup_trials=5),
}


def _budget_gp(seed: int, preliminary: int, local: int, deterministic: bool = False):
    """Optuna's GPSampler with a smaller acquisition search (its private knobs: 2048 and 10 by default)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        s = optuna.samplers.GPSampler(seed=seed, deterministic_objective=deterministic)
    s._n_preliminary_samples, s._n_local_search = preliminary, local
    return s


def _train(model, batches, epochs: int, lr: float = 3e-3) -> None:
    """A short Adam run on the squared error, so that the posterior is around a trained network."""
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    for _ in range(epochs):
        for x, y in batches:
            opt.zero_grad()
            ((model(x) - y) ** 2).mean().backward()
            opt.step()


def workloads():
    """(name, posterior, validation batches, method): trained networks, validation data from the true
    function on fresh inputs, in the training range and 1.5× beyond it (where N and τ matter most)."""
    torch.manual_seed(0)
    model, loader, _ = W.mlp_workload()
    g = torch.Generator().manual_seed(0)
    Wtrue = torch.randn(16, 6, generator=g)  # the first draw of mlp_workload's generator: its true function
    _train(model, loader, epochs=30)
    gv = torch.Generator().manual_seed(2)
    for spread, where in ((1.0, "in range"), (1.5, "1.5× beyond")):
        Xv = spread * torch.randn(2048, 16, generator=gv)
        Yv = torch.sin(Xv @ Wtrue) + 0.1 * torch.randn(2048, 6, generator=gv)
        val = [(Xv[i:i + 256], Yv[i:i + 256]) for i in range(0, 2048, 256)]
        for structure in ("diag", "kfac"):
            post = lt.fit_laplace(model, loader, structure=structure, progress=False)
            yield f"MLP {structure}, GLM, validation {where}", post, val, "glm"
        yield f"MLP diag, MC (T = 30), validation {where}", lt.fit_laplace(model, loader, structure="diag",
                                                                         progress=False), val, "mc"
    smodel, sloader = W.seq_workload()
    _train(smodel, sloader, epochs=20)
    Xs = torch.randn(128, 10, 6, generator=gv)
    Ys = torch.cumsum(Xs, 1) * 0.1 + 0.05 * torch.randn(128, 10, 6, generator=gv)
    sval = [(Xs[i:i + 32], Ys[i:i + 32]) for i in range(0, 128, 32)]
    yield "LSTM + attention, KFAC, GLM", lt.fit_laplace(smodel, sloader, progress=False), sval, "glm"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--samplers", default=",".join(SAMPLERS))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--only", default="", help="workloads whose name contains this")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    names = args.samplers.split(",")
    for label, post, val, method in workloads():
        if args.only not in label:
            continue
        start = (post.scale, post.prior_precision)
        ev = ValidationEvaluator(post, val, n_samples=30, seed=0, method=method)
        grid = [(n, t) for n in np.logspace(*map(math.log10, DEFAULT_SCALE_RANGE), 15)
                for t in np.logspace(*map(math.log10, DEFAULT_PRIOR_RANGE), 15)]
        best_grid = min(v for v in (ev.evaluate(float(n), float(t)) for n, t in grid) if math.isfinite(v))
        t_eval = median_time(lambda: ev.evaluate(*start))
        t_pred = median_time(lambda: post.predict_loader(val, method=method))
        print(f"\n{label}: grid best {best_grid:.4f}; one validation predict {t_pred * 1e3:.1f} ms, "
              f"one objective evaluation {t_eval * 1e3:.1f} ms")
        print(f"  {'sampler':<18} {'best NLL (per seed)':<30} {'gap to grid':>11} {'ms / trial':>10} "
              f"{'trial / predict':>15}")
        for name in names:
            values, per_trial = [], []
            for seed in range(args.seeds):
                post.scale, post.prior_precision = start
                res = lt.tune(post, val, objective="nll", n_trials=args.trials, seed=seed, method=method,
                              sampler=SAMPLERS[name](seed), progress=False)
                values.append(res.value)
                per_trial.append(statistics.mean(t.duration.total_seconds() for t in res.study.trials))
            post.scale, post.prior_precision = start
            gap = max((v - best_grid) / abs(best_grid) * 100 for v in values)
            trial = statistics.median(per_trial)
            print(f"  {name:<18} {' '.join(f'{v:.4f}' for v in values):<30} {gap:10.2f}% {trial * 1e3:10.1f} "
                  f"{trial / t_pred:14.2f}×")


if __name__ == "__main__":
    main()
