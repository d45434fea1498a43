"""The pipeline sub-commands: generate, train, evaluate, uncertainty, sweep, demo."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from .data.degrade import DEGRADATIONS
from .data.synthetic import DEFAULT_FRAMES, QUICK_FRAMES, SyntheticConfig, generate
from .models import MODEL_NAMES, get_preset

#: epochs of ``demo --quick``: with 4, the quick world's MHA did not yet beat constant velocity (t_rel 46 %
#: against 45 %); with 6 it does (34.6 %; 35.0 % with 8, where DeepVO, too, beats it: 28.6 % against 48.2 %
#: with 6); the quick demo takes 100–210 s on 2 cores, by the machine's day (docs/vio.md)
QUICK_EPOCHS = 6
#: the demo's Optuna trials and posterior samples per prediction (the ``uncertainty`` command's defaults are
#: 15 and the paper's 30): the tuning is flat past its first trials (docs/vio.md), and 10 samples are what the
#: sweep uses, so the demo fits in 15 minutes on 2 cores
DEMO_TRIALS = 8
DEMO_SAMPLES = 10


def _common(p: argparse.ArgumentParser, data: bool = True) -> None:
    if data:
        p.add_argument("--data-root", default="vio_data/synthetic",
                       help="KITTI odometry tree (sequences/, poses/, raw/ or imus/); default: the synthetic world")
        p.add_argument("--imu", default="oxts", choices=["oxts", "mat"],
                       help="IMU source: raw OXTS drives (raw/…/oxts) or pre-synchronised imus/XX.mat")
    p.add_argument("--preset", default="tiny", choices=["tiny", "paper"], help="network sizes")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--out", default="vio_out", help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _models(text: str) -> tuple[str, ...]:
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [n for n in names if n not in MODEL_NAMES]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown model(s) {bad}; choose from {MODEL_NAMES}")
    return names


def _data(args):
    from .pipeline import Data

    return Data.load(args.data_root, args.preset, args.imu, progress=not args.quiet)


def cmd_generate(args) -> int:
    """``generate``: write the synthetic KITTI-format world."""
    frames = dict(QUICK_FRAMES if args.quick else DEFAULT_FRAMES)
    size = tuple(args.image_size) if args.image_size else get_preset(args.preset).image_size
    root = generate(args.out, SyntheticConfig(frames=frames, image_size=size, seed=args.seed), progress=not args.quiet)
    print(f"synthetic world in {root} ({sum(frames.values())} frames at {size[0]}×{size[1]})")
    return 0


def cmd_train(args) -> int:
    """``train``: train the models (DistributedDataParallel under ``torchrun``)."""
    from .distributed import init_from_env
    from .pipeline import run_train

    rank, world = init_from_env(args.device)  # under torchrun: DDP over `world` processes
    if world > 1 and rank == 0:
        print(f"DistributedDataParallel over {world} processes")
    data = _data(args)
    run_train(data, Path(args.out), args.preset, args.models, args.device, not args.no_resume, not args.quiet,
              nominal=args.nominal, epochs=args.epochs, lr=args.lr, batch_size=args.batch_size,
              time_budget=args.time_budget)
    print(f"checkpoints in {args.out}")
    return 0


def cmd_evaluate(args) -> int:
    """``evaluate``: the KITTI metrics of the checkpoints per degradation, as the paper's table."""
    from .evaluate import table_markdown
    from .pipeline import load_models, run_evaluate

    data = _data(args)
    models = load_models(Path(args.checkpoints), args.models, args.device)
    ev = run_evaluate(data, models, Path(args.out), tuple(args.degradations), args.device)
    print(table_markdown(ev))
    return 0


def _uncertainty_config(args, name: str):
    """Configuration ``name`` (``laplace_step.CONFIGURATIONS``) with the flags the user gave replacing fields."""
    from dataclasses import replace

    from .laplace_step import CONFIGURATIONS

    subset = [t for t in args.subset.split(",") if t] if args.subset else None
    flags = dict(structure=args.structure, trials=args.trials, samples=args.samples, tune_samples=args.tune_samples,
                 objective=args.objective, subset=subset)
    return replace(CONFIGURATIONS[name], **{k: v for k, v in flags.items() if v is not None})


def cmd_uncertainty(args) -> int:
    """``uncertainty``: fit, tune and evaluate one Laplace configuration of a checkpoint."""
    from .pipeline import run_uncertainty, uncertainty_markdown
    from .train import load_model

    data = _data(args)
    model = load_model(args.checkpoint, args.device)
    config = _uncertainty_config(args, args.config or ("main" if model.predicts_variance else "constant_noise"))
    report = run_uncertainty(data, model, Path(args.out), config, not args.quiet)
    print(uncertainty_markdown(report))
    return 0


def cmd_sweep(args) -> int:
    """``sweep``: the saved posteriors under every corruption at every severity (``sweep.json``, figures)."""
    from .sweep import load_runs, parse_sets, run_sweep, sweep_markdown, with_sweep_samples

    sets = parse_sets(args.set)
    if sets and not args.corruption:
        raise SystemExit("error: --set needs --corruption NAME (the corruption whose fields it replaces)")
    data = _data(args)
    checkpoints = Path(args.checkpoints)
    posteriors = Path(args.uncertainty) if args.uncertainty else checkpoints.parent / "uncertainty"
    runs = load_runs(checkpoints, posteriors, args.configs, args.device)
    if args.samples is None:
        runs = with_sweep_samples(runs)
    report = run_sweep(data, runs, Path(args.out), args.corruption, sets, samples=args.samples,
                       progress=not args.quiet)
    print(sweep_markdown(report))
    return 0


def cmd_demo(args) -> int:
    """``demo``: world, training, evaluation, both Laplace configurations, the reduced sweep and ``report.md``."""
    from dataclasses import replace

    import laplace_toolkit as lt

    from .pipeline import Data, run_evaluate, run_train, run_uncertainty, write_report
    from .sweep import DEMO_SWEEP, DEMO_SWEEP_SAMPLES, QUICK_SWEEP_SAMPLES, run_sweep
    from .train import load_model

    needed = {"mha_nll", "mha"}
    if not needed & set(args.models):
        raise SystemExit("error: the demo's uncertainty step needs an MHA model; add mha_nll or mha to --models")
    out = Path(args.out)
    timings = {}
    t = time.perf_counter()
    frames = dict(QUICK_FRAMES if args.quick else DEFAULT_FRAMES)
    root = Path(args.data_root) if args.data_root else out / ("synthetic_quick" if args.quick else "synthetic")
    print(f"[1/5] synthetic world → {root}")
    generate(root, SyntheticConfig(frames=frames, image_size=get_preset(args.preset).image_size, seed=args.seed),
             progress=not args.quiet)
    data = Data.load(root, args.preset, args.imu, progress=not args.quiet)
    timings["generate + load"] = time.perf_counter() - t
    t = time.perf_counter()
    paper = "mha" in args.models  # the paper's experiment: mha trained on nominal data only
    print(f"[2/5] training {', '.join(args.models)}" + (", and mha on nominal data only" if paper else ""))
    epochs = args.epochs or (QUICK_EPOCHS if args.quick else None)
    histories = run_train(data, out / "checkpoints", args.preset, args.models, args.device, True, not args.quiet,
                          epochs=epochs)
    if paper:
        histories.update(run_train(data, out / "checkpoints", args.preset, ("mha",), args.device, True,
                                   not args.quiet, nominal=True, epochs=epochs))
    timings["train"] = time.perf_counter() - t
    from .pipeline import load_models

    models = load_models(out / "checkpoints", args.models, args.device)
    t = time.perf_counter()
    print("[3/5] evaluating under", ", ".join(DEGRADATIONS))
    ev = run_evaluate(data, models, out, tuple(DEGRADATIONS), args.device)
    timings["evaluate"] = time.perf_counter() - t
    t = time.perf_counter()
    # every configuration in uncertainty/<name>/: the main one and the paper's experiment
    configs = [_uncertainty_config(args, n) for n in ("main", "paper")]
    configs = [c for c in configs if (out / "checkpoints" / f"{c.checkpoint}.pt").is_file()]
    if args.quick:
        configs = [replace(c, trials=4, samples=QUICK_SWEEP_SAMPLES, tune_samples=4) for c in configs]
    else:
        configs = [replace(c, trials=args.trials or DEMO_TRIALS, samples=args.samples or DEMO_SAMPLES)
                   for c in configs]
    folders = {c.name: f"uncertainty/{c.name}" for c in configs}
    print("[4/5] Laplace posteriors (" + ", ".join(f"{c.name}: {c.checkpoint}" for c in configs)
          + "): fit, tune, sample")
    reports, runs, nominal_items = {}, [], {}
    for config in configs:
        model = load_model(out / "checkpoints" / f"{config.checkpoint}.pt", args.device)
        items: dict = {}
        reports[config.name] = run_uncertainty(data, model, out / folders[config.name], config, not args.quiet, items)
        nominal_items[config.name] = items["nominal"]
        runs.append((config, model, lt.load_posterior(out / folders[config.name] / "posterior.pt", model)))
    timings["uncertainty"] = time.perf_counter() - t
    t = time.perf_counter()
    print("[5/5] severity sweep (reduced: " + ", ".join(f"{k} {v}" for k, v in DEMO_SWEEP.items()) + ")")
    sweep = run_sweep(data, runs, out / "sweep", severities=DEMO_SWEEP,
                      samples=QUICK_SWEEP_SAMPLES if args.quick else DEMO_SWEEP_SAMPLES,
                      progress=not args.quiet, nominal_items=nominal_items)
    timings["sweep"] = time.perf_counter() - t
    timings["total"] = sum(timings.values())
    path = write_report(out, ev, reports, timings, histories, args.preset, folders, sweep)
    (out / "timings.json").write_text(json.dumps(timings, indent=1))
    print(f"report: {path} ({timings['total']:.0f} s)")
    return 0


def _uncertainty_args(p) -> None:
    p.add_argument("--structure", choices=["diag", "kfac", "full"], help="posterior structure (default: the "
                   "configuration's, diag)")
    p.add_argument("--trials", type=int,
                   help="Optuna trials tuning N and τ (default 15; the paper configuration searches τ on a grid)")
    p.add_argument("--samples", type=int, help="posterior samples T for the predictions (default 30)")
    p.add_argument("--tune-samples", type=int, help="posterior samples per tuning trial (default 10)")
    p.add_argument("--objective", choices=["evidence", "evidence+nll", "nll", "crps", "calibration"],
                   help="tuning objective (default nll: Optuna on nominal held-out windows; evidence: no "
                        "validation data)")
    p.add_argument("--subset", help="comma-separated module names of the Bayesian part, e.g. "
                                    "fusion,project_visual,project_inertial (default: every parameter)")


def add_pipeline_commands(sub) -> None:
    """Add ``generate``, ``train``, ``evaluate``, ``uncertainty``, ``sweep`` and ``demo`` to the subparsers
    ``sub``."""
    p = sub.add_parser("generate", help="write the synthetic KITTI-format world")
    _common(p, data=False)
    p.set_defaults(out="vio_data/synthetic")
    p.add_argument("--quick", action="store_true", help="short sequences (for tests)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), help="default: the preset's")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("train", help="train the networks (checkpoints <out>/<model>.pt, resumable)")
    _common(p)
    p.set_defaults(out="vio_out/checkpoints")
    p.add_argument("--models", type=_models, default=MODEL_NAMES, help="comma-separated: deepvo,vinet,soft,mha,mha_nll")
    p.add_argument("--epochs", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--time-budget", type=float, help="seconds per model")
    p.add_argument("--no-resume", action="store_true", help="start afresh even if a checkpoint exists")
    p.add_argument("--nominal", action="store_true",
                   help="train on nominal data only (checkpoints <out>/<model>_nominal.pt; the paper's experiment)")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="t_rel / r_rel table under the degradation presets, trajectory figures")
    _common(p)
    p.add_argument("--checkpoints", default="vio_out/checkpoints")
    p.add_argument("--models", type=_models, default=MODEL_NAMES)
    p.add_argument("--degradations", nargs="+", default=list(DEGRADATIONS), choices=list(DEGRADATIONS))
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("uncertainty", help="Laplace posterior of a trained model: fit, tune, sample, figures")
    _common(p)
    p.set_defaults(out="vio_out/uncertainty")
    p.add_argument("--checkpoint", default="vio_out/checkpoints/mha_nll.pt")
    p.add_argument("--config", choices=["main", "paper", "constant_noise"],
                   help="the configuration the flags start from (default: main for mha_nll, constant_noise "
                        "otherwise; paper: the paper's experiment, for mha_nominal.pt)")
    _uncertainty_args(p)
    p.set_defaults(func=cmd_uncertainty)

    p = sub.add_parser("sweep", help="the saved posteriors under every corruption at several severities (no refit)")
    _common(p)
    p.set_defaults(out="vio_out/sweep")
    p.add_argument("--checkpoints", default="vio_out/checkpoints")
    p.add_argument("--uncertainty", help="folder of the uncertainty step's <config>/posterior.pt and "
                                         "uncertainty.json (default: CHECKPOINTS/../uncertainty)")
    p.add_argument("--configs", default="main,paper", type=lambda t: [x for x in t.split(",") if x],
                   help="comma-separated configurations to evaluate (default main,paper)")
    p.add_argument("--corruption", help="one corruption of data/degrade.py's SWEEP (default: all)")
    p.add_argument("--set", action="append", metavar="FIELD=VALUE",
                   help="with --corruption: evaluate it with this Degradation field set (repeatable)")
    p.add_argument("--samples", type=int, help="posterior samples per prediction, every configuration (default: "
                   "sweep.FULL_SWEEP_SAMPLES, the paper's experiment at T = 30, else the configuration's)")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("demo", help="everything on the synthetic world with the tiny preset; writes report.md")
    _common(p)
    p.set_defaults(data_root=None)
    p.add_argument("--quick", action="store_true", help="a small world and 6 epochs (100–210 s on 2 cores)")
    p.add_argument("--models", type=_models, default=MODEL_NAMES)
    p.add_argument("--epochs", type=int, help="default: the preset's")
    p.add_argument("--seed", type=int, default=0)
    _uncertainty_args(p)
    p.set_defaults(func=cmd_demo)
