"""Matplotlib figures for uncertainty. Every function returns a ``Figure`` and never calls ``show()``."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy() if hasattr(t, "detach") else np.asarray(t)


def plot_band(x, mean, std, k: float = 2.0, x_train=None, y_train=None, truth=None,
              title: str | None = None, ax=None) -> Figure:
    """1-D predictive: ``mean ± k·std`` over sorted ``x`` ``[M]``, with optional data and truth.

    Draws into ``ax`` when given (e.g. one panel of a larger figure), else into a new figure.
    """
    x, mean, std = _np(x), _np(mean), _np(std)
    order = np.argsort(x)
    x, mean, std = x[order], mean[order], std[order]
    if ax is None:
        fig, ax = plt.subplots(figsize=(8, 4))
    else:
        fig = ax.figure
    ax.fill_between(x, mean - k * std, mean + k * std, color="tab:blue", alpha=0.25,
                    label=f"mean ± {k:g}σ")
    ax.plot(x, mean, color="tab:blue", lw=2, label="predictive mean")
    if truth is not None:
        ax.plot(x, _np(truth)[order], color="tab:green", lw=1.5, ls="--", label="truth")
    if x_train is not None and y_train is not None:
        ax.scatter(_np(x_train), _np(y_train), s=6, color="k", alpha=0.6, label="training data")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    if title:
        ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return fig


def plot_calibration(mean, variance, target, n_levels: int = 19, title: str | None = None) -> Figure:
    """Observed coverage of central intervals against their nominal level (the diagonal is calibrated)."""
    import torch

    from .metrics import coverage, miscalibration_area

    mean, variance, target = (torch.as_tensor(t) for t in (mean, variance, target))
    levels = torch.linspace(0, 1, n_levels + 2, dtype=mean.dtype)[1:-1]
    cov = coverage(mean, variance, target, levels)
    area = float(miscalibration_area(mean, variance, target))
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    ax.plot([0, 1], [0, 1], color="0.5", ls="--", label="calibrated")
    ax.plot(_np(levels), _np(cov), marker="o", color="tab:blue", label=f"observed (area {area:.3f})")
    ax.set_xlabel("nominal level of the central interval")
    ax.set_ylabel("fraction of targets inside")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(title or "Calibration")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return fig


def _trials(study):
    import optuna

    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not done:
        raise ValueError("the study has no completed trial to plot")
    return done


def plot_tuning_history(study, title: str | None = None) -> Figure:
    """Objective of each completed trial and the best value so far, against the trial number."""
    done = _trials(study)
    num = np.array([t.number for t in done])
    val = np.array([t.value for t in done])
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.scatter(num, val, s=12, color="tab:blue", label="trial")
    ax.step(num, np.minimum.accumulate(val), where="post", color="tab:red", label="best so far")
    ax.set_xlabel("trial")
    ax.set_ylabel("objective (lower is better)")
    ax.set_title(title or "Tuning history")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_tuning_landscape(study, title: str | None = None) -> Figure:
    """Trials in the (log10 N, log10 τ) plane coloured by objective; the best one starred."""
    done = _trials(study)
    ln = np.array([t.params["log10_scale"] for t in done])
    lt_ = np.array([t.params["log10_prior"] for t in done])
    val = np.array([t.value for t in done])
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    lo, hi = np.percentile(val, [0, 90])
    sc = ax.scatter(ln, lt_, c=np.clip(val, lo, hi), cmap="viridis_r", s=30, edgecolors="k", linewidths=0.3)
    b = int(np.argmin(val))
    ax.scatter([ln[b]], [lt_[b]], marker="*", s=250, color="tab:red", edgecolors="k", label="best")
    fig.colorbar(sc, ax=ax, label="objective (clipped at 90th percentile)")
    ax.set_xlabel("log10 N (scale)")
    ax.set_ylabel("log10 τ (prior precision)")
    ax.set_title(title or "Tuning landscape")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return fig


def plot_evidence_landscape(posterior, decades: float = 2.0, points: int = 41, title: str | None = None) -> Figure:
    """``log Z(τ, σ²)`` of ``posterior`` (its ``log_evidence`` at its N) on a log grid ``decades`` either side of
    its current (τ, σ²), which is starred: where :func:`laplace_toolkit.tune` put it."""
    t0, s0 = np.log10(posterior.prior_precision), np.log10(posterior.noise_scale)
    ts = np.linspace(t0 - decades, t0 + decades, points)
    ss = np.linspace(s0 - decades, s0 + decades, points)
    Z = np.array([[posterior.log_evidence(None, 10.0 ** t, 10.0 ** s) for t in ts] for s in ss])
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    top = Z.max()
    levels = top - np.array([200.0, 100, 50, 20, 10, 5, 2, 1, 0.5, 0])  # increasing
    cs = ax.contourf(ts, ss, np.clip(Z, top - 200, None), levels=levels, cmap="viridis")
    fig.colorbar(cs, ax=ax, label="log evidence")
    ax.scatter([t0], [s0], marker="*", s=250, color="tab:red", edgecolors="k", label="tuned")
    ax.set_xlabel("log10 τ (prior precision)")
    ax.set_ylabel("log10 σ² (noise level)")
    ax.set_title(title or "Laplace evidence")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return fig
