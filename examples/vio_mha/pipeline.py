"""The showcase's steps as functions (the CLI and the demo both call these): train, evaluate, uncertainty, report."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from .data.degrade import DEGRADATIONS
from .data.synthetic import TEST_SEQUENCES, TRAIN_SEQUENCES
from .data.windows import SequenceTensors
from .distributed import rank_world
from .evaluate import Evaluation, evaluate_models, gaps_note, table_markdown, write_tables
from .laplace_step import UncertaintyConfig, run_uncertainty, uncertainty_markdown
from .models import MODEL_NAMES, get_preset
from .models.networks import NLL_SUFFIX
from .plots import plot_training, plot_trajectories
from .sweep import sweep_markdown
from .train import get_train_config, load_model, load_split, mix_degradations, split_validation, train_model

#: the checkpoint suffix of a network trained on nominal data only
NOMINAL_SUFFIX = "_nominal"

__all__ = ["Data", "UncertaintyConfig", "load_models", "run_evaluate", "run_train", "run_uncertainty",
           "uncertainty_markdown", "write_report"]


@dataclass
class Data:
    """Training, validation and test sequences in memory, and the mean training motion.

    ``mixed(split)``: the split's sequences once per degradation preset (``train.mix_degradations``), made
    on first use and kept.
    """

    train: dict
    val: dict
    test: dict
    motion: torch.Tensor
    seed: int = 0
    _mixed: dict = field(default_factory=dict, repr=False)

    def mixed(self, split: str) -> dict[str, SequenceTensors]:
        """Split ``split`` (``train``, ``val``, ``test``) with every degradation mixed in, as the networks were
        trained (cached)."""
        if split not in self._mixed:
            self._mixed[split] = mix_degradations(getattr(self, split), tuple(DEGRADATIONS), self.seed)
        return self._mixed[split]

    @staticmethod
    def load(root, preset: str, imu: str = "oxts", train_sequences=TRAIN_SEQUENCES, test_sequences=TEST_SEQUENCES,
             progress: bool = True) -> "Data":
        """The train / validation / test sequences of a KITTI-format tree at ``root`` at the preset's image size."""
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
    """Save ``fig`` to ``path`` (PNG, parents made) and close it; returns ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def run_train(data: Data, out: Path, preset: str = "tiny", models=MODEL_NAMES, device: str = "cpu",
              resume: bool = True, progress: bool = True, nominal: bool = False, **overrides) -> dict[str, dict]:
    """Train every network in ``models`` with the corruptions mixed in (checkpoints ``out/<kind>.pt``), or
    with ``nominal`` on nominal data only (``out/<kind>_nominal.pt``); returns the histories by checkpoint
    name."""
    histories = {}
    config = get_train_config(preset, **overrides)
    trained = {}
    train, val = (data.train, data.val) if nominal else (data.mixed("train"), data.mixed("val"))
    suffix = NOMINAL_SUFFIX if nominal else ""
    for kind in models:  # mha_nll starts from the trained mha when both are asked for
        t0 = time.perf_counter()
        start = trained.get(kind.removesuffix(NLL_SUFFIX)) if kind.endswith(NLL_SUFFIX) else None
        trained[kind], history = train_model(kind, train, val, preset, config, out / f"{kind}{suffix}.pt", resume,
                                             device, progress, start_from=start)
        histories[kind + suffix] = history
        if progress and rank_world()[0] == 0:
            print(f"  {kind + suffix:<11} {len(history['train'])} epochs, best validation loss "
                  f"{history['best_val']:.4f} (epoch {history['best_epoch'] + 1}), {time.perf_counter() - t0:.0f} s")
    if rank_world()[0] == 0 and not nominal:
        save_figure(plot_training(histories), out / "training.png")
    return histories


def load_models(checkpoints: Path, models=MODEL_NAMES, device: str = "cpu") -> dict:
    """The checkpoints ``checkpoints/<model>.pt`` of ``models`` that exist, by name."""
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


def write_report(out: Path, ev: Evaluation, unc: dict[str, dict], timings: dict, histories: dict, preset: str,
                 folders: dict[str, str] | None = None, sweep: dict | None = None) -> Path:
    """``report.md`` embedding the table and every figure. ``unc``: the Laplace reports by configuration
    name, the first the main one; ``folders``: where each one's figures are, relative to ``out``; ``sweep``:
    the severity sweep's report (figures in ``out/sweep``)."""
    folders = folders or {name: f"uncertainty/{name}" for name in unc}
    lines = ["# MHA-VIO on the synthetic KITTI-format world", "",
             f"Preset `{preset}`; test sequences {', '.join(ev.ground_truth)}. t_rel in %, r_rel in °/100 m "
             "(KITTI devkit, segments of 100–800 m). Degradations of `examples/vio_mha/data/degrade.py` (the "
             "paper states the 200×200 occlusion; the other figures are this project's, see docs/vio.md); "
             "every network of the table is trained and model-selected with them mixed in.", "",
             table_markdown(ev), "", gaps_note(ev), "",
             "Training: " + ", ".join(f"{k} {len(h['train'])} epochs (best val {h['best_val']:.3f})"
                                      for k, h in histories.items()) + ".", "",
             "![training](checkpoints/training.png)", "", "## Trajectories (Fig. 2)", ""]
    lines += [f"![trajectories {n}](trajectories_{n}.png)" for n in ev.ground_truth]
    lines += ["", "## Laplace uncertainty (Fig. 4, Fig. 5)", "",
              "Per condition, on the test intervals its corruption hit (nominal: all), against the same intervals "
              "undegraded; N and τ are tuned on nominal held-out windows, so tuning never sees a corrupted window.",
              ""]
    for name, report in unc.items():
        folder = folders[name]
        degraded = report["config"]["degraded"]
        lines += [uncertainty_markdown(report), ""]
        for n in ev.ground_truth:
            lines.append(f"![±2σ {n} nominal]({folder}/uncertainty_{n}_nominal.png) "
                         f"![±2σ {n} {degraded}]({folder}/uncertainty_{n}_{degraded}.png)")
        lines += ["", f"![uncertainty vs error]({folder}/uncertainty_vs_error.png)",
                  f"![calibration]({folder}/calibration.png)", ""]
    if sweep is not None:
        lines += ["## Severity sweep", "",
                  f"The saved posteriors (no refit) under each corruption at several severities, "
                  f"{', '.join(f'{k} ({n})' for n, k in sweep['samples'].items())} posterior samples per "
                  "prediction; one point per "
                  "corruption × severity × output (`sweep/sweep.json`). On the diagonal the std widens exactly as "
                  "much as the error grows.", "", "![sweep](sweep/sweep.png)", ""]
        lines += [f"![Fig. 5 {k}](sweep/{v['file']})" for k, v in sweep["fig5"].items()]
        lines += ["", sweep_markdown(sweep), ""]
    lines += ["## Timings", "", "| step | seconds |", "|---|---|"] + [f"| {k} | {v:.0f} |" for k, v in timings.items()]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
