"""Evaluation of trained networks on test sequences under the degradation presets, in the paper's table layout."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .data.degrade import DEGRADATIONS, degrade_split
from .data.windows import SequenceTensors, contiguous_windows, stack_windows
from .geometry import integrate
from .kitti_metrics import SequenceResult, evaluate_sequences, json_safe
from .models import DISPLAY_NAMES, OdometryNet, count_parameters

CONSTANT_VELOCITY = "constant velocity"


def window_batches(seq: SequenceTensors, window: int, batch_size: int):
    """Yield ((images, imu), targets, starts) over contiguous windows, in order."""
    windows = contiguous_windows(seq.frames, window)
    groups: list[list[tuple[int, int]]] = []
    for w in windows:
        if groups and len(groups[-1]) < batch_size and groups[-1][0][1] == w[1]:
            groups[-1].append(w)
        else:
            groups.append([w])
    for group in groups:
        (images, imu), targets = stack_windows([seq.window(s, ln) for s, ln in group])
        yield (images, imu), targets, [s for s, _ in group]


@torch.no_grad()
def predict_relative(model: OdometryNet, seq: SequenceTensors, window: int = 10, batch_size: int = 16,
                     device: str = "cpu") -> torch.Tensor:
    """Relative poses (F−1, 6) predicted over contiguous windows of ``seq``."""
    model.eval()
    out = []
    for (images, imu), _, _ in window_batches(seq, window, batch_size):
        out.append(model.poses(model(images.to(device), imu.to(device))).cpu().flatten(0, 1))
    return torch.cat(out)


def to_trajectory(relative: torch.Tensor) -> np.ndarray:
    """Absolute poses (F, 4, 4) from relative poses (F−1, 6), starting at the identity."""
    return integrate(relative.double()).numpy()


def constant_velocity(seq: SequenceTensors, motion: torch.Tensor) -> torch.Tensor:
    """The reference that knows no sensor: the mean training motion ``motion`` (6,) at every frame."""
    return motion.expand(seq.frames - 1, 6).clone()


@dataclass
class Evaluation:
    """Metrics and trajectories: ``results[model][degradation] = (per-sequence, pooled)``."""

    results: dict[str, dict[str, tuple[list[SequenceResult], SequenceResult]]] = field(default_factory=dict)
    trajectories: dict[str, dict[str, dict[str, np.ndarray]]] = field(default_factory=dict)
    ground_truth: dict[str, np.ndarray] = field(default_factory=dict)
    parameters: dict[str, tuple[int, str]] = field(default_factory=dict)
    imu_gaps: dict[str, int] = field(default_factory=dict)  # per test sequence: intervals across an OXTS gap


def evaluate_models(models: dict[str, OdometryNet], test: dict[str, SequenceTensors], motion: torch.Tensor,
                    degradations=tuple(DEGRADATIONS), window: int = 10, device: str = "cpu") -> Evaluation:
    """Every model (and the constant-velocity reference) × every degradation preset × every test sequence.

    Each preset degrades each test sequence once (``degrade_split``, seeded per sequence), for all models.
    """
    ev = Evaluation(ground_truth={n: s.poses for n, s in test.items()},
                    imu_gaps={n: int(np.asarray(s.imu_gaps).sum()) for n, s in test.items()})
    everyone = {**models, CONSTANT_VELOCITY: None}
    for kind, model in everyone.items():
        ev.results[kind], ev.trajectories[kind] = {}, {}
        if model is not None:
            fusion = model.fusion_parameters()
            ev.parameters[kind] = (count_parameters(model), "–" if kind in ("deepvo", "vinet") else f"{fusion:,}")
    for deg in degradations:
        degraded = degrade_split(test, deg)[0]
        for kind, model in everyone.items():
            trajs = {}
            for name, seq in degraded.items():
                rel = constant_velocity(seq, motion) if model is None else predict_relative(model, seq, window,
                                                                                            device=device)
                trajs[name] = to_trajectory(rel)
            ev.trajectories[kind][deg] = trajs
            ev.results[kind][deg] = evaluate_sequences({n: (test[n].poses, trajs[n]) for n in test})
    return ev


def _cell(value: float) -> str:
    return "N/A" if value is None or math.isnan(value) else f"{value:.2f}"


def table_rows(ev: Evaluation) -> list[dict]:
    """One row per model: parameters and mean t_rel / r_rel per degradation (DeepVO: N/A under inertial)."""
    rows = []
    for kind, by_deg in ev.results.items():
        row = {"model": DISPLAY_NAMES.get(kind, kind)}
        total, fusion = ev.parameters.get(kind, (None, "–"))
        row["total_params"] = f"{total:,}" if total else "–"
        row["fusion_params"] = fusion
        for deg, (_, pooled) in by_deg.items():
            na = kind == "deepvo" and deg == "inertial"
            row[f"{deg}_t_rel"] = None if na else pooled.t_rel
            row[f"{deg}_r_rel"] = None if na else pooled.r_rel
        rows.append(row)
    return rows


def table_markdown(ev: Evaluation) -> str:
    """The paper's table: Model, #Total param, #Fusion param, then t_rel (%) / r_rel (°/100 m) per preset."""
    rows = table_rows(ev)
    degs = list(next(iter(ev.results.values())))
    head = "| Model | #Total param | #Fusion param | " + " | ".join(f"{d.capitalize()} t_rel | {d.capitalize()} r_rel"
                                                               for d in degs) + " |"
    sep = "|" + "---|" * (3 + 2 * len(degs))
    lines = [head, sep]
    for r in rows:
        cells = [r["model"], r["total_params"], r["fusion_params"]]
        for d in degs:
            cells += [_cell(r[f"{d}_t_rel"]), _cell(r[f"{d}_r_rel"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def per_sequence_markdown(ev: Evaluation, degradation: str = "nominal") -> str:
    """t_rel / r_rel of every model on every test sequence for one preset."""
    names = list(ev.ground_truth)
    lines = ["| Model | " + " | ".join(f"{n} t_rel | {n} r_rel" for n in names) + " |",
             "|" + "---|" * (1 + 2 * len(names))]
    for kind, by_deg in ev.results.items():
        per = {r.name: r for r in by_deg[degradation][0]}
        cells = [DISPLAY_NAMES.get(kind, kind)] + [c for n in names for c in (_cell(per[n].t_rel), _cell(per[n].r_rel))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def gaps_note(ev: Evaluation) -> str:
    """A line flagging the test intervals whose IMU was interpolated across an OXTS gap (kept in the metric)."""
    flagged = {n: c for n, c in ev.imu_gaps.items() if c}
    if not flagged:
        return "No test interval spans an IMU gap."
    return ("IMU gaps (OXTS samples missing for over 25 ms; the IMU is interpolated across them and the intervals "
            "stay in the metric): " + ", ".join(f"sequence {n}: {c} intervals" for n, c in flagged.items()) + ".")


def write_tables(ev: Evaluation, out: str | Path) -> dict[str, Path]:
    """Write ``table.md``, ``table.csv`` and ``results.json`` (per sequence, per length) under ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"md": out / "table.md", "csv": out / "table.csv", "json": out / "results.json"}
    paths["md"].write_text(table_markdown(ev) + "\n\n" + gaps_note(ev) + "\n\nPer sequence, nominal:\n\n"
                           + per_sequence_markdown(ev) + "\n")
    rows = table_rows(ev)
    with open(paths["csv"], "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    payload = {kind: {deg: {"pooled": pooled.as_dict(), "sequences": [r.as_dict() for r in per]}
                      for deg, (per, pooled) in by_deg.items()} for kind, by_deg in ev.results.items()}
    paths["json"].write_text(json.dumps(json_safe(payload), indent=1))
    return paths
