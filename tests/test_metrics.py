"""Metrics against closed forms and independent computations."""

import math

import numpy as np
import pytest
import torch
from scipy import integrate, stats

from laplace_toolkit import metrics


def test_gaussian_nll_equals_log_density():
    g = torch.Generator().manual_seed(0)
    mu, y = torch.randn(50, 3, generator=g, dtype=torch.float64), torch.randn(50, 3, generator=g, dtype=torch.float64)
    var = torch.rand(50, 3, generator=g, dtype=torch.float64) + 0.1
    ref = -torch.distributions.Normal(mu, var.sqrt()).log_prob(y)
    torch.testing.assert_close(metrics.gaussian_nll(mu, var, y), ref.mean())
    torch.testing.assert_close(metrics.gaussian_nll(mu, var, y, per_dim=True), ref.mean(0))


def test_crps_matches_numerical_integral():
    mu, sd, y = 0.3, 1.7, -0.8
    F = lambda z: stats.norm.cdf(z, mu, sd)  # noqa: E731
    ref = integrate.quad(lambda z: F(z) ** 2, -np.inf, y)[0] + integrate.quad(lambda z: (1 - F(z)) ** 2, y, np.inf)[0]
    d = torch.float64
    got = metrics.crps(torch.tensor([[mu]], dtype=d), torch.tensor([[sd ** 2]], dtype=d), torch.tensor([[y]], dtype=d))
    assert abs(float(got) - ref) < 1e-7
    # a perfect point forecast has CRPS → |y − μ|; for σ → 0
    tiny = metrics.crps(torch.tensor([[0.0]]), torch.tensor([[1e-12]]), torch.tensor([[2.0]]))
    assert abs(float(tiny) - 2.0) < 1e-5


def test_coverage_of_exactly_calibrated_samples():
    g = torch.Generator().manual_seed(1)
    mu = torch.randn(200000, 2, generator=g, dtype=torch.float64)
    var = torch.rand(200000, 2, generator=g, dtype=torch.float64) + 0.5
    y = mu + var.sqrt() * torch.randn(200000, 2, generator=g, dtype=torch.float64)
    levels = [0.1, 0.5, 0.9, 0.99]
    cov = metrics.coverage(mu, var, y, levels)
    torch.testing.assert_close(cov, torch.tensor(levels, dtype=torch.float64), atol=4e-3, rtol=0)
    assert float(metrics.miscalibration_area(mu, var, y)) < 4e-3
    # a predictive four times too narrow is badly calibrated
    assert float(metrics.miscalibration_area(mu, var / 16, y)) > 0.25
    assert metrics.coverage(mu, var, y, levels, per_dim=True).shape == (4, 2)


def test_sharpness_and_spearman():
    var = torch.tensor([[1.0, 4.0], [9.0, 16.0]])
    torch.testing.assert_close(metrics.sharpness(var), torch.tensor(2.5))
    torch.testing.assert_close(metrics.sharpness(var, per_dim=True), torch.tensor([2.0, 3.0]))
    err = torch.tensor([[0.1], [0.5], [0.2], [0.9]])
    sd2 = torch.tensor([[1.0], [3.0], [2.0], [4.0]]) ** 2
    rho = metrics.error_std_spearman(torch.zeros(4, 1), sd2, err)
    assert math.isclose(float(rho), stats.spearmanr([0.1, 0.5, 0.2, 0.9], [1, 3, 2, 4]).statistic)


def test_bad_metric_inputs():
    with pytest.raises(ValueError, match="one shape"):
        metrics.gaussian_nll(torch.zeros(3, 2), torch.ones(3, 2), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="positive"):
        metrics.crps(torch.zeros(3, 2), torch.zeros(3, 2), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="levels"):
        metrics.coverage(torch.zeros(3, 2), torch.ones(3, 2), torch.zeros(3, 2), [0.5, 1.0])
    nan = torch.ones(3, 2).index_fill_(0, torch.tensor([1]), float("nan"))  # a NaN variance scores nothing
    for score in (metrics.gaussian_nll, metrics.crps, metrics.miscalibration_area, metrics.error_std_spearman):
        with pytest.raises(ValueError, match=r"variance must be positive; 2 of its 6 values are not \(2 NaN\)"):
            score(torch.zeros(3, 2), nan, torch.zeros(3, 2))
    for n_levels in (0, 2.5):
        with pytest.raises(ValueError, match="n_levels must be a whole number at least 1"):
            metrics.miscalibration_area(torch.zeros(3, 2), torch.ones(3, 2), torch.zeros(3, 2), n_levels=n_levels)


@pytest.mark.parametrize("name", ["gaussian_nll", "crps", "miscalibration_area", "sharpness", "error_std_spearman"])
def test_a_1d_tensor_is_one_output_per_sample(name):
    """``[B]`` (a scalar regressor's prediction) is one output dimension: per_dim gives one value, that of
    ``[B, 1]``, and the pooled value is the same."""
    g = torch.Generator().manual_seed(0)
    mean, target = torch.randn(50, generator=g, dtype=torch.float64), torch.randn(50, generator=g, dtype=torch.float64)
    variance = torch.rand(50, generator=g, dtype=torch.float64) + 0.1
    fn = getattr(metrics, name)
    args = (variance,) if name == "sharpness" else (mean, variance, target)
    columns = tuple(a[:, None] for a in args)
    per = fn(*args, per_dim=True)
    assert per.shape == (1,)
    torch.testing.assert_close(per, fn(*columns, per_dim=True))
    torch.testing.assert_close(fn(*args), fn(*columns))
    cov = metrics.coverage(mean, variance, target, [0.5, 0.9], per_dim=True)
    torch.testing.assert_close(cov, metrics.coverage(mean[:, None], variance[:, None], target[:, None], [0.5, 0.9],
                                                     per_dim=True))
