"""The VIO demo's table over K training seeds: mean ± std of every cell, and which orderings hold.

    python benchmarks/bench_vio_seeds.py --seeds 3 --out vio_seeds

Generates (or re-uses) the synthetic world once, then per seed k trains every network with training seed k
and degraded training copies drawn with seed k, and evaluates them on the same test data (the test
corruptions are fixed, so the spread is the training's). Writes ``DIR/seed_k/`` per seed and prints the
table as Markdown, then, per degradation, whether MHA's mean t_rel is below each other network's by more
than one standard deviation of their difference over seeds. About 6–7 minutes per seed on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from examples.vio_mha.data.degrade import DEGRADATIONS  # noqa: E402
from examples.vio_mha.data.synthetic import DEFAULT_FRAMES, SyntheticConfig, generate  # noqa: E402
from examples.vio_mha.evaluate import evaluate_models  # noqa: E402
from examples.vio_mha.models import DISPLAY_NAMES, MODEL_NAMES, get_preset  # noqa: E402
from examples.vio_mha.pipeline import Data, load_models, run_train  # noqa: E402


def cell(values: list[float]) -> str:
    if len(values) < 2:
        return f"{values[0]:.2f}"
    return f"{statistics.mean(values):.2f} ± {statistics.stdev(values):.2f}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--out", default="vio_seeds")
    p.add_argument("--world-seed", type=int, default=0)
    p.add_argument("--epochs", type=int, help="default: the preset's")
    p.add_argument("--quick", action="store_true", help="the quick world (for tests; numbers mean nothing)")
    args = p.parse_args(argv)
    out = Path(args.out)
    preset = "tiny"
    frames = dict(DEFAULT_FRAMES)
    if args.quick:
        from examples.vio_mha.data.synthetic import QUICK_FRAMES

        frames = dict(QUICK_FRAMES)
    root = generate(out / "synthetic", SyntheticConfig(frames=frames, image_size=get_preset(preset).image_size,
                                                       seed=args.world_seed), progress=False)
    base = Data.load(root, preset, progress=False)
    cells: dict[str, dict[str, list[tuple[float, float]]]] = {}
    for seed in range(args.seeds):
        data = Data(base.train, base.val, base.test, base.motion, seed=seed)
        run_train(data, out / f"seed_{seed}" / "checkpoints", preset, MODEL_NAMES, progress=False, seed=seed,
                  epochs=args.epochs)
        models = load_models(out / f"seed_{seed}" / "checkpoints", MODEL_NAMES)
        ev = evaluate_models(models, data.test, data.motion)
        for kind, by_deg in ev.results.items():
            for deg, (_, pooled) in by_deg.items():
                cells.setdefault(kind, {}).setdefault(deg, []).append((pooled.t_rel, pooled.r_rel))
        print(f"seed {seed} done", flush=True)
    (out / "seeds.json").write_text(json.dumps(cells, indent=1))
    degs = list(DEGRADATIONS)
    print(f"\n{args.seeds} seeds, mean ± std (t_rel %, r_rel °/100 m)\n")
    print("| Model | " + " | ".join(f"{d.capitalize()} t_rel | {d.capitalize()} r_rel" for d in degs) + " |")
    print("|" + "---|" * (1 + 2 * len(degs)))
    for kind, by_deg in cells.items():
        row = [DISPLAY_NAMES.get(kind, kind)]
        for d in degs:
            if kind == "deepvo" and d == "inertial":
                row += ["N/A", "N/A"]
                continue
            row += [cell([v[0] for v in by_deg[d]]), cell([v[1] for v in by_deg[d]])]
        print("| " + " | ".join(row) + " |")
    print("\nMHA's t_rel below another network's by more than one std of the paired difference:\n")
    for d in degs:
        verdicts = []
        for kind in cells:
            if kind in ("mha", "constant velocity") or (kind == "deepvo" and d == "inertial"):
                continue
            diff = [o[0] - m[0] for o, m in zip(cells[kind][d], cells["mha"][d])]
            spread = statistics.stdev(diff) if len(diff) > 1 else float("nan")
            holds = statistics.mean(diff) > spread
            verdicts.append(f"{DISPLAY_NAMES.get(kind, kind)} {'yes' if holds else 'no'} "
                            f"({statistics.mean(diff):+.2f} ± {spread:.2f})")
        print(f"- {d}: " + "; ".join(verdicts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
