"""Maximising the Laplace evidence ``Posterior.log_evidence`` over τ and the noise level σ² (no validation data).

``log Z(τ, σ²) = (N/n)·log p(D | θ*; σ²) + (P/2) log τ − (τ/2)‖θ*‖² − ½ log det(N·F/σ² + τI)`` costs O(P) per
evaluation from the stored curvature (the Fisher scales with the likelihood precision 1/σ², so no pass over the
data is repeated). It is smooth in ``(log τ, log σ²)``: τ is first maximised alone by a log-grid and
golden-section refinement, then a few rounds of the same over each coordinate in turn reach the ridge, and
Nelder–Mead polishes both together to ``tol`` decades.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

from scipy import optimize

if TYPE_CHECKING:
    from .posterior import Posterior

GRID_POINTS_PER_DECADE = 20
#: alternating 1-D maximisations before the joint Nelder–Mead polish
COORDINATE_ROUNDS = 3
#: the noise level is searched within this many decades either side of the MAP residuals' σ²
NOISE_DECADES = 4.0


@dataclass
class EvidenceMaximum:
    """The maximiser ``(τ, σ²)`` and ``log Z`` there."""

    prior_precision: float
    noise_scale: float
    log_evidence: float


def maximise_1d(f: Callable[[float], float], lo: float, hi: float, tol: float = 1e-4) -> tuple[float, float]:
    """``(t, f(t))`` maximising ``f`` over ``[lo, hi]``: the best point of a grid, then golden-section search
    between its neighbours."""
    n = max(3, int((hi - lo) * GRID_POINTS_PER_DECADE) + 1)
    grid = [lo + (hi - lo) * i / (n - 1) for i in range(n)]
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
    return t, value


def noise_range(posterior: "Posterior") -> tuple[float, float]:
    """The default search range of σ²: ``NOISE_DECADES`` either side of the MAP residuals' maximum likelihood."""
    s2 = posterior.residual_noise_scale()
    return s2 * 10 ** -NOISE_DECADES, s2 * 10 ** NOISE_DECADES


def maximise_evidence(posterior: "Posterior", prior_range: tuple[float, float], scale: float | None = None,
                      learn_noise: bool = True, noise_bounds: tuple[float, float] | None = None,
                      tol: float = 1e-5, max_iter: int = 2000) -> EvidenceMaximum:
    """The ``(τ, σ²)`` maximising ``posterior.log_evidence(scale, τ, σ²)``; σ² stays at the posterior's value
    when ``learn_noise`` is false. τ within ``prior_range``, σ² within ``noise_bounds`` (default
    :func:`noise_range`), both log-uniform."""
    p_lo, p_hi = math.log10(prior_range[0]), math.log10(prior_range[1])
    s2 = posterior.noise_scale
    evidence = lambda lt, ls: posterior.log_evidence(scale, 10.0 ** lt, 10.0 ** ls)  # noqa: E731
    ls = math.log10(s2)
    lt, value = maximise_1d(lambda t: evidence(t, ls), p_lo, p_hi, tol)
    if learn_noise:
        n_lo, n_hi = (math.log10(b) for b in (noise_bounds or noise_range(posterior)))
        ls = min(max(ls, n_lo), n_hi)
        for _ in range(COORDINATE_ROUNDS):
            ls, _ = maximise_1d(lambda s: evidence(lt, s), n_lo, n_hi, tol)
            lt, value = maximise_1d(lambda t: evidence(t, ls), p_lo, p_hi, tol)
        res = optimize.minimize(lambda z: -evidence(z[0], z[1]), [lt, ls], method="Nelder-Mead",
                                bounds=[(p_lo, p_hi), (n_lo, n_hi)],
                                options={"xatol": tol, "fatol": 1e-12, "maxiter": max_iter})
        if -res.fun > value:
            (lt, ls), value = res.x, -float(res.fun)
    return EvidenceMaximum(10.0 ** lt, 10.0 ** ls, value)
