"""Figures of the VIO showcase (PNG, Agg): the paper's Fig. 2 (trajectories), Fig. 4 (±2σ region), Fig. 5
(uncertainty against error), a calibration curve and the training curves.

Trajectories are drawn top-down in KITTI's camera frame (x right, z forward), ground truth in green as in
the paper.
"""

from __future__ import annotations

import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Patch, Polygon  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from laplace_toolkit.plots import plot_calibration  # noqa: E402

from .models import DISPLAY_NAMES  # noqa: E402
from .uncertainty import prediction_radius  # noqa: E402

GT_COLOUR = "tab:green"
MODEL_COLOURS = {"mha": "tab:red", "mha_nll": "tab:brown", "soft": "tab:blue", "vinet": "tab:orange",
                 "deepvo": "tab:purple", "constant velocity": "0.55"}
NOMINAL_COLOUR, DEGRADED_COLOUR = "tab:green", "tab:blue"


def _xz(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return poses[:, 0, 3], poses[:, 2, 3]


def plot_trajectories(trajectories: dict[str, dict[str, dict[str, np.ndarray]]], ground_truth: dict[str, np.ndarray],
                      sequence: str, degradations=("nominal", "vision")) -> Figure:
    """Top-down trajectories of every model against ground truth, one panel per degradation (Fig. 2)."""
    fig, axes = plt.subplots(1, len(degradations), figsize=(5.2 * len(degradations), 5.0), squeeze=False)
    for ax, deg in zip(axes[0], degradations):
        ax.plot(*_xz(ground_truth[sequence]), color=GT_COLOUR, lw=2.5, label="ground truth")
        for kind, by_deg in trajectories.items():
            if deg in by_deg and sequence in by_deg[deg]:
                ax.plot(*_xz(by_deg[deg][sequence]), color=MODEL_COLOURS.get(kind), lw=1.3,
                        ls="--" if kind == "constant velocity" else "-", label=DISPLAY_NAMES.get(kind, kind))
        ax.plot(0, 0, "ko", ms=4)
        ax.set_title(f"sequence {sequence}, {deg}")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0][0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    return fig


def _band(x: np.ndarray, z: np.ndarray, cov_xz: np.ndarray, k: float = 2.0) -> np.ndarray:
    """Polygon (2n, 2) around the path offset by ±k σ along the local normal (σ² = nᵀ Σ n)."""
    d = np.gradient(np.stack([x, z], 1), axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    normal = np.stack([-d[:, 1], d[:, 0]], 1)
    sigma = np.sqrt(np.einsum("ni,nij,nj->n", normal, cov_xz, normal))
    left = np.stack([x, z], 1) + k * sigma[:, None] * normal
    right = np.stack([x, z], 1) - k * sigma[:, None] * normal
    return np.concatenate([left, right[::-1]])


def plot_uncertain_trajectory(samples: np.ndarray, ground_truth: np.ndarray, title: str, k: float = 2.0,
                              ax=None) -> Figure:
    """Mean of sampled trajectories (S, F, 4, 4) with a shaded ±kσ region, against ground truth (Fig. 4).

    The band is drawn ±rσ across the mean path (σ² = nᵀ Σ n, Σ the sampled x-z covariance, n the normal; r the
    :func:`~examples.vio_mha.uncertainty.prediction_radius` of S samples for ±kσ, 2.53 for S = 10, k = 2);
    ``SequenceUncertainty.band_coverage`` counts a frame inside when its ground truth lies in that ellipse."""
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(5.5, 5.0))
    p = samples[:, :, [0, 2], 3]  # (S, F, 2)
    mean = p.mean(0)
    centred = p - mean
    cov = np.einsum("sni,snj->nij", centred, centred) / (len(p) - 1)
    r = prediction_radius(len(p), k)
    ax.add_patch(Polygon(_band(mean[:, 0], mean[:, 1], cov, r), closed=True, facecolor="0.6", alpha=0.45,
                         edgecolor="none", label=f"±{k:g}σ for {len(p)} paths (±{r:.2f} sample σ)"))
    ax.plot(*_xz(ground_truth), color=GT_COLOUR, lw=2.2, label="ground truth")
    ax.plot(mean[:, 0], mean[:, 1], color=MODEL_COLOURS["mha"], lw=1.4, label=f"mean of {len(p)} sampled paths")
    ax.set_title(title)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    if fig is not None:
        fig.tight_layout()
    return fig if fig is not None else ax.figure


def plot_error_boxes(nominal: tuple[np.ndarray, np.ndarray], degraded: tuple[np.ndarray, np.ndarray],
                     dims: dict[str, int], bins: int = 5, labels: tuple[str, str] = ("nominal", "degraded")) -> Figure:
    """Box plots of predicted std per error bin, nominal (green) vs degraded (blue) (Fig. 5).

    ``nominal``, ``degraded``: (errors (n, 6), stds (n, 6)); ``dims``: {label: output index}; ``labels``: the
    legend's names of the two. Bins are quantiles of the pooled errors of each output.
    """
    fig, axes = plt.subplots(1, len(dims), figsize=(5.5 * len(dims), 4.2), squeeze=False)
    for ax, (label, d) in zip(axes[0], dims.items()):
        pooled = np.concatenate([nominal[0][:, d], degraded[0][:, d]])
        edges = np.quantile(pooled, np.linspace(0, 1, bins + 1))
        edges[-1] += 1e-12
        positions, data, colours = [], [], []
        for b in range(bins):
            for j, (err, std) in enumerate((nominal, degraded)):
                m = (err[:, d] >= edges[b]) & (err[:, d] < edges[b + 1])
                data.append(std[m, d] if m.any() else np.array([np.nan]))
                positions.append(b * 3 + j)
                colours.append(NOMINAL_COLOUR if j == 0 else DEGRADED_COLOUR)
        box = ax.boxplot(data, positions=positions, widths=0.8, patch_artist=True, showfliers=False)
        for patch, c in zip(box["boxes"], colours):
            patch.set_facecolor(c)
            patch.set_alpha(0.6)
        ax.set_xticks([b * 3 + 0.5 for b in range(bins)])
        ax.set_xticklabels([f"{edges[b]:.2g}–{edges[b + 1]:.2g}" for b in range(bins)], rotation=20, fontsize=8)
        ax.set_xlabel(f"absolute error of {label}")
        ax.set_ylabel(f"predicted std of {label}")
        ax.grid(alpha=0.3, axis="y")
        ax.legend(handles=[Patch(color=NOMINAL_COLOUR, alpha=0.6, label=labels[0]),
                           Patch(color=DEGRADED_COLOUR, alpha=0.6, label=labels[1])], fontsize=8, loc="upper left")
    fig.tight_layout()
    return fig


SWEEP_COLOURS = {"occlusion": "tab:blue", "noise_blur": "tab:orange", "missing_images": "tab:red",
                 "gyro_bias": "tab:purple", "accel_noise": "tab:brown", "missing_imu": "tab:olive"}


def plot_sweep(cells: list[dict], min_intervals: int = 100) -> Figure:
    """The severity sweep: per configuration a panel of std ratio against error ratio (log-log), one point per
    corruption × severity × output (larger: harsher; hollow: fewer than ``min_intervals`` hit intervals),
    the diagonal (a std that widens exactly as the error grows) and the ±0.75× tracking line. ``cells``:
    the ``sweep.json`` cells; for an epistemic-only configuration the std ratio is the epistemic one."""
    configs = list(dict.fromkeys(c["configuration"] for c in cells))
    fig, axes = plt.subplots(1, len(configs), figsize=(5.6 * len(configs), 5.0), squeeze=False)
    for ax, conf in zip(axes[0], configs):
        mine = [c for c in cells if c["configuration"] == conf]
        ranks: dict[str, list] = {}
        for c in mine:
            ranks.setdefault(c["corruption"], [])
            key = json.dumps(c["severity"], sort_keys=True)
            if key not in ranks[c["corruption"]]:
                ranks[c["corruption"]].append(key)
        values = [v for c in mine for v in (c["error_ratio"], c["std_ratio"]) if v > 0 and np.isfinite(v)]
        lo, hi = min(values + [0.9]) / 1.05, max(values + [1.1]) * 1.05
        ax.plot([lo, hi], [lo, hi], color="k", lw=1, label="std ratio = error ratio")
        ax.plot([lo, hi], [0.75 * lo, 0.75 * hi], color="k", lw=0.8, ls=":", label="0.75 × error ratio")
        for name, keys in ranks.items():
            for rank, key in enumerate(keys):
                pts = [c for c in mine if c["corruption"] == name and json.dumps(c["severity"], sort_keys=True) == key]
                few = pts[0]["intervals"] < min_intervals
                colour = SWEEP_COLOURS.get(name, "0.4")
                ax.scatter([c["error_ratio"] for c in pts], [c["std_ratio"] for c in pts], s=18 + 22 * rank,
                           facecolors="none" if few else colour, edgecolors=colour, alpha=0.8,
                           label=name if rank == 0 else None)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlim(lo, hi)
        ax.set_ylim(lo, hi)
        ax.set_xlabel("RMS error ratio, hit intervals degraded / undegraded")
        ax.set_ylabel("RMS std ratio (same intervals)")
        ax.set_title(f"{conf}: does the std widen as the error grows?")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return fig


def plot_training(histories: dict[str, dict]) -> Figure:
    """Training and validation loss per epoch of every model: the paper's loss (log scale) on the left, the
    Gaussian NLL of the networks that predict their noise (``…_nll``, it can be negative) on the right."""
    nll = {k: h for k, h in histories.items() if k.endswith("_nll")}
    fig, axes = plt.subplots(1, 2 if nll else 1, figsize=(11.0 if nll else 6.5, 4.2), squeeze=False)
    panels = [({k: h for k, h in histories.items() if k not in nll}, "loss per window (paper's eq. 7)", True)]
    if nll:
        panels.append((nll, "Gaussian NLL per window (fine-tuned from MHA)", False))
    for ax, (group, label, log) in zip(axes[0], panels):
        for kind, h in group.items():
            c = MODEL_COLOURS.get(kind)
            ax.plot(range(1, len(h["train"]) + 1), h["train"], color=c, lw=1.2, label=f"{DISPLAY_NAMES[kind]} train")
            ax.plot(range(1, len(h["val"]) + 1), h["val"], color=c, lw=1.2, ls="--",
                    label=f"{DISPLAY_NAMES[kind]} val")
        if log:
            ax.set_yscale("log")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("epoch")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig


__all__ = ["plot_calibration", "plot_error_boxes", "plot_sweep", "plot_training", "plot_trajectories",
           "plot_uncertain_trajectory"]
