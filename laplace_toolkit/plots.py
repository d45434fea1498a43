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
              title: str | None = None) -> Figure:
    """1-D predictive: ``mean ± k·std`` over sorted ``x`` ``[M]``, with optional data and truth."""
    x, mean, std = _np(x), _np(mean), _np(std)
    order = np.argsort(x)
    x, mean, std = x[order], mean[order], std[order]
    fig, ax = plt.subplots(figsize=(8, 4))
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
