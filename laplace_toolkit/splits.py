"""Validation splits that hold out input regions, so tuning sees inputs unlike the training ones."""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import Tensor


def region_split(scores: Sequence | np.ndarray | Tensor, val_fraction: float = 0.2, groups: bool | None = None,
                 side: str = "high", seed: int = 0) -> tuple[Tensor, Tensor]:
    """Split sample indices into (train, validation) by a per-sample score.

    Args:
        scores: one value per sample: a continuous score (a coordinate, a distance to the data, a time)
            or a group label (a cluster id, a sequence name, a degradation tag).
        val_fraction: the share of samples to hold out, in (0, 1).
        groups: treat ``scores`` as group labels (default: yes for strings and integers, no for floats).
            Whole groups go to validation, drawn at random with ``seed`` until ``val_fraction`` is reached;
            no group is ever in both splits.
        side: for continuous scores, hold out the ``"high"`` end, the ``"low"`` end, or ``"both"`` ends
            (half each).

    Returns ``(train_idx, val_idx)`` as sorted int64 tensors, e.g. for ``torch.utils.data.Subset``.
    """
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction!r}")
    values = scores.detach().cpu().numpy() if isinstance(scores, Tensor) else np.asarray(scores)
    if values.ndim != 1 or len(values) < 2:
        raise ValueError(f"scores must be 1-D with at least 2 samples, got shape {values.shape}")
    n = len(values)
    if groups is None:
        groups = not np.issubdtype(values.dtype, np.floating)
    if not groups and not np.isfinite(values.astype(np.float64)).all():
        bad = int((~np.isfinite(values.astype(np.float64))).sum())
        raise ValueError(f"scores must be finite: {bad} of {n} are NaN or inf (a NaN would sort to one end)")
    if groups:
        labels, inverse = np.unique(values, return_inverse=True)
        if len(labels) < 2:
            raise ValueError("a group split needs at least 2 groups")
        order = np.random.default_rng(seed).permutation(len(labels))
        counts = np.bincount(inverse, minlength=len(labels))
        chosen: list[int] = []
        held = 0
        for g in order:
            if held >= val_fraction * n or len(chosen) == len(labels) - 1:
                break
            chosen.append(g)
            held += counts[g]
        val = np.isin(inverse, chosen)
    else:
        k = max(1, int(round(val_fraction * n)))
        rank = np.argsort(values, kind="stable")
        if side == "high":
            picked = rank[n - k:]
        elif side == "low":
            picked = rank[:k]
        elif side == "both":
            picked = np.concatenate([rank[:k // 2], rank[n - (k - k // 2):]])
        else:
            raise ValueError(f"side must be 'high', 'low' or 'both', got {side!r}")
        val = np.zeros(n, dtype=bool)
        val[picked] = True
    idx = np.arange(n)
    return torch.from_numpy(idx[~val]), torch.from_numpy(idx[val])
