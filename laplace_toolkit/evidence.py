"""Choosing τ by the Laplace evidence ``Posterior.log_evidence`` (no validation data needed).

``log Z(τ) = const + (P/2) log τ − (τ/2)‖θ*‖² − ½ log det(N·F + τI)`` is smooth and unimodal in ``log τ`` for a
diagonal or KFAC posterior, so a grid over the range followed by golden-section refinement finds its
maximum in a few hundred O(P) evaluations.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .posterior import Posterior

GRID_POINTS_PER_DECADE = 20


def maximise_evidence(posterior: "Posterior", prior_range: tuple[float, float], scale: float | None = None,
                      tol: float = 1e-4) -> tuple[float, float]:
    """``(τ, log Z)`` maximising ``posterior.log_evidence(scale, τ)`` over ``prior_range`` (log-uniform)."""
    lo, hi = math.log10(prior_range[0]), math.log10(prior_range[1])
    n = max(3, int((hi - lo) * GRID_POINTS_PER_DECADE) + 1)
    grid = [lo + (hi - lo) * i / (n - 1) for i in range(n)]
    f = lambda t: posterior.log_evidence(scale, 10.0 ** t)  # noqa: E731
    values = [f(t) for t in grid]
    best = max(range(n), key=lambda i: values[i])
    a, b = grid[max(best - 1, 0)], grid[min(best + 1, n - 1)]
    phi = (math.sqrt(5) - 1) / 2
    c, d = b - phi * (b - a), a + phi * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol:
        if fc > fd:
            b, d, fd = d, c, fc
            c = b - phi * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + phi * (b - a)
            fd = f(d)
    t = (a + b) / 2
    value = f(t)
    if values[best] > value:
        t, value = grid[best], values[best]
    return 10.0 ** t, value
