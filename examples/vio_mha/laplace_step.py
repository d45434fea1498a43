"""The showcase's Laplace step: fit a posterior, tune it blind, sample it under each corruption, report.

Two configurations run side by side (docs/vio.md explains the difference):

- ``main``: ``mha_nll`` (the MHA network that predicts its own log-variance) with the heteroscedastic
  likelihood, a diagonal MC-Fisher posterior over every parameter, N and τ tuned as the paper does
  (validation NLL in Optuna, nominal held-out windows);
- ``paper``: the paper's recipe, ``mha`` with the diagonal MC Fisher over every parameter, N and τ tuned by
  validation NLL in Optuna — on *nominal* held-out windows, so no test corruption is seen when tuning.

Both are fitted on the training windows as the networks were trained (each window from one degradation
preset, drawn at random) and evaluated on the test sequences, nominal and under each vision corruption, on
the intervals that corruption hit.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

import laplace_toolkit as lt

from .data.degrade import degrade_split
from .plots import plot_calibration, plot_error_boxes, plot_uncertain_trajectory
from .train import eval_loader, mixed_eval_loader
from .uncertainty import SequenceUncertainty, sampled_outputs, summarise

POSE_LABELS = ("tx", "ty", "tz", "rx (pitch)", "ry (yaw)", "rz (roll)")
CONDITIONS = ("nominal", "occlusion", "noise_blur", "missing_images", "vision")


@dataclass
class UncertaintyConfig:
    """One Laplace configuration.

    ``objective``: ``"evidence"`` tunes τ (and σ² for a constant noise) by the marginal likelihood, no
    validation data; ``"evidence+nll"`` adds the log likelihood of nominal held-out windows (MC predictive,
    ``tune_samples`` samples); ``"nll"`` / ``"crps"`` / ``"calibration"`` tune N and τ in Optuna on them
    (``trials`` trials of ``tune_samples`` posterior samples). ``conditions``: nominal and the corruptions
    the report is taken under; ``degraded`` the one the summary and figures compare with nominal.
    """

    name: str = "main"
    model: str = "mha_nll"
    structure: str = "diag"
    fisher: str = "mc"
    objective: str = "nll"
    trials: int = 15
    tune_samples: int = 10
    samples: int = 30
    conditions: tuple[str, ...] = CONDITIONS
    degraded: str = "vision"
    window: int = 10
    seed: int = 0
    subset: list[str] | None = None  # module / parameter names of the Bayesian part (None: all)


MAIN = UncertaintyConfig()
PAPER = UncertaintyConfig(name="paper", model="mha")
CONFIGURATIONS = {c.name: c for c in (MAIN, PAPER)}


def _likelihood(model) -> lt.Likelihood | None:
    # one noise per output with ratios from the MAP residuals (the library's default), or the model's own
    return lt.HeteroscedasticGaussianLikelihood() if getattr(model, "predicts_variance", False) else None


def fit_and_tune(data, model, config: UncertaintyConfig, progress: bool = True) -> tuple[lt.Posterior, dict]:
    """The posterior of ``model`` (fitted on the mixed training windows) and its tuning, blind to the test
    corruptions; returns (posterior, timings and hyperparameters)."""
    t0 = time.perf_counter()
    post = lt.fit_laplace(model, mixed_eval_loader(data.mixed("train"), config.window, seed=config.seed),
                          likelihood=_likelihood(model), structure=config.structure, fisher=config.fisher,
                          subset=config.subset, seed=config.seed, progress=progress)
    fit_s = time.perf_counter() - t0
    default = {"N": post.scale, "prior_precision": post.prior_precision, "noise_scale": post.noise_scale}
    t0 = time.perf_counter()
    if config.objective == "evidence":
        lt.tune(post, progress=progress)
    elif config.objective == "evidence+nll":
        lt.tune(post, eval_loader(data.val, config.window), objective="evidence+nll", n_samples=config.tune_samples,
                seed=config.seed, progress=progress, method="mc")
    else:
        lt.tune(post, eval_loader(data.val, config.window), n_trials=config.trials, objective=config.objective,
                n_samples=config.tune_samples, seed=config.seed, progress=progress, method="mc")
    tuned = {"N": post.scale, "prior_precision": post.prior_precision, "noise_scale": post.noise_scale}
    return post, {"fit_seconds": fit_s, "tune_seconds": time.perf_counter() - t0, "default": default,
                  "tuned": tuned}


def sample_conditions(data, model, post: lt.Posterior, config: UncertaintyConfig
                      ) -> dict[str, list[SequenceUncertainty]]:
    """Per condition, every test sequence's :class:`SequenceUncertainty` (hits: the condition's intervals)."""
    noise = post.noise_variance.detach().cpu().float()
    out = {}
    for condition in config.conditions:
        test, hits = degrade_split(data.test, condition)
        out[condition] = [SequenceUncertainty(name, condition, sampled_outputs(post, model, seq, config.samples,
                                                                               config.window, config.seed),
                                              seq.targets, noise, hits[name].interval("any") if condition != "nominal"
                                              else torch.ones(seq.frames - 1, dtype=torch.bool))
                          for name, seq in test.items()]
    return out


def run_uncertainty(data, model, out: Path, config: UncertaintyConfig | None = None, progress: bool = True) -> dict:
    """Fit, tune and sample one configuration; figures and ``uncertainty.json`` under ``out``."""
    config = config or UncertaintyConfig()
    out.mkdir(parents=True, exist_ok=True)
    post, info = fit_and_tune(data, model, config, progress)
    per = sample_conditions(data, model, post, config)
    nominal = per["nominal"]
    summary = {"nominal": summarise(nominal)}
    for condition, items in per.items():
        if condition != "nominal":
            summary[condition] = summarise(items, nominal)
            summary[condition]["nominal_on_hits"] = summarise(nominal, on=[u.hits for u in items])
    degraded = config.degraded if config.degraded in per else list(per)[-1]
    for cond in ("nominal", degraded):
        for u in per[cond]:
            fig = plot_uncertain_trajectory(u.trajectories, data.test[u.name].poses,
                                            f"{config.name}: ±2σ, sequence {u.name}, {cond}")
            _save(fig, out / f"uncertainty_{u.name}_{cond}.png")
    pooled = {cond: (torch.cat([u.error for u in per[cond]]).numpy(), torch.cat([u.std for u in per[cond]]).numpy())
              for cond in ("nominal", degraded)}
    hit = torch.cat([u.hits for u in per[degraded]]).numpy()
    dims = {"z-translation (m)": 2, "pitch rx (rad)": 3}
    _save(plot_error_boxes(pooled["nominal"], tuple(a[hit] for a in pooled[degraded]), dims),
          out / "uncertainty_vs_error.png")
    mean, var = torch.cat([u.mean for u in nominal]), torch.cat([u.variance for u in nominal])
    tgt = torch.cat([u.targets for u in nominal])
    _save(plot_calibration(mean, var, tgt, title=f"{config.name}: calibration, nominal test sequences"),
          out / "calibration.png")
    report = {"config": asdict(config), "num_params": post.num_params, "likelihood": type(post.likelihood).__name__,
              **info, "summary": summary, "labels": list(POSE_LABELS)}
    (out / "uncertainty.json").write_text(json.dumps(report, indent=1))
    post.save(out / "posterior.pt")
    return report


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def uncertainty_markdown(report: dict) -> str:
    """One configuration's section of the report: its posterior and, per condition on the hit intervals,
    the std ratio to nominal, Spearman, NLL, miscalibration and end-of-path std."""
    c, s = report["config"], report["summary"]
    structure = {"diag": "Diagonal", "kfac": "KFAC", "full": "Full"}.get(c["structure"], c["structure"])
    tuned = report["tuned"]
    how = {"evidence": "τ by the evidence (no validation data)",
           "evidence+nll": "τ by the evidence plus the log likelihood of nominal held-out windows"}.get(
        c["objective"], f"N and τ by validation {c['objective']} on nominal held-out windows in {c['trials']} trials")
    lines = [f"**{c['name']}** — `{c['model']}`, {report['likelihood']}, {structure} Laplace ({c['fisher']} "
             f"Fisher) over {report['num_params']:,} parameters; {how}: N = {tuned['N']:.3g}, τ = "
             f"{tuned['prior_precision']:.3g} (fit {report['fit_seconds']:.1f} s, tuning "
             f"{report['tune_seconds']:.1f} s).",
             "", "| condition | hit intervals | std ratio to nominal (per output) | mean ratio | Spearman (per output) "
             "| NLL | miscal. area | end-of-path std (m) |", "|---|---|---|---|---|---|---|---|"]
    for cond, m in s.items():
        ratio = " ".join(f"{r:.2f}" for r in m.get("std_ratio", [1.0] * 6))
        mean_ratio = f"**{m['mean_std_ratio']:.2f}×**" if "mean_std_ratio" in m else "–"
        lines.append(f"| {cond} | {m['intervals']} | {ratio} | {mean_ratio} | "
                     + " ".join(f"{r:.2f}" for r in m["spearman"])
                     + f" | {m['nll']:.2f} | {m['miscalibration']:.3f} | {m['end_position_std']:.2f} |")
    return "\n".join(lines)

