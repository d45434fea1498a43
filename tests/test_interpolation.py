"""``interpolation_ratio`` (the evidence's σ² over the MAP's training residual σ²) against a dense grid of the
evidence and the network's own residuals, and ``tune(post)``'s choice between leaving out single samples and
clusters of them by it."""

import math

import pytest
import torch

import laplace_toolkit as lt
from laplace_toolkit.interpolation import CLUSTER_RATIO
from tests.test_defaults import _interpolating_network


def _residual(model, x, y) -> float:
    with torch.no_grad():
        return float((model(x) - y).pow(2).mean())


def test_interpolation_ratio_is_the_evidence_maximum_over_the_networks_residual():
    """The ratio's σ² is the evidence's maximum: a grid 0.02 decades fine in σ² (τ at its best for each σ²) has no
    higher point and peaks within a grid step of it; the residual is the network's mean squared training error.
    The posterior's hyperparameters stay as they were."""
    model, train, _, _ = _interpolating_network(n=24, width=100)
    post = lt.fit_laplace(model, [train], progress=False)
    before = (post.prior_precision, post.noise_scale)
    ratio = lt.interpolation_ratio(post)
    assert type(ratio) is float
    assert (post.prior_precision, post.noise_scale) == before
    residual = _residual(model, *train)
    s2 = ratio * residual
    taus = [10.0 ** (a / 20) for a in range(-80, 121)]  # τ 1e-4 … 1e6, 0.05 decades
    noises = [s2 * 10.0 ** (b / 50) for b in range(-50, 51)]  # σ² within a decade either side, 0.02 decades
    best = [max(post.log_evidence(None, t, s) for t in taus) for s in noises]
    peak = max(range(len(noises)), key=best.__getitem__)
    assert abs(math.log10(noises[peak] / s2)) <= 0.02 + 1e-9
    evidence_at_ratio = max(post.log_evidence(None, t, s2) for t in taus)
    assert evidence_at_ratio >= max(best) - 1e-3


@pytest.mark.parametrize("n,width,expected", [(24, 100, "cluster_loo"), (40, 50, "loo")])
def test_tune_without_validation_leaves_out_clusters_where_the_map_interpolates(n, width, expected):
    """``tune(post)`` on a 1→W→W→1 ReLU network trained on n noisy points: the interpolating one (n = 24, W = 100)
    has a ratio above :data:`CLUSTER_RATIO` and is tuned by ``"cluster_loo"``, the other (n = 40, W = 50) below it
    and by ``"loo"``; each lands on the same (τ, σ²) as that objective named explicitly on a fresh fit."""
    model, train, _, _ = _interpolating_network(n=n, width=width)
    post = lt.fit_laplace(model, [train], progress=False)
    ratio = lt.interpolation_ratio(post)
    assert (ratio >= CLUSTER_RATIO) == (expected == "cluster_loo")
    result = lt.tune(post, progress=False)
    assert result.objective == expected
    named = lt.fit_laplace(model, [train], progress=False)
    explicit = lt.tune(named, objective=expected, progress=False)
    assert (result.prior_precision, result.noise_scale) == pytest.approx(
        (explicit.prior_precision, explicit.noise_scale), rel=1e-9)
    assert (post.prior_precision, post.noise_scale) == (result.prior_precision, result.noise_scale)


def test_auto_without_validation_needs_the_leave_one_out_likelihood():
    """``objective="auto"`` without a val_loader chooses between the leave-one-out likelihoods; a KFAC posterior
    holds neither, so it is refused with the reason (the default ``tune(post)`` there is the evidence)."""
    model, train, _, _ = _interpolating_network(n=24, width=50)
    post = lt.fit_laplace(model, [train], structure="kfac", progress=False)
    with pytest.raises(ValueError, match="objective='auto' without a val_loader"):
        lt.tune(post, objective="auto", progress=False)
    with pytest.warns(lt.InterpolationWarning):
        assert lt.tune(post, progress=False).objective == "evidence"


def test_interpolation_ratio_refuses_a_model_that_predicts_its_own_noise():
    """A heteroscedastic likelihood learns no σ², so there is no ratio (a ValueError naming the likelihood); its
    ``tune(post)`` keeps single samples left out."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(40, 2, generator=g, dtype=torch.float64)
    y = x[:, :1].sin() + 0.1 * torch.randn(40, 1, generator=g, dtype=torch.float64)
    model = torch.nn.Sequential(torch.nn.Linear(2, 20), torch.nn.Tanh(), torch.nn.Linear(20, 2)).double()
    post = lt.fit_laplace(model, [(x, y)], likelihood=lt.HeteroscedasticGaussianLikelihood(), progress=False)
    with pytest.raises(ValueError, match="HeteroscedasticGaussianLikelihood learns no noise level"):
        lt.interpolation_ratio(post)
    assert lt.tune(post, progress=False).objective == "loo"
