"""Where ``tune(post)`` (no validation data) loses to ``tune(post, val)`` on an over-parameterised UCI network.

    python benchmarks/bench_tuning_gap.py [--splits 10] [--datasets housing concrete] [--width 100 --depth 2]
                                          [--noise-steps 0.25 0.5 0.75 1]

``--datasets`` also takes ``bench_uci.MORE_DATASETS`` (``auto``: UCI Auto MPG, ``carseats``); ``--prior-step 0``
scores ``tune(post)`` at the leave-one-out likelihood's maximum itself (``laplace_toolkit.loo_tuning.LOO_PRIOR_STEP``).

Per split of ``bench_uci.py``'s protocol, on the default posterior (low rank, exact Fisher, GLM predictive),
printed: the MAP's training residual σ² (the floor of ``"cluster_loo"``'s σ²); the (τ, σ²) and test NLL of
``tune(post)`` (its ``TuneResult.objective`` named) and of ``tune(post, val)``, each with ``seed=split`` as in
``bench_uci.py``; the test NLL of ``tune(post)``'s σ² with its τ (one for every layer: the layers' geometric mean
where ``tune(post)`` set them apart, the maximum's own at ``--prior-step 0``) multiplied by each of ``--tau-
factors``, and with its τ moved halfway (in log τ) to ``τ_max =
laplace_toolkit.tuning.largest_supported_prior(post)`` (``√(τ·τ_max)``, and the same only where it raises τ); with
``--noise-steps``, the test NLL of ``tune(post)``'s τ (its τ_l) with its σ² moved each fraction of the way (in log
σ²) toward the σ² that maximises its leave-one-out likelihood at that τ (the same points or clusters left out, the
same noise floor, a 400-point log grid over the noise box); and the **best fixed (τ, σ²) on the test split** over a
log grid (τ in [10⁻¹, 10⁴], σ² in [10⁻⁴, 1]), a bound that no criterion reaches without the test data, which says
how much of a gap is the hyperparameters' and which of τ and σ² is off. Then the means over the splits. The test
Jacobians are taken once per split (``lt.linearized``), so the grid costs one closed-form variance per point.
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
import bench_uci  # noqa: E402

import laplace_toolkit as lt  # noqa: E402
from laplace_toolkit.evidence import noise_range  # noqa: E402
from laplace_toolkit.leave_one_out import leave_one_out  # noqa: E402
from laplace_toolkit.linearized import glm_variance, linearise_chunks  # noqa: E402
from laplace_toolkit.loo_tuning import CLUSTER_FOLDS, largest_supported_prior  # noqa: E402

TAUS = torch.logspace(-1, 4, 41).tolist()
NOISES = torch.logspace(-4, 0, 33).tolist()


def loo_noise_at(post: lt.Posterior, objective: str, tau: float, floor: float) -> float:
    """The σ² that maximises the leave-one-out likelihood ``objective`` (``"loo"`` or ``"cluster_loo"``, as
    ``tune(post)`` chose) at prior precision ``tau``, on a 400-point log grid over the noise box (≥ ``floor``, the
    MAP's training residual σ², with clusters left out, as in ``tune(post)``)."""
    folds = min(CLUSTER_FOLDS, post.num_train) if objective == "cluster_loo" else None
    loo = leave_one_out(post, folds)
    low, high = noise_range(post)
    if folds is not None:
        low = min(high, max(low, floor))
    grid = torch.logspace(math.log10(low), math.log10(high), 400).tolist()
    values = torch.as_tensor(loo.log_likelihoods([tau] * len(grid), grid))
    return grid[int(values.argmax())]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    bench_uci.add_data_arguments(parser, splits=10, width=100, depth=2)
    parser.add_argument("--tau-factors", type=float, nargs="+", default=[1.5, 2.0, 3.0])
    parser.add_argument("--prior-step", type=float, default=None,
                        help="laplace_toolkit.loo_tuning.LOO_PRIOR_STEP for tune(post) (default: the library's; 0: the "
                             "likelihood's maximum itself)")
    parser.add_argument("--noise-steps", type=float, nargs="*", default=[],
                        help="fractions of the way (in log σ²) from tune(post)'s σ² to its leave-one-out likelihood's "
                             "σ² at tune(post)'s τ, each scored")
    args = parser.parse_args()
    if args.prior_step is not None:
        lt.loo_tuning.LOO_PRIOR_STEP = args.prior_step
    warnings.filterwarnings("ignore")
    torch.set_num_threads(2)
    for name in args.datasets:
        x_all, y_all = bench_uci.load(name)
        means: dict[str, list[float]] = {}
        chosen: list[str] = []
        print(f"\nUCI {name}, {args.depth} × {args.width} ReLU, low-rank posterior, GLM predictive; per split: "
              "(τ, σ²) → test NLL")
        for split in range(args.splits):
            x, y, xv, yv, xt, yt, ys = bench_uci.split_data(x_all, y_all, split)
            model = bench_uci.train(x, y, split, width=args.width, depth=args.depth)
            post = lt.fit_laplace(model, [(x, y)], progress=False)
            chunks = linearise_chunks(post, xt)
            with torch.no_grad():
                mean = model(xt)

            def test_nll(tau: float, s2: float) -> float:
                var = glm_variance(post, chunks, prior_precision=tau, noise_scale=s2) + post.noise_variance_at(s2)
                return bench_uci.scores(mean, var, yt, ys)[0]

            floor = post.residual_noise_scale()
            own = lt.tune(post, seed=split, progress=False)
            t_own, s_own = post.prior_precision, post.noise_scale  # τ: the layers' geometric mean where they differ
            chosen.append(own.objective)
            s_loo = loo_noise_at(post, own.objective, t_own, floor) if args.noise_steps else s_own

            def tuned_nll(s2: float) -> float:  # the posterior as tune(post) left it (its τ_l), at noise level s2
                post.noise_scale = s2
                pred = post.predict(xt)
                post.noise_scale = s_own
                return bench_uci.scores(pred.mean, pred.total_variance, yt, ys)[0]

            own_rows = {"tune(post)": tuned_nll(s_own),
                        **{f"tune(post), σ² {a:g} of the way to the LOO σ² at its τ":
                           tuned_nll(s_own ** (1 - a) * s_loo ** a) for a in args.noise_steps}}
            lt.tune(post, [(xv, yv)], seed=split, progress=False)
            t_val, s_val = post.prior_precision, post.noise_scale
            best = min((test_nll(t, s), t, s) for t in TAUS for s in NOISES)
            t_max = largest_supported_prior(post)
            halfway = math.sqrt(t_own * t_max)  # halfway, in log τ, to the largest τ the evidence supports
            row = {"tune(post)": own_rows.pop("tune(post)"), "tune(post, val)": test_nll(t_val, s_val),
                   **{f"tune(post), τ × {c:g}": test_nll(c * t_own, s_own) for c in args.tau_factors},
                   "tune(post), τ → √(τ·τ_max)": test_nll(halfway, s_own),
                   "tune(post), τ → max(τ, √(τ·τ_max))": test_nll(max(t_own, halfway), s_own),
                   **own_rows,
                   "best fixed (τ, σ²) on the test split": best[0]}
            for k, v in row.items():
                means.setdefault(k, []).append(v)
            print(f"  split {split}: residual σ² {floor:.2g} | tune(post) ({t_own:.3g}, {s_own:.2g}) → "
                  f"{row['tune(post)']:.3f} ({own.objective}) | tune(post, val) ({t_val:.3g}, {s_val:.2g}) → "
                  f"{row['tune(post, val)']:.3f} | τ_max {t_max:.3g} "
                  f"| best ({best[1]:.3g}, {best[2]:.2g}) → {best[0]:.3f}", flush=True)
        counts = ", ".join(f"{k} on {chosen.count(k)}" for k in sorted(set(chosen)))
        print(f"  mean test NLL over {args.splits} splits (tune(post) chose {counts}):")
        for k, v in means.items():
            print(f"    {k:<56} {sum(v) / len(v):.3f}")


if __name__ == "__main__":
    main()
