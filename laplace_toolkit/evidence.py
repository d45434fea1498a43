"""Maximising the Laplace evidence ``Posterior.log_evidence`` over τ and the noise level σ² (no validation data).

``log Z(τ, σ²) = (N/n)·log p(D | θ*; σ²) + (P/2) log τ − (τ/2)‖θ*‖² − ½ log det(N·F/σ² + τI)`` costs O(P) per
evaluation from the stored curvature (the Fisher scales with the likelihood precision 1/σ², so no pass over the
data is repeated). It is smooth in ``(log τ, log σ²)``: τ is first maximised alone by a log-grid and
golden-section refinement, then a few rounds of the same over each coordinate in turn reach the ridge, and
Nelder–Mead polishes both together to ``tol`` decades. With a prior precision per layer
(:func:`maximise_layer_evidence`) L-BFGS-B climbs from that maximum with autograd gradients.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Callable

import torch
from scipy import optimize

from .layer_prior import layer_evidence, layer_groups, layer_log_evidence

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


def widened_noise_range(posterior: "Posterior", s2: float) -> tuple[float, float]:
    """:func:`noise_range` widened to ``NOISE_DECADES`` either side of ``s2`` too (a validation residual's σ²,
    which an interpolating MAP's training residual can lie far below)."""
    lo, hi = noise_range(posterior)
    if not (s2 > 0 and math.isfinite(s2)):
        return lo, hi
    return min(lo, s2 * 10 ** -NOISE_DECADES), max(hi, s2 * 10 ** NOISE_DECADES)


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


@dataclass
class SearchBox:
    """The box ``tune``'s deterministic strategies search, ``z = (log10 τ, log10 σ²)`` (``(log10 τ,)`` when σ²
    stays): τ within ``prior_bounds``, σ² within ``noise_bounds`` (default :func:`noise_range`)."""

    posterior: "Posterior"
    prior_bounds: tuple[float, float]
    learn_noise: bool
    noise_bounds: tuple[float, float] | None = None

    @property
    def bounds(self) -> list[tuple[float, float]]:
        lo, hi = (math.log10(b) for b in self.prior_bounds)
        n_lo, n_hi = (math.log10(b) for b in self.noise_bounds or noise_range(self.posterior))
        return [(lo, hi), (n_lo, n_hi)][:2 if self.learn_noise else 1]

    def point(self, z) -> tuple[float, float]:
        """``(τ, σ²)`` of ``z``."""
        return 10.0 ** z[0], 10.0 ** z[1] if self.learn_noise else self.posterior.noise_scale

    def clip(self, tau: float, s2: float) -> list[float]:
        """``[log10 τ, log10 σ²]`` clipped to the box's bounds."""
        return [min(max(math.log10(v), lo), hi) for v, (lo, hi) in zip((tau, s2), self.bounds)]

    def minimise(self, f: Callable[[float, float], float], starts: list[tuple[float, float]],
                 tol: float = 1e-4) -> tuple[float, float, float]:
        """``(τ, σ², f)`` minimising ``f(τ, σ²)`` by Nelder–Mead from each start to ``tol`` decades and ``tol²/10``
        in ``f`` (non-finite values count as 1e300)."""
        def g(z) -> float:
            value = f(*self.point(z))
            return value if math.isfinite(value) else 1e300

        best: tuple[float, list[float]] | None = None
        for start in starts:
            z0 = self.clip(*start)
            res = optimize.minimize(g, z0, method="Nelder-Mead", bounds=self.bounds,
                                    options={"xatol": tol, "fatol": tol * tol / 10, "maxiter": 400})
            candidate = (float(res.fun), list(res.x)) if res.fun <= g(z0) else (g(z0), z0)
            if best is None or candidate[0] < best[0]:
                best = candidate
        assert best is not None
        return (*self.point(best[1]), best[0])


@dataclass
class LayerEvidenceMaximum:
    """The maximiser ``({layer: τ_l}, σ²)`` of the evidence with a prior precision per layer and ``log Z`` there."""

    layer_prior_precision: dict[str, float]
    noise_scale: float
    log_evidence: float


#: central-difference step in ln σ² for the derivatives of ``log p(D|θ*; σ²)`` and of ``c(σ²)``
NOISE_STEP = 1e-5


def maximise_layer_evidence(posterior: "Posterior", prior_range: tuple[float, float], scale: float | None = None,
                            learn_noise: bool = True, noise_bounds: tuple[float, float] | None = None,
                            max_iter: int = 500) -> LayerEvidenceMaximum:
    """The ``({layer: τ_l}, σ²)`` maximising :func:`laplace_toolkit.layer_prior.layer_log_evidence`, each τ_l within
    ``prior_range`` and σ² within ``noise_bounds`` (default :func:`noise_range`); σ² stays without ``learn_noise``.

    L-BFGS-B over ``(ln τ_l, ln σ²)`` from the maximum of the one-τ evidence (:func:`maximise_evidence`), with the
    gradient by autograd through the log-determinant (a float64 Cholesky factor per evaluation for a full block,
    O(P³); closed form and O(P) for diagonal and Kronecker blocks) and central differences in ln σ² of the two
    scalar functions ``log p(D|θ*; σ²)`` and ``N·c(σ²)``."""
    groups = layer_groups(posterior.names)
    N = posterior.scale if scale is None else float(scale)
    one = copy.copy(posterior)  # the same posterior with one τ for all layers
    one.hyperparameters = posterior.hyperparameters.with_layer_priors(None)
    start = maximise_evidence(one, prior_range, N, learn_noise, noise_bounds)
    bounds = [(math.log(prior_range[0]), math.log(prior_range[1]))] * len(groups)
    if learn_noise:
        bounds.append(tuple(math.log(b) for b in (noise_bounds or noise_range(posterior))))  # type: ignore[arg-type]
    z0 = [math.log(start.prior_precision)] * len(groups) + ([math.log(start.noise_scale)] if learn_noise else [])
    fixed_s2 = start.noise_scale if learn_noise else posterior.noise_scale
    tempered_ll = lambda v: (N / posterior.num_train) * posterior.likelihood.log_likelihood(  # noqa: E731
        posterior.residuals, math.exp(v))
    curvature = lambda v: posterior.curvature_scale(N, math.exp(v))  # noqa: E731

    def negative(z):
        v = float(z[-1]) if learn_noise else math.log(fixed_s2)
        u = torch.tensor(z[:len(groups)], dtype=torch.float64, requires_grad=True)
        Nc = torch.tensor(curvature(v), dtype=torch.float64, requires_grad=True)
        value = layer_evidence(posterior, u, Nc, N, math.exp(v))
        value.backward()
        grad = u.grad.tolist()  # type: ignore[union-attr]
        if learn_noise:
            h = NOISE_STEP
            d_ll = (tempered_ll(v + h) - tempered_ll(v - h)) / (2 * h)
            d_nc = (curvature(v + h) - curvature(v - h)) / (2 * h)
            grad.append(d_ll + float(Nc.grad) * d_nc)  # type: ignore[arg-type]
        return -float(value.detach()), [-g for g in grad]

    res = optimize.minimize(negative, z0, jac=True, method="L-BFGS-B", bounds=bounds,
                            options={"maxiter": max_iter, "ftol": 1e-15, "gtol": 1e-9})
    z = list(res.x) if -res.fun >= -negative(z0)[0] else z0
    s2 = math.exp(z[-1]) if learn_noise else fixed_s2
    taus = {k: math.exp(t) for k, t in zip(groups, z)}
    return LayerEvidenceMaximum(taus, s2, layer_log_evidence(posterior, taus, N, s2))


@dataclass
class OutputNoiseMaximum:
    """The maximiser ``(τ, [σ_d²])`` of the evidence with each output's noise and ``log Z`` there."""

    prior_precision: float
    noise_variance: list[float]
    log_evidence: float


def maximise_output_noise_evidence(posterior: "Posterior", prior_range: tuple[float, float],
                                   scale: float | None = None, learn_prior: bool = True,
                                   tol: float = 1e-6) -> OutputNoiseMaximum:
    """The ``(τ, σ_d²)`` maximising ``log Z`` with the noise ``σ_d²`` of each output d, i.e. the likelihood's
    precisions ``1/σ_d²`` and the curvature ``F = Σ_d F_d/σ_d²`` (a posterior fitted with ``output_noise=True``,
    :mod:`laplace_toolkit.output_noise`); τ within ``prior_range`` (kept without ``learn_prior``), each σ_d² within
    :data:`NOISE_DECADES` of the one-level maximum's, to ``tol`` decades.

    From the maximum with the ratios between the outputs fixed (:func:`maximise_evidence`), Nelder–Mead over
    ``(log10 τ, log10 σ_d²)``, restarted once from its result. Each evaluation recombines the curvature
    (diagonal O(D·P), Kronecker O(out³ + in³) per layer, full one O(P³) eigendecomposition)."""
    oc = posterior.output_curvature
    if oc is None:
        raise ValueError("this posterior holds no per-output curvature: fit it with "
                         "fit_laplace(..., output_noise=True)")
    N = posterior.scale if scale is None else float(scale)
    trial = copy.copy(posterior)
    trial.hyperparameters = posterior.hyperparameters.with_layer_priors(None)
    if learn_prior:
        start = maximise_evidence(trial, prior_range, N)
        tau0, s0 = start.prior_precision, start.noise_scale
    else:
        tau0, s0 = posterior.prior_precision, posterior.noise_scale
    likelihood: Any = posterior.likelihood
    v0 = (s0 / likelihood.ratios(oc.precision)).tolist()  # σ_d² = σ²/λ_d

    def evidence(tau: float, log_v: list[float]) -> float:
        v = torch.tensor([10.0 ** t for t in log_v], dtype=torch.float64)
        trial.likelihood = replace(likelihood, precision=1.0 / v)
        trial.base_blocks = oc.blocks(1.0 / v)
        return trial.log_evidence(N, tau, 1.0)

    bounds = [(math.log10(v) - NOISE_DECADES, math.log10(v) + NOISE_DECADES) for v in v0]
    if learn_prior:
        bounds = [(math.log10(prior_range[0]), math.log10(prior_range[1]))] + bounds
        f = lambda z: -evidence(10.0 ** z[0], list(z[1:]))  # noqa: E731
        z = [math.log10(tau0)] + [math.log10(v) for v in v0]
    else:
        f = lambda z: -evidence(tau0, list(z))  # noqa: E731
        z = [math.log10(v) for v in v0]
    value = f(z)
    for _ in range(2):
        res = optimize.minimize(f, z, method="Nelder-Mead", bounds=bounds,
                                options={"xatol": tol, "fatol": 1e-11, "maxiter": 20000, "maxfev": 20000})
        if float(res.fun) <= value:
            z, value = list(res.x), float(res.fun)
    tau, log_v = (10.0 ** float(z[0]), z[1:]) if learn_prior else (tau0, z)
    return OutputNoiseMaximum(float(tau), [10.0 ** float(t) for t in log_v], -value)
