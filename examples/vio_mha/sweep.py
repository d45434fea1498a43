"""The severity sweep: the saved posteriors evaluated under every corruption at several severities.

For each configuration (its checkpoint and ``posterior.pt``, no refit, tuning still blind to every test
corruption), each corruption of ``degrade.SWEEP`` at each severity, and each output, one cell of
:func:`uncertainty.summarise` on the intervals the corruption hit against the same intervals undegraded:
``error_ratio``, ``std_ratio``, ``epistemic_std_ratio``, ``z_rms`` and ``intervals``. ``sweep.json`` holds
the cells and the issue's checks on them; ``sweep.png`` plots std ratio against error ratio (log-log, the
diagonal is an uncertainty that widens exactly as much as the error grows).
"""

from __future__ import annotations

import json
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr
from tqdm.auto import tqdm

from .data.degrade import SWEEP, Degradation
from .laplace_step import POSE_LABELS, UncertaintyConfig, condition_items, degraded_items
from .plots import plot_error_boxes, plot_sweep
from .uncertainty import summarise

#: the demo's reduced sweep: the harshest severity of the three corruptions that cost the most (the full sweep:
#: `python -m examples.vio_mha sweep`)
DEMO_SWEEP = {"occlusion": (376.0,), "missing_images": (10,), "gyro_bias": (0.05,)}
#: posterior samples per prediction in the demo's reduced sweep (``demo --quick``: the quick one)
DEMO_SWEEP_SAMPLES = 10
QUICK_SWEEP_SAMPLES = 4
#: posterior samples per prediction in the full sweep (the ``sweep`` command without ``--samples``) by
#: configuration, the others at their saved configuration's: the paper's experiment at the paper's T = 30, whose
#: epistemic ratios are the sweep's smallest effects (docs/vio.md: Spearman over the vision cells 0.48 with 10
#: samples, 0.53 with 30)
FULL_SWEEP_SAMPLES = {"paper": 30}
#: a cell is judged (z-score range, tracking) from this many hit intervals up
MIN_INTERVALS = 100
VISION = ("occlusion", "noise_blur", "missing_images")


def load_runs(checkpoints: Path, posteriors: Path, names: list[str], device: str = "cpu"
              ) -> list[tuple[UncertaintyConfig, torch.nn.Module, object]]:
    """(configuration, model, posterior) of every configuration in ``names`` that the uncertainty step saved:
    ``posteriors/<name>/uncertainty.json`` (its configuration) and ``posterior.pt``, the model
    ``checkpoints/<config.checkpoint>.pt``."""
    import laplace_toolkit as lt

    from .train import load_model

    runs = []
    for name in names:
        folder = posteriors / name
        if not (folder / "uncertainty.json").is_file() or not (folder / "posterior.pt").is_file():
            raise ValueError(f"{folder}: no uncertainty.json and posterior.pt; run `uncertainty --config {name} "
                             f"--out {folder}` (or the demo) first")
        saved = json.loads((folder / "uncertainty.json").read_text())["config"]
        config = UncertaintyConfig(**{**saved, "conditions": tuple(saved["conditions"])})
        model = load_model(checkpoints / f"{config.checkpoint}.pt", device)
        runs.append((config, model, lt.load_posterior(folder / "posterior.pt", model)))
    return runs


def with_sweep_samples(runs: list[tuple[UncertaintyConfig, torch.nn.Module, object]],
                       samples: dict[str, int] = FULL_SWEEP_SAMPLES
                       ) -> list[tuple[UncertaintyConfig, torch.nn.Module, object]]:
    """``runs`` with each configuration's ``samples`` replaced by ``samples[name]`` where it names one."""
    return [(replace(c, samples=samples.get(c.name, c.samples)), m, p) for c, m, p in runs]


def parse_sets(items: list[str] | None) -> dict[str, float]:
    """``["FIELD=VALUE", …]`` → ``{field: value}`` for fields of :class:`Degradation`, typed as the field."""
    known = {f.name: f.type for f in fields(Degradation)}
    out: dict[str, float] = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep or name not in known:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {sorted(known)}")
        try:
            out[name] = int(value) if known[name] in (int, "int") else float(value)
        except ValueError:
            raise ValueError(f"--set {item!r}: {value!r} is not a number") from None
    return out


def sweep_cells(corruption: str | None = None, sets: dict[str, float] | None = None,
                severities: dict[str, tuple] | None = None) -> list[tuple[str, Degradation, dict[str, float]]]:
    """(corruption, degradation, severity) of every cell: each corruption of ``SWEEP`` (or ``corruption``
    alone) at each of its severities (``severities`` overrides them per corruption); with ``sets``, one
    cell per corruption with those fields replaced."""
    if corruption is not None and corruption not in SWEEP:
        raise ValueError(f"unknown corruption {corruption!r}; choose one of {list(SWEEP)}")
    names = [corruption] if corruption else list(severities or SWEEP)
    cells = []
    for name in names:
        c = SWEEP[name]
        if sets:
            d = replace(c.base, **sets)
            cells.append((name, d, {k: getattr(d, k) for k in {c.field, *sets}}))
            continue
        for value in (severities or {}).get(name, c.severities):
            cells.append((name, c.at(value), {c.field: value}))
    return cells


def sweep_checks(cells: list[dict], main: str = "main", paper: str = "paper") -> dict:
    """The issue's targets measured on the cells: z_rms range and tracking for ``main`` (cells with ≥
    ``MIN_INTERVALS`` intervals), and for ``paper`` the Spearman over vision cells of the epistemic std
    ratio against the error ratio, and its least epistemic ratio where the error ratio is ≥ 1.2."""
    out: dict = {}
    m = [c for c in cells if c["configuration"] == main and c["intervals"] >= MIN_INTERVALS]
    if m:
        z = [c["z_rms"] for c in m]
        hard = [c for c in m if c["error_ratio"] >= 1.2]
        easy = [c for c in m if c["error_ratio"] <= 1.05]
        out[main] = {"cells": len(m), "z_rms_min": min(z), "z_rms_max": max(z),
                     "z_rms_outside": sum(not 0.8 <= v <= 1.25 for v in z),
                     "tracking_cells": len(hard),
                     "tracking_missed": sum(c["std_ratio"] < 0.75 * c["error_ratio"] for c in hard),
                     "false_alarm_cells": len(easy), "false_alarms": sum(c["std_ratio"] > 1.15 for c in easy)}
    p = [c for c in cells if c["configuration"] == paper and c["corruption"] in VISION]
    if len(p) >= 3:
        rho = spearmanr([c["error_ratio"] for c in p], [c["epistemic_std_ratio"] for c in p]).statistic
        hard = [c["epistemic_std_ratio"] for c in p if c["error_ratio"] >= 1.2]
        out[paper] = {"vision_cells": len(p), "spearman_epistemic_vs_error": float(rho),
                      "cells_error_ratio_ge_1.2": len(hard), "min_epistemic_ratio_there": min(hard) if hard else None}
    return out


def run_sweep(data, runs: list[tuple[UncertaintyConfig, torch.nn.Module, object]], out: Path,
              corruption: str | None = None, sets: dict[str, float] | None = None,
              severities: dict[str, tuple] | None = None, samples: int | None = None, progress: bool = True,
              nominal_items: dict[str, list] | None = None) -> dict:
    """Evaluate every (configuration, model, posterior) of ``runs`` on every cell of :func:`sweep_cells`;
    writes ``sweep.json``, ``sweep.png`` and, per configuration, ``fig5_<name>.png`` (z and pitch std per
    error bin, nominal against occlusion at the severity where occlusion costs most). Returns the report
    (``samples``: each configuration's posterior samples per prediction, ``samples`` or its own ``config.samples``).
    ``nominal_items``: per configuration name, its nominal test items sampled from the same posterior and seed
    (``laplace_step.run_uncertainty(items=...)``), used where they hold as many samples as the sweep draws;
    the others are sampled here."""
    out.mkdir(parents=True, exist_ok=True)
    plan = sweep_cells(corruption, sets, severities)
    cells, fig5 = [], {}
    bar = tqdm(total=len(runs) * (len(plan) + 1), desc="sweep", disable=not progress)
    for config, model, post in runs:
        reuse = (nominal_items or {}).get(config.name)
        if reuse and all(u.samples.mean.shape[0] == (samples or config.samples) for u in reuse):
            nominal = reuse
        else:
            nominal = condition_items(post, model, config, data.test,
                                      {n: torch.ones(s.frames - 1, dtype=torch.bool) for n, s in data.test.items()},
                                      "nominal", samples=samples)
        bar.update()
        worst = None
        for name, degradation, severity in plan:
            items = degraded_items(data, model, post, config, degradation, name, samples=samples)
            s = summarise(items, nominal, paths=False)
            for d, label in enumerate(POSE_LABELS):
                cells.append({"configuration": config.name, "corruption": name, "severity": severity, "output": label,
                              "error_ratio": s["error_ratio"][d], "std_ratio": s["std_ratio"][d],
                              "epistemic_std_ratio": s["epistemic_std_ratio"][d], "z_rms": s["z_rms"][d],
                              "nominal_z_rms": s["nominal_z_rms"][d], "intervals": s["intervals"]})
            cost = float(np.mean(s["error_ratio"]))
            if name == "occlusion" and (worst is None or cost > worst[0]):
                worst = (cost, severity, items)
            bar.update()
        if worst is not None:
            _, severity, items = worst
            hit = torch.cat([u.hits for u in items]).numpy()
            pooled = [(torch.cat([u.error for u in group]).numpy(), torch.cat([u.std for u in group]).numpy())
                      for group in (nominal, items)]
            fig = plot_error_boxes(pooled[0], tuple(a[hit] for a in pooled[1]), {"z-translation (m)": 2,
                                                                                  "pitch rx (rad)": 3},
                                   labels=("nominal (all intervals)", f"occlusion {severity} (hit intervals)"))
            fig5[config.name] = {"severity": severity, "file": f"fig5_{config.name}.png"}
            _save(fig, out / f"fig5_{config.name}.png")
    bar.close()
    _save(plot_sweep(cells), out / "sweep.png")
    report = {"samples": {config.name: samples or config.samples for config, _, _ in runs},
              "min_intervals": MIN_INTERVALS, "checks": sweep_checks(cells), "fig5": fig5, "cells": cells}
    (out / "sweep.json").write_text(json.dumps(report, indent=1))
    return report


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def sweep_markdown(report: dict) -> str:
    """The sweep as a table: per configuration, corruption and severity, the six outputs' ratios."""
    lines = ["| configuration | corruption | severity | hit intervals | error ratio | std ratio | epistemic std ratio "
             "| z_rms |", "|---|---|---|---|---|---|---|---|"]
    groups: dict[tuple, list[dict]] = {}
    for c in report["cells"]:
        key = (c["configuration"], c["corruption"], json.dumps(c["severity"]))
        groups.setdefault(key, []).append(c)
    for (conf, name, sev), cs in groups.items():
        f = lambda k: " ".join(f"{c[k]:.2f}" for c in cs)  # noqa: E731
        sev_text = ", ".join(f"{k} = {v:g}" for k, v in json.loads(sev).items())
        lines.append(f"| {conf} | {name} | {sev_text} | {cs[0]['intervals']} | {f('error_ratio')} | {f('std_ratio')} "
                     f"| {f('epistemic_std_ratio')} | {f('z_rms')} |")
    lines += ["", "Checks: `" + json.dumps(report["checks"]) + "`"]
    return "\n".join(lines)
