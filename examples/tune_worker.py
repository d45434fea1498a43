"""One worker of a shared tuning study: run several of these at once on one storage.

    python examples/tune_worker.py --storage sqlite:///tune.db --study quickstart --trials 10 --seed 1 &
    python examples/tune_worker.py --storage sqlite:///tune.db --study quickstart --trials 10 --seed 2 &
    wait

Each worker rebuilds the quickstart's posterior (deterministic: same data, same training) and adds
``--trials`` trials to the study; Optuna's storage hands out trial numbers, so the workers never
collide. Across machines, use a server URL such as ``postgresql://user:password@host/db``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import quickstart as q  # noqa: E402

import laplace_toolkit as lt  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    """One worker: adds ``--trials`` trials of the quickstart's study to the shared ``--storage``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--storage", required=True, help="Optuna storage URL, e.g. sqlite:///tune.db")
    ap.add_argument("--study", default="quickstart", help="study name inside the storage")
    ap.add_argument("--trials", type=int, default=10, help="trials this worker adds")
    ap.add_argument("--seed", type=int, default=0, help="sampler seed of this worker (differ per worker)")
    args = ap.parse_args(argv)
    x, y, xv, yv = q.split_validation(*q.make_data(400))
    model = q.train(x, y)
    post = lt.fit_laplace(model, q.loader(x, y), structure="kfac", subset="head", progress=False)
    r = lt.tune(post, q.loader(xv, yv), objective="nll", n_trials=args.trials, storage=args.storage,
                study_name=args.study, seed=args.seed, progress=False)
    print(f"worker seed {args.seed}: study has {len(r.study.trials)} trials; best NLL {r.value:.4f} at "
          f"N={r.scale:.3g}, tau={r.prior_precision:.3g}")


if __name__ == "__main__":
    main()
