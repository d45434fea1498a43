"""The showcase's Laplace step: fit a posterior, tune it blind, sample it under each corruption, report.

Configurations (docs/vio.md explains them):

- ``main``: ``mha_nll`` (the MHA network that predicts its own log-variance, trained with the corruptions
  mixed in) with the heteroscedastic likelihood, a diagonal MC-Fisher posterior over every parameter fitted
  on the mixed training windows, N and τ tuned by validation NLL in Optuna on nominal held-out windows; the
  predictive variance is epistemic + the network's noise for the frame;
- ``paper``: the paper's experiment as the paper ran it — ``mha`` trained on nominal data only (checkpoint
  ``mha_nominal.pt``), the diagonal Laplace over every parameter fitted on the nominal training windows, the
  MC predictive with the epistemic variance alone, τ tuned on nominal held-out windows by the NLL of that
  epistemic variance on a log grid (``search="grid"``, :func:`tune_on_grid`), N the number of training windows;
- ``constant_noise``: ``mha`` (corruptions mixed in) with one learned noise per output added to the
  epistemic variance (not in the demo; ``uncertainty --config constant_noise``).

All are tuned blind to the test corruptions and evaluated on the test sequences, nominal and under each vision
corruption, on the intervals that corruption hit (``uncertainty.summarise``).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

import laplace_toolkit as lt
from laplace_toolkit import metrics

from .data.degrade import Degradation, degrade_split, degrade_with
from .evaluate import window_batches
from .plots import plot_calibration, plot_error_boxes, plot_uncertain_trajectory
from .train import eval_loader, mixed_eval_loader
from .uncertainty import (
    NoiseCorrelation,
    SequenceUncertainty,
    band_verdict,
    fit_noise_correlation,
    sample_sequence,
    summarise,
)

POSE_LABELS = ("tx", "ty", "tz", "rx (pitch)", "ry (yaw)", "rz (roll)")
CONDITIONS = ("nominal", "occlusion", "noise_blur", "missing_images", "vision")


@dataclass
class UncertaintyConfig:
    """One Laplace configuration.

    ``objective``: ``"evidence"`` tunes τ (and σ² for a constant noise) by the marginal likelihood, no
    validation data; ``"evidence+nll"`` adds the log likelihood of nominal held-out windows (MC predictive,
    ``tune_samples`` samples); ``"nll"`` / ``"crps"`` / ``"calibration"`` tune N and τ in Optuna on them
    (``trials`` trials of ``tune_samples`` posterior samples), ``"epistemic_nll"`` likewise by the Gaussian
    NLL of the epistemic variance alone. ``search``: ``"optuna"`` samples (N, τ) in ``trials`` Optuna trials,
    ``"grid"`` keeps N at the fit's (the number of training windows) and searches τ on a log grid
    (:func:`tune_on_grid`, ``trials`` ignored). ``noise``: ``"model"`` adds the noise (the network's own or the
    likelihood's constant) to the epistemic variance, ``"none"`` reports the epistemic variance alone.
    ``checkpoint``: the training checkpoint's name (``CKPT/<checkpoint>.pt``); ``training``: the windows the
    posterior is fitted on, ``"mixed"`` (each from one degradation preset, as the network was trained) or
    ``"nominal"``. ``conditions``: nominal and the corruptions the report is taken under; ``degraded`` the
    one the summary and figures compare with nominal.
    """

    name: str = "main"
    model: str = "mha_nll"
    checkpoint: str = "mha_nll"
    training: str = "mixed"
    noise: str = "model"
    structure: str = "diag"
    fisher: str = "mc"
    objective: str = "nll"
    search: str = "optuna"
    trials: int = 15
    tune_samples: int = 10
    samples: int = 30
    conditions: tuple[str, ...] = CONDITIONS
    degraded: str = "vision"
    window: int = 10
    seed: int = 0
    subset: list[str] | None = None  # module / parameter names of the Bayesian part (None: all)


MAIN = UncertaintyConfig()
PAPER = UncertaintyConfig(name="paper", model="mha", checkpoint="mha_nominal", training="nominal", noise="none",
                          objective="epistemic_nll", search="grid")
CONSTANT_NOISE = UncertaintyConfig(name="constant_noise", model="mha", checkpoint="mha")
CONFIGURATIONS = {c.name: c for c in (MAIN, PAPER, CONSTANT_NOISE)}


def _likelihood(model) -> lt.Likelihood | None:
    # one noise per output with ratios from the MAP residuals (the library's default), or the model's own
    return lt.HeteroscedasticGaussianLikelihood() if getattr(model, "predicts_variance", False) else None


def epistemic_nll(prediction: lt.Prediction, targets: torch.Tensor) -> float:
    """Validation objective of an epistemic-only predictive: the Gaussian NLL with the epistemic variance."""
    return float(metrics.gaussian_nll(prediction.mean, prediction.variance.clamp_min(1e-30), targets))


#: :func:`tune_on_grid`'s coarse grid: log10 τ over the library's default range, one decade apart ...
COARSE_GRID = tuple(float(v) for v in range(-4, 11))
#: ... then between the coarse grid's best and its neighbours, a quarter decade apart
FINE_STEPS = (-0.75, -0.5, -0.25, 0.25, 0.5, 0.75)


def tune_on_grid(post: lt.Posterior, val, objective, n_samples: int, seed: int, progress: bool = True,
                 coarse=COARSE_GRID, fine=FINE_STEPS) -> list[tuple[float, float]]:
    """τ minimising ``objective`` on the validation windows ``val`` over a log grid, N kept: ``coarse``
    (log10 τ), then ``fine`` steps (decades) around the coarse grid's best; the posterior is left at the best
    point seen (the starting one included). Returns every (τ, objective value) evaluated, in order.

    Why a grid: an epistemic-only objective has a cliff in τ (below it the prior's width of the parameters the
    data leave free swamps the predictive) and a best band about a decade wide, which a few random trials over
    the 14 decades of the default range miss (docs/vio.md)."""
    import optuna

    log_n = math.log10(post.scale)
    seen: list[tuple[float, float]] = []
    for stage in ("coarse", "fine"):
        if stage == "coarse":
            grid = [float(v) for v in coarse]
        else:
            best = math.log10(min(seen, key=lambda tv: tv[1])[0])
            grid = [best + d for d in fine]
        sampler = optuna.samplers.GridSampler({"log10_scale": [log_n], "log10_prior": grid}, seed=seed)
        result = lt.tune(post, val, n_trials=len(grid) + 1, objective=objective, n_samples=n_samples, seed=seed,
                         progress=progress, method="mc", sampler=sampler,
                         prior_range=(10.0 ** (min(grid) - 1), 10.0 ** (max(grid) + 1)))
        assert result.study is not None
        seen += [(10.0 ** t.params["log10_prior"], float(t.value)) for t in result.study.trials
                 if t.value is not None and not t.user_attrs.get("start") and not t.user_attrs.get("non_finite")]
    return seen


def fit_and_tune(data, model, config: UncertaintyConfig, progress: bool = True) -> tuple[lt.Posterior, dict]:
    """The posterior of ``model`` (fitted on the ``config.training`` training windows) and its tuning, blind
    to the test corruptions; returns (posterior, timings and hyperparameters)."""
    t0 = time.perf_counter()
    fit_data = (mixed_eval_loader(data.mixed("train"), config.window, seed=config.seed) if config.training == "mixed"
                else eval_loader(data.train, config.window))
    post = lt.fit_laplace(model, fit_data, likelihood=_likelihood(model), structure=config.structure,
                          fisher=config.fisher, subset=config.subset, seed=config.seed, progress=progress)
    fit_s = time.perf_counter() - t0
    default = {"N": post.scale, "prior_precision": post.prior_precision, "noise_scale": post.noise_scale}
    t0 = time.perf_counter()
    val = eval_loader(data.val, config.window)
    if config.objective == "evidence":
        lt.tune(post, progress=progress)
    elif config.objective == "evidence+nll":
        lt.tune(post, val, objective="evidence+nll", n_samples=config.tune_samples, seed=config.seed,
                progress=progress, method="mc")
    else:
        objective = epistemic_nll if config.objective == "epistemic_nll" else config.objective
        if config.search == "grid":
            tune_on_grid(post, val, objective, config.tune_samples, config.seed, progress)
        else:
            lt.tune(post, val, n_trials=config.trials, objective=objective, n_samples=config.tune_samples,
                    seed=config.seed, progress=progress, method="mc")
    tuned = {"N": post.scale, "prior_precision": post.prior_precision, "noise_scale": post.noise_scale}
    return post, {"fit_seconds": fit_s, "tune_seconds": time.perf_counter() - t0, "default": default,
                  "tuned": tuned}


@torch.no_grad()
def standardised_residuals(model, post: lt.Posterior, sequences: dict, window: int) -> list[torch.Tensor]:
    """Per sequence, the MAP residuals over the posterior's noise std, ``z = (μ − y) / sqrt(noise)`` (F−1, 6),
    from contiguous windows of ``window`` frames."""
    model.eval()
    z = []
    for seq in sequences.values():
        out = torch.cat([model(i, u).flatten(0, 1) for (i, u), _, _ in window_batches(seq, window, 16)])
        mean, var = post.likelihood.sample_moments(out[None], post.noise_variance.detach().cpu())
        z.append((mean[0] - seq.targets) / var[0].sqrt())
    return z


def noise_correlation(model, post: lt.Posterior, data, config: UncertaintyConfig) -> NoiseCorrelation:
    """The noise's correlation across frames, :func:`uncertainty.fit_noise_correlation` of the
    :func:`standardised_residuals` on the validation sequences the configuration's data hold: each with every
    degradation preset mixed in (``data.mixed("val")``, where the noise head was fitted) for ``training="mixed"``,
    the nominal ones otherwise (none when the configuration adds no noise)."""
    if config.noise == "none":
        return NoiseCorrelation.independent()
    sequences = data.mixed("val") if config.training == "mixed" else data.val
    return fit_noise_correlation(standardised_residuals(model, post, sequences, config.window))


def condition_items(post: lt.Posterior, model, config: UncertaintyConfig, test: dict, hits: dict[str, torch.Tensor],
                    condition: str, correlation: NoiseCorrelation | None = None,
                    samples: int | None = None) -> list[SequenceUncertainty]:
    """Every sequence of ``test`` (already degraded) as a :class:`SequenceUncertainty` with its hit intervals
    ``hits[name]`` (F−1,); ``samples`` posterior samples (default ``config.samples``)."""
    items = []
    for name, seq in test.items():
        s = sample_sequence(post, seq, samples or config.samples, config.window, config.seed)
        if config.noise == "none":
            s = lt.SampledOutputs(s.mean, torch.zeros_like(s.noise_variance))
        items.append(SequenceUncertainty(name, condition, s, seq.targets, hits[name], config.seed, correlation))
    return items


def sample_conditions(data, model, post: lt.Posterior, config: UncertaintyConfig,
                      correlation: NoiseCorrelation | None = None) -> dict[str, list[SequenceUncertainty]]:
    """Per condition, every test sequence's :class:`SequenceUncertainty` (hits: the intervals the condition's
    corruption touched, ``Hits.interval("any")``; nominal: all)."""
    out = {}
    for condition in config.conditions:
        if condition == "nominal":
            test, hits = data.test, {n: torch.ones(s.frames - 1, dtype=torch.bool) for n, s in data.test.items()}
        else:
            test, found = degrade_split(data.test, condition)
            hits = {n: h.interval("any") for n, h in found.items()}
        out[condition] = condition_items(post, model, config, test, hits, condition, correlation)
    return out


def degraded_items(data, model, post: lt.Posterior, config: UncertaintyConfig, degradation: Degradation,
                   seed_name: str, correlation: NoiseCorrelation | None = None, samples: int | None = None
                   ) -> list[SequenceUncertainty]:
    """:func:`condition_items` of the test sequences under ``degradation`` (seeded as ``seed_name``)."""
    test, found = degrade_with(data.test, degradation, seed_name)
    return condition_items(post, model, config, test, {n: h.interval("any") for n, h in found.items()}, seed_name,
                           correlation, samples)


def summaries(per: dict[str, list[SequenceUncertainty]]) -> dict[str, dict]:
    """:func:`uncertainty.summarise` of every condition; a corrupted one against nominal on its hit intervals
    (with ``nominal_on_hits``: nominal's own measures on those intervals)."""
    nominal = per["nominal"]
    out = {"nominal": summarise(nominal)}
    for condition, items in per.items():
        if condition != "nominal":
            out[condition] = summarise(items, nominal)
            out[condition]["nominal_on_hits"] = summarise(nominal, on=[u.hits for u in items], paths=False)
    return out


def run_uncertainty(data, model, out: Path, config: UncertaintyConfig | None = None, progress: bool = True,
                    items: dict[str, list[SequenceUncertainty]] | None = None) -> dict:
    """Fit, tune and sample one configuration; figures, ``uncertainty.json`` and ``posterior.pt`` under
    ``out``. The report's ``noise_correlation`` is what its sampled paths use (``rho``, ``bias`` per output).
    ``items``: a dict filled with every condition's :class:`SequenceUncertainty` list (the demo's sweep re-uses
    the nominal one: the same posterior, samples and seed)."""
    config = config or UncertaintyConfig()
    out.mkdir(parents=True, exist_ok=True)
    post, info = fit_and_tune(data, model, config, progress)
    correlation = noise_correlation(model, post, data, config)
    per = sample_conditions(data, model, post, config, correlation)
    if items is not None:
        items.update(per)
    summary = summaries(per)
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
    _save(plot_error_boxes(pooled["nominal"], tuple(a[hit] for a in pooled[degraded]), dims,
                           labels=("nominal (all intervals)", f"{degraded} (hit intervals)")),
          out / "uncertainty_vs_error.png")
    nominal = per["nominal"]
    mean, var = torch.cat([u.mean for u in nominal]), torch.cat([u.variance for u in nominal])
    tgt = torch.cat([u.targets for u in nominal])
    _save(plot_calibration(mean, var, tgt, title=f"{config.name}: calibration, nominal test sequences"),
          out / "calibration.png")
    report = {"config": asdict(config), "num_params": post.num_params, "likelihood": type(post.likelihood).__name__,
              **info, "noise_correlation": correlation.to_json(), "summary": summary, "labels": list(POSE_LABELS)}
    (out / "uncertainty.json").write_text(json.dumps(report, indent=1))
    post.save(out / "posterior.pt")
    return report


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _fmt(values, digits: int = 2) -> str:
    return " ".join(f"{v:.{digits}f}" for v in values)


def uncertainty_markdown(report: dict) -> str:
    """One configuration's section of the report: its posterior and, per condition on the hit intervals, the
    RMS error and std ratios to nominal on the same intervals, the epistemic std ratio, the RMS z-score,
    Spearman, NLL, miscalibration, and over each whole test path the ±2σ band coverage, the coverage the band
    expects of itself, and the end-of-path std against the end-of-path error."""
    c, s = report["config"], report["summary"]
    structure = {"diag": "Diagonal", "kfac": "KFAC", "full": "Full"}.get(c["structure"], c["structure"])
    tuned = report["tuned"]
    how = {"evidence": "τ by the evidence (no validation data)",
           "evidence+nll": "τ by the evidence plus the log likelihood of nominal held-out windows"}.get(
        c["objective"], f"N and τ by validation {c['objective']} on nominal held-out windows in {c['trials']} trials")
    if c.get("search") == "grid" and c["objective"] not in ("evidence", "evidence+nll"):
        how = (f"τ by validation {c['objective']} on nominal held-out windows over a log grid (one decade apart "
               f"from 1e-4 to 1e10, then a quarter decade apart around the best), N the fit's")
    if "default" in report and all(math.isclose(report["default"][k], tuned[k], rel_tol=1e-9)
                                   for k in ("N", "prior_precision")):
        how += " (the fit's starting point: no candidate scored better)"
    variance = "epistemic variance only" if c.get("noise") == "none" else "epistemic + noise variance"
    corr = report.get("noise_correlation") or {"rho": [0.0] * 6, "bias": [0.0] * 6}
    if isinstance(corr, list):  # a report written before the bias share existed: ρ alone
        corr = {"rho": corr, "bias": [0.0] * len(corr)}
    lines = [f"**{c['name']}** — `{c['model']}` (checkpoint `{c.get('checkpoint', c['model'])}`, posterior fitted on "
             f"{c.get('training', 'mixed')} training windows), {report['likelihood']}, {structure} Laplace "
             f"({c['fisher']} Fisher) over {report['num_params']:,} parameters, MC predictive with the {variance}; "
             f"{how}: N = {tuned['N']:.3g}, τ = {tuned['prior_precision']:.3g} (fit {report['fit_seconds']:.1f} s, "
             f"tuning {report['tune_seconds']:.1f} s). Noise correlation across frames in the sampled paths: AR(1) "
             f"ρ {_fmt(corr['rho'])}, persistent bias share β {_fmt(corr['bias'])}.", "",
             "Per output (tx ty tz pitch yaw roll), on the intervals the condition hit; ratios are RMS degraded / "
             "RMS nominal on the same intervals, z = sqrt(mean e²/var):", "",
             "| condition | hit intervals | error ratio | std ratio | epistemic std ratio | z_rms "
             "| Spearman(\\|e\\|, std) | NLL | miscal. |", "|---|---|---|---|---|---|---|---|---|"]
    for cond, m in s.items():
        dash = "–"
        lines.append(f"| {cond} | {m['intervals']} | {_fmt(m['error_ratio']) if 'error_ratio' in m else dash} | "
                     f"{_fmt(m['std_ratio']) if 'std_ratio' in m else dash} | "
                     f"{_fmt(m['epistemic_std_ratio']) if 'epistemic_std_ratio' in m else dash} | {_fmt(m['z_rms'])} | "
                     f"{_fmt(m['spearman'])} | {m['nll']:.2f} | {m['miscalibration']:.3f} |")
    lines += ["", "Whole test paths (sampled trajectories, noise correlated across frames): ground truth inside the "
              "±2σ x-z prediction ellipse of the sampled paths (86.5 % for a truth drawn like them), what the band "
              "expects of itself (each sampled path in turn as the truth: 10th percentile / median / 90th), where "
              "the coverage lies against that range (unrounded: `narrow` below its 10th percentile, `wide` above "
              "its 90th; where that 90th percentile is 100 %, as a path's persistent errors make it, no coverage can "
              "read `wide`), and the end-of-path position std against the end-of-path error (mean over sequences; a "
              "calibrated band gives a ratio of about 1.0–1.2, a band too wide one above it, docs/vio.md):",
              "", "| condition | band coverage per sequence | expected if the band were right | against that range "
              "| end-of-path std (m) | end-of-path error (m) | std / error |", "|---|---|---|---|---|---|---|"]
    for cond, m in s.items():
        cover = " ".join(f"{k}: {100 * v:.1f} %" for k, v in m["band_coverage"].items())
        quantiles = m.get("band_coverage_expected", {})
        expected = " ".join(f"{k}: {'/'.join(f'{100 * q:.1f}' for q in v)} %" for k, v in quantiles.items()) or "–"
        verdicts = m.get("band_verdict") or {k: band_verdict(v, quantiles[k]) for k, v in m["band_coverage"].items()
                                             if k in quantiles}
        verdict = " ".join(f"{k}: {v}" for k, v in verdicts.items()) or "–"
        lines.append(f"| {cond} | {cover} | {expected} | {verdict} | {m['end_position_std']:.2f} | "
                     f"{m['end_position_error']:.2f} | {m['end_position_std'] / m['end_position_error']:.2f} |")
    return "\n".join(lines)
