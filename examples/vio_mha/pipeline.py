"""The showcase's steps as functions (the CLI and the demo both call these): train, evaluate, uncertainty, report."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

import laplace_toolkit as lt

from .data.degrade import DEGRADATIONS
from .data.synthetic import TEST_SEQUENCES, TRAIN_SEQUENCES
from .distributed import rank_world
from .evaluate import Evaluation, evaluate_models, seed_for, table_markdown, write_tables
from .models import MODEL_NAMES, get_preset
from .plots import plot_calibration, plot_error_boxes, plot_training, plot_trajectories, plot_uncertain_trajectory
from .train import eval_loader, get_train_config, load_model, load_split, split_validation, train_model
from .uncertainty import ChainLoader, SequenceUncertainty, sampled_relative, summarise

POSE_LABELS = ("tx", "ty", "tz", "rx (pitch)", "ry (yaw)", "rz (roll)")


@dataclass
class Data:
    """Training, validation and test sequences in memory, and the mean training motion."""

    train: dict
    val: dict
    test: dict
    motion: torch.Tensor

    @staticmethod
    def load(root, preset: str, imu: str = "oxts", train_sequences=TRAIN_SEQUENCES, test_sequences=TEST_SEQUENCES,
             progress: bool = True) -> "Data":
        size = get_preset(preset).image_size
        seq_dir = Path(root) / "sequences"
        available = {p.name for p in seq_dir.iterdir()} if seq_dir.is_dir() else set()
        missing = [s for s in (*train_sequences, *test_sequences) if s not in available]
        if missing:
            raise ValueError(f"{root}: sequences {missing} not found (have {sorted(available)})")
        train, val = split_validation(load_split(root, train_sequences, size, imu, progress))
        test = load_split(root, test_sequences, size, imu, progress)
        motion = torch.cat([d.targets for d in train.values()]).mean(0)
        return Data(train, val, test, motion)


def save_figure(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def run_train(data: Data, out: Path, preset: str = "tiny", models=MODEL_NAMES, device: str = "cpu",
              resume: bool = True, progress: bool = True, **overrides) -> dict[str, dict]:
    """Train every network in ``models``; checkpoints ``out/<kind>.pt``; returns the histories."""
    histories = {}
    config = get_train_config(preset, **overrides)
    for kind in models:
        t0 = time.perf_counter()
        _, history = train_model(kind, data.train, data.val, preset, config, out / f"{kind}.pt", resume, device,
                                 progress)
        histories[kind] = history
        if progress and rank_world()[0] == 0:
            print(f"  {kind:<7} {len(history['train'])} epochs, best validation loss {history['best_val']:.4f} "
                  f"(epoch {history['best_epoch'] + 1}), {time.perf_counter() - t0:.0f} s")
    if rank_world()[0] == 0:
        save_figure(plot_training(histories), out / "training.png")
    return histories


def load_models(checkpoints: Path, models=MODEL_NAMES, device: str = "cpu") -> dict:
    found = {k: checkpoints / f"{k}.pt" for k in models if (checkpoints / f"{k}.pt").is_file()}
    if not found:
        raise ValueError(f"{checkpoints}: no checkpoint (<model>.pt); run the train step first")
    return {k: load_model(p, device) for k, p in found.items()}


def run_evaluate(data: Data, models: dict, out: Path, degradations=tuple(DEGRADATIONS), device: str = "cpu"
                 ) -> Evaluation:
    """The comparison table (Markdown, CSV, JSON) and the trajectory figures of every test sequence."""
    ev = evaluate_models(models, data.test, data.motion, degradations, device=device)
    write_tables(ev, out)
    degraded = "vision" if "vision" in degradations else degradations[-1]
    for name in data.test:
        save_figure(plot_trajectories(ev.trajectories, ev.ground_truth, name, ("nominal", degraded)),
                    out / f"trajectories_{name}.png")
    return ev


@dataclass
class UncertaintyConfig:
    """Laplace settings: the paper's diagonal MC Fisher, N and τ tuned by validation NLL, T = 30 samples."""

    structure: str = "diag"
    fisher: str = "mc"
    trials: int = 15
    tune_samples: int = 10
    samples: int = 30
    objective: str = "nll"
    degraded: str = "vision"
    window: int = 10
    seed: int = 0
    subset: list[str] | None = None  # module / parameter names of the Bayesian part (None: all)


def run_uncertainty(data: Data, model, out: Path, config: UncertaintyConfig | None = None, device: str = "cpu",
                    progress: bool = True) -> dict:
    """Fit, tune and sample the Laplace posterior of ``model``; figures and ``uncertainty.json`` under ``out``."""
    config = config or UncertaintyConfig()
    out.mkdir(parents=True, exist_ok=True)
    # one noise per output, its ratios from the MAP residuals (the library's default): the training loss's
    # β = 1000 puts the rotation noise 1000× below the translation's, while the residuals differ per axis
    likelihood = None
    t0 = time.perf_counter()
    post = lt.fit_laplace(model, eval_loader(data.train, config.window), likelihood=likelihood,
                          structure=config.structure, fisher=config.fisher, subset=config.subset, seed=config.seed,
                          progress=progress)
    fit_s = time.perf_counter() - t0
    # validation: the held-out ends of the training sequences, nominal and degraded
    val = ChainLoader(eval_loader(data.val, config.window),
                      eval_loader(data.val, config.window, degrade=DEGRADATIONS[config.degraded], seed=config.seed))
    default = (post.scale, post.prior_precision)
    t0 = time.perf_counter()
    lt.tune(post, val, n_trials=config.trials, objective=config.objective, n_samples=config.tune_samples,
            seed=config.seed, progress=progress, method="mc")
    tune_s = time.perf_counter() - t0
    per_deg = {}
    for deg in ("nominal", config.degraded):
        per_deg[deg] = [SequenceUncertainty(name, deg, sampled_relative(post, model, seq, config.samples, config.window,
                                                                        DEGRADATIONS[deg], config.seed,
                                                                        seed_for(deg, name)),
                                            seq.targets, post.noise_variance.cpu())
                        for name, seq in data.test.items()]
    summary = {deg: summarise(items) for deg, items in per_deg.items()}
    # figures: ±2σ trajectories, uncertainty vs error boxes, calibration
    for deg, items in per_deg.items():
        for u in items:
            title = f"MHA ±2σ, sequence {u.name}, {deg}"
            fig = plot_uncertain_trajectory(u.trajectories, data.test[u.name].poses, title)
            save_figure(fig, out / f"uncertainty_{u.name}_{deg}.png")
    pooled = {deg: (torch.cat([u.error for u in items]).numpy(), torch.cat([u.std for u in items]).numpy())
              for deg, items in per_deg.items()}
    dims = {"z-translation (m)": 2, "pitch rx (rad)": 3}
    save_figure(plot_error_boxes(pooled["nominal"], pooled[config.degraded], dims), out / "uncertainty_vs_error.png")
    items = per_deg["nominal"]
    mean = torch.cat([u.mean for u in items])
    var = torch.cat([u.variance for u in items]) + post.noise_variance.cpu()
    tgt = torch.cat([u.targets for u in items])
    save_figure(plot_calibration(mean, var, tgt, title="MHA calibration, nominal test sequences"),
                out / "calibration.png")
    report = {"config": asdict(config), "num_params": post.num_params, "default": list(default),
              "tuned": [post.scale, post.prior_precision], "fit_seconds": fit_s, "tune_seconds": tune_s,
              "summary": summary, "labels": list(POSE_LABELS)}
    (out / "uncertainty.json").write_text(json.dumps(report, indent=1))
    post.save(out / "posterior.pt")
    return report


def uncertainty_markdown(report: dict) -> str:
    """The uncertainty section of the report: tuned N, τ, Spearman and mean std nominal vs degraded."""
    s = report["summary"]
    degs = list(s)
    structure = {"diag": "Diagonal", "kfac": "KFAC"}[report["config"]["structure"]]
    lines = [f"{structure} Laplace ({report['config']['fisher']} Fisher) over {report['num_params']:,} parameters; "
             f"N = {report['tuned'][0]:.3g}, τ = {report['tuned'][1]:.3g} tuned by validation "
             f"{report['config']['objective']} in {report['config']['trials']} trials "
             f"(fit {report['fit_seconds']:.1f} s, tuning {report['tune_seconds']:.1f} s).", "",
             "| output | " + " | ".join(f"Spearman {d} | mean std {d}" for d in degs) + " |",
             "|" + "---|" * (1 + 2 * len(degs))]
    for i, label in enumerate(report["labels"]):
        cells = [label] + [c for d in degs for c in (f"{s[d]['spearman'][i]:.2f}", f"{s[d]['mean_std'][i]:.3g}")]
        lines.append("| " + " | ".join(cells) + " |")
    ratio = float(np.mean(np.array(s[degs[1]]["mean_std"]) / np.array(s[degs[0]]["mean_std"])))
    lines += ["", f"Mean predicted std, {degs[1]} / {degs[0]}: **{ratio:.2f}×** (the ratio per output, averaged "
              f"over the six outputs); "
              f"end-of-path position std {s[degs[0]]['end_position_std']:.2f} m ({degs[0]}) vs "
              f"{s[degs[1]]['end_position_std']:.2f} m ({degs[1]}). Test NLL {s[degs[0]]['nll']:.2f} ({degs[0]}), "
              f"{s[degs[1]]['nll']:.2f} ({degs[1]})."]
    return "\n".join(lines)


def write_report(out: Path, ev: Evaluation, unc: dict, timings: dict, histories: dict, preset: str) -> Path:
    """``report.md`` embedding the table and every figure."""
    lines = ["# MHA-VIO on the synthetic KITTI-format world", "",
             f"Preset `{preset}`; test sequences {', '.join(ev.ground_truth)}. t_rel in %, r_rel in °/100 m "
             "(KITTI devkit, segments of 100–800 m). Degradations as in the paper's supplementary "
             "(`examples/vio_mha/data/degrade.py`).", "",
             table_markdown(ev), "",
             "Training: " + ", ".join(f"{k} {len(h['train'])} epochs (best val {h['best_val']:.3f})"
                                      for k, h in histories.items()) + ".", "",
             "![training](checkpoints/training.png)", "", "## Trajectories (Fig. 2)", ""]
    lines += [f"![trajectories {n}](trajectories_{n}.png)" for n in ev.ground_truth]
    lines += ["", "## Laplace uncertainty (Fig. 4, Fig. 5)", "", uncertainty_markdown(unc), ""]
    degraded = unc["config"]["degraded"]
    for n in ev.ground_truth:
        lines.append(f"![±2σ {n} nominal](uncertainty/uncertainty_{n}_nominal.png) "
                     f"![±2σ {n} {degraded}](uncertainty/uncertainty_{n}_{degraded}.png)")
    lines += ["", "![uncertainty vs error](uncertainty/uncertainty_vs_error.png)",
              "![calibration](uncertainty/calibration.png)", "", "## Timings", "",
              "| step | seconds |", "|---|---|"] + [f"| {k} | {v:.0f} |" for k, v in timings.items()]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
