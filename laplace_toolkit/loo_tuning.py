"""``tune(post)``'s leave-one-out strategies, ``"loo"`` and ``"cluster_loo"``, in three steps:

1. (τ̂, σ̂²) = argmax log L_loo(τ, σ²), the leave-one-out likelihood of the training data (:mod:`.leave_one_out`;
   single samples or :data:`CLUSTER_FOLDS` clusters of them left out in turn), by Nelder–Mead from the best local
   maxima of a log grid (:func:`leave_one_out_maximum`);
2. with σ² tuned, each layer's τ_l raised :data:`LOO_PRIOR_STEP` of the way, in log τ, to the prior its weights
   support, ``max(P / ‖θ*‖², P_l / ‖θ*_l‖²)`` (:func:`toward_supported_layer_priors`);
3. where the MAP does not interpolate its training data (its interpolation ratio below
   :data:`.interpolation.INTERPOLATION_RATIO`), σ² = argmax_σ² log L_loo(τ_l, σ²) at the raised τ_l.

The constants below are the strategy's settings; docs/tuning.md has the measurements that chose them.
"""

from __future__ import annotations

import math
from dataclasses import replace

import torch
from scipy import optimize

from . import interpolation
from .evidence import SearchBox, noise_range
from .layer_prior import largest_supported_prior, layer_statistics
from .leave_one_out import LeaveOneOut, leave_one_out
from .posterior import Posterior

__all__ = ["CLUSTER_FOLDS", "CLUSTER_GRID_DECADES", "LOO_GRID_DECADES", "LOO_NOISE_GRID_DECADES", "LOO_PRIOR_STEP",
           "LOO_STARTS", "leave_one_out_maximum", "toward_supported_layer_priors", "toward_supported_prior",
           "tune_leave_one_out"]

#: ``"cluster_loo"`` leaves out this many clusters of training samples in turn
CLUSTER_FOLDS = 5
#: ... and starts from a grid this many decades apart (each of its points costs O(R² r / K), not O(R·r))
CLUSTER_GRID_DECADES = 1.0
#: ``"loo"`` and ``"cluster_loo"`` with σ² tuned move each layer's τ this fraction of the way, in log τ, up to the
#: larger of :func:`largest_supported_prior` and the layer's own (:func:`toward_supported_layer_priors`; never down;
#: 0 keeps the maximum): a likelihood of left-out training points asks for a wider prior than new points need
#: (docs/tuning.md, "Raising the prior halfway to the one the weights support")
LOO_PRIOR_STEP = 0.5
#: below the interpolation ratio :data:`.interpolation.INTERPOLATION_RATIO` (γ uses up less than 90 % of the
#: observations) σ² is then re-chosen at the raised τ, the leave-one-out likelihood's maximum over σ² alone: a log
#: grid this many decades apart over the noise box, then a bounded Brent search to 1e-4 decades between the best
#: point's neighbours; at or above it σ̂² is kept (docs/tuning.md, "The noise re-chosen where the MAP does not
#: interpolate")
LOO_NOISE_GRID_DECADES = 0.25
#: ``"loo"`` starts its Nelder–Mead searches on a grid this many decades apart in τ and σ²
LOO_GRID_DECADES = 0.5
#: ... and from this many of the grid's local maxima, the best first
LOO_STARTS = 3


def _raised(tau: float, t_max: float, upper: float, step: float) -> float:
    if step <= 0 or not math.isfinite(t_max) or t_max <= tau:
        return tau
    return min(tau * (t_max / tau) ** step, max(upper, tau))


def toward_supported_prior(post: Posterior, tau: float, upper: float = math.inf, step: float | None = None) -> float:
    """``τ^(1−step) · τ_max^step`` (``sqrt(τ · τ_max)`` at the default :data:`LOO_PRIOR_STEP` = 0.5) with ``τ_max`` =
    :func:`largest_supported_prior`, at most ``upper``, where ``τ_max > τ``; else ``τ`` itself (never lowered)."""
    return _raised(tau, largest_supported_prior(post), upper, LOO_PRIOR_STEP if step is None else float(step))


def toward_supported_layer_priors(post: Posterior, tau: float, upper: float = math.inf,
                                  step: float | None = None) -> dict[str, float]:
    """``{layer: τ_l}``, ``τ_l = τ^(1−step) · max(τ_max, τ_max,l)^step`` where that exceeds ``τ`` (else ``τ``), at most
    ``upper``: ``τ_max`` the network's :func:`largest_supported_prior` and ``τ_max,l = P_l / ‖θ*_l‖²`` layer l's own,
    so every layer moves as far as one τ would (:func:`toward_supported_prior`) and further where its own weights
    support a tighter prior. For a posterior with one τ for every parameter."""
    step = LOO_PRIOR_STEP if step is None else float(step)
    sizes, norms = layer_statistics(post)
    t_net = largest_supported_prior(post)
    own = {layer: sizes[layer] / norms[layer] if norms[layer] > 0 else t_net for layer in sizes}
    return {layer: _raised(tau, max(t_net, own[layer]), upper, step) for layer in sizes}


def _grid(bounds: tuple[float, float], step: float) -> list[float]:
    """Points ``step`` apart (in the units of ``bounds``) from ``bounds[0]`` to ``bounds[1]``, both ends included."""
    count = max(1, math.ceil((bounds[1] - bounds[0]) / step))
    return [bounds[0] + (bounds[1] - bounds[0]) * i / count for i in range(count + 1)]


def _grid_maxima(search: SearchBox, f, step: float, count: int) -> list[tuple[float, float]]:
    """The ``count`` lowest local minima on a grid ``step`` decades apart over the search box (points no higher
    than their neighbours), lowest first; ``f(τs, σ²s)`` gives the values ``[J]`` at J points at once."""
    axes = [_grid(b, step) for b in search.bounds] + [[0.0]]
    points = [search.point([a, b]) for a in axes[0] for b in axes[1]]
    values = torch.as_tensor(f([p[0] for p in points], [p[1] for p in points]), dtype=torch.float64).cpu()
    values = values.reshape(len(axes[0]), len(axes[1]))
    values = torch.nan_to_num(values, nan=math.inf)
    padded = torch.nn.functional.pad(values[None, None], (1, 1, 1, 1), value=math.inf)[0, 0]
    neighbours = torch.stack([padded[1 + i:padded.shape[0] - 1 + i, 1 + j:padded.shape[1] - 1 + j]
                              for i in (-1, 0, 1) for j in (-1, 0, 1) if (i, j) != (0, 0)]).amin(0)
    minima = [(float(values[i, j]), i, j) for i, j in (values <= neighbours).nonzero().tolist()]
    return [search.point([axes[0][i], axes[1][j]]) for _, i, j in sorted(minima)[:count]]


def leave_one_out_maximum(search: SearchBox, loo: LeaveOneOut) -> tuple[float, float, float]:
    """``(τ, σ², −log L_loo)`` at the maximum of the leave-one-out likelihood over the search box, by Nelder–Mead
    from each of the :data:`LOO_STARTS` best local maxima on a :data:`LOO_GRID_DECADES` grid
    (:data:`CLUSTER_GRID_DECADES` with clusters left out)."""
    step = LOO_GRID_DECADES if loo.folds is None else CLUSTER_GRID_DECADES
    starts = _grid_maxima(search, lambda taus, s2s: -loo.log_likelihoods(taus, s2s), step, LOO_STARTS)
    return search.minimise(lambda t, s: -loo.log_likelihood(t, s), starts)


def _raise_prior(search: SearchBox, loo: LeaveOneOut, folds: int | None, value: float) -> float:
    """After the leave-one-out maximum (τ̂, σ̂²) set on the posterior: with one τ, each layer's τ_l set by
    :func:`toward_supported_layer_priors` (one τ still where they all agree); with the evidence's per-layer ratios
    (``prior="layer"``), their level raised by :func:`toward_supported_prior`. Returns −log L_loo there."""
    post = search.posterior
    tau, s2, upper = post.prior_precision, post.noise_scale, search.prior_bounds[1]
    if post.hyperparameters.prior_ratios is not None:
        post.prior_precision = toward_supported_prior(post, tau, upper)
        return value if post.prior_precision == tau else -loo.log_likelihood(post.prior_precision, s2)
    priors = toward_supported_layer_priors(post, tau, upper)
    levels = set(priors.values())
    if levels == {tau}:
        return value
    if len(levels) == 1:
        post.prior_precision = levels.pop()
        return -loo.log_likelihood(post.prior_precision, s2)
    post.layer_prior_precision = priors  # τ: their geometric mean
    return -leave_one_out(post, folds).log_likelihood(post.prior_precision, s2)


def _rechoose_noise(search: SearchBox, folds: int | None, value: float) -> tuple[float, float]:
    """At the posterior's (raised) τ and τ_l, the σ² in ``search``'s noise box that maximises the leave-one-out
    likelihood (``folds`` clusters or single samples): a :data:`LOO_NOISE_GRID_DECADES` log grid, then a bounded
    Brent search between the best grid point's neighbours; sets it. Returns ``(σ², −log L_loo)``; the posterior's σ²
    and ``value`` where nothing scores better."""
    post = search.posterior
    loo = leave_one_out(post, folds)
    tau = post.prior_precision
    lo, hi = (math.log10(b) for b in (search.noise_bounds or noise_range(post)))
    grid = _grid((lo, hi), LOO_NOISE_GRID_DECADES)
    values = torch.nan_to_num(-torch.as_tensor(loo.log_likelihoods([tau] * len(grid), [10 ** z for z in grid])),
                              nan=math.inf)
    i = int(values.argmin())
    best = (float(values[i]), grid[i])

    def f(z: float) -> float:
        v = -loo.log_likelihood(tau, 10 ** z)
        return v if math.isfinite(v) else math.inf

    res = optimize.minimize_scalar(f, bounds=(grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]),
                                   method="bounded", options={"xatol": 1e-4})
    if math.isfinite(float(res.fun)) and float(res.fun) < best[0]:
        best = (float(res.fun), float(res.x))
    if not best[0] < value:
        return post.noise_scale, value
    post.noise_scale = 10 ** best[1]
    return post.noise_scale, best[0]


def tune_leave_one_out(search: SearchBox, folds: int | None = None,
                       ratio: float = math.inf) -> tuple[float, float, float, float]:
    """``"loo"``: the maximum of the leave-one-out likelihood of the training data
    (:class:`laplace_toolkit.leave_one_out.LeaveOneOut`), by Nelder–Mead from each of the :data:`LOO_STARTS`
    best local maxima on a :data:`LOO_GRID_DECADES` grid over the search box (the surface can have several);
    ``"cluster_loo"`` with ``folds`` clusters of samples left out in turn, and σ² ≥ the MAP's training residual
    σ² (a left-out cluster is far from the others, where the epistemic variance outweighs any noise, so the
    noise is bounded by what the fit left on its own data, as for ``"predictive"``). With σ² tuned, the maximum's τ
    is then raised per layer, :data:`LOO_PRIOR_STEP` of the way (in log τ) to the larger of the network's and the
    layer's supported prior (:func:`toward_supported_layer_priors`; with ``prior="layer"`` the evidence's ratios are
    kept and their level raised, :func:`toward_supported_prior`). σ² is then kept where the MAP interpolates its
    training data (``ratio``, the posterior's :func:`.interpolation.interpolation_ratio` before tuning, at least
    :data:`.interpolation.INTERPOLATION_RATIO`; the default inf keeps it), else re-chosen at the raised τ
    (:func:`_rechoose_noise`). A model that predicts its own noise keeps the maximum. Sets them on the posterior;
    returns ``(τ, σ², −log L_loo there, −log L_loo at the posterior's hyperparameters before)``."""
    post = search.posterior
    loo_folds = None if folds is None else min(folds, post.num_train)
    loo = leave_one_out(post, loo_folds)
    if folds is not None and search.learn_noise:
        n_lo, n_hi = search.noise_bounds or noise_range(post)
        search = replace(search, noise_bounds=(min(n_hi, max(n_lo, post.residual_noise_scale())), n_hi))
    initial = -loo.log_likelihood(post.prior_precision, post.noise_scale)
    tau, s2, value = leave_one_out_maximum(search, loo)
    post.prior_precision, post.noise_scale = tau, s2
    if search.learn_noise:
        value = _raise_prior(search, loo, loo_folds, value)
        tau = post.prior_precision
        if ratio < interpolation.INTERPOLATION_RATIO:
            s2, value = _rechoose_noise(search, loo_folds, value)
    return tau, s2, value, initial
