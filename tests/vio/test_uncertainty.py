"""The VIO uncertainty summaries against numpy computed by hand, and the sampled paths' band on a constructed case."""

import numpy as np
import pytest
import torch

import laplace_toolkit as lt
from examples.vio_mha.uncertainty import (
    NoiseCorrelation,
    SequenceUncertainty,
    ar1_block_variance,
    ar1_normal,
    band_verdict,
    block_variance,
    correlated_normal,
    ellipse_coverage,
    fit_noise_correlation,
    prediction_radius,
    summarise,
)


def item(outputs, hits, noise=None, name="07", condition="vision", targets=None, correlation=None):
    """An item from network-like outputs (S, F, 12) ``μ, s`` (noise ``e^s``) or (S, F, 6) with a constant
    ``noise`` (6,)."""
    f = outputs.shape[1]
    if outputs.shape[-1] == 12:
        samples = lt.SampledOutputs(outputs[..., :6], outputs[..., 6:].exp())
    else:
        samples = lt.SampledOutputs(outputs, (torch.full((6,), 0.01) if noise is None else noise).expand(outputs.shape))
    return SequenceUncertainty(name, condition, samples, torch.zeros(f, 6) if targets is None else targets, hits,
                               correlation=correlation)


def test_predictive_variance_is_epistemic_plus_the_models_own_noise():
    g = torch.Generator().manual_seed(0)
    out = torch.randn(50, 20, 12, generator=g) * 0.1
    u = item(out, torch.ones(20, dtype=torch.bool))
    o = out.double().numpy()
    expected = o[..., :6].var(0, ddof=1) + np.exp(o[..., 6:]).mean(0)
    np.testing.assert_allclose(u.variance.numpy(), expected, rtol=1e-5)
    plain = item(out[..., :6], torch.ones(20, dtype=torch.bool), noise=torch.full((6,), 0.5))
    np.testing.assert_allclose(plain.variance.numpy(), o[..., :6].var(0, ddof=1) + 0.5, rtol=1e-5)
    # sampled trajectories carry the noise: with zero epistemic spread the path still spreads
    still = item(torch.zeros(40, 30, 6), torch.ones(30, dtype=torch.bool), noise=torch.full((6,), 1e-4))
    assert still.position_mean_std()[1][-1].max() > 0


def _rms(x, axis=0):
    return np.sqrt(np.mean(np.asarray(x, dtype=np.float64) ** 2, axis=axis))


@pytest.mark.filterwarnings("ignore::scipy.stats.ConstantInputWarning")
def test_ratios_and_z_scores_are_root_mean_squares_on_the_same_hit_intervals():
    """Two sequences, random outputs and targets, a hit mask per sequence: every figure of ``summarise``
    against numpy on the pooled hit intervals of the degraded and the nominal items."""
    g = torch.Generator().manual_seed(3)
    f, s = 25, 16
    masks = [torch.rand(f, generator=g) < 0.4, torch.rand(f, generator=g) < 0.4]
    targets = [torch.randn(f, 6, generator=g) * 0.1 for _ in range(2)]
    nominal_out = [torch.randn(s, f, 12, generator=g) * 0.1 - torch.tensor([0.0] * 6 + [4.0] * 6) for _ in range(2)]
    degraded_out = [o + torch.randn(s, f, 12, generator=g) * 0.2 for o in nominal_out]
    nominal = [item(o, torch.ones(f, dtype=torch.bool), name=f"0{i}", condition="nominal", targets=t)
               for i, (o, t) in enumerate(zip(nominal_out, targets))]
    degraded = [item(o, m, name=f"0{i}", targets=t) for i, (o, m, t) in enumerate(zip(degraded_out, masks, targets))]
    got = summarise(degraded, nominal, paths=False)

    def moments(outs):
        o = np.concatenate([x.double().numpy()[:, m.numpy()] for x, m in zip(outs, masks)], 1)
        mean, epi = o[..., :6].mean(0), o[..., :6].var(0, ddof=1)
        return mean, epi + np.exp(o[..., 6:]).mean(0), epi

    y = np.concatenate([t.double().numpy()[m.numpy()] for t, m in zip(targets, masks)])
    (dm, dv, de), (nm, nv, ne) = moments(degraded_out), moments(nominal_out)
    assert got["intervals"] == int(sum(m.sum() for m in masks))
    np.testing.assert_allclose(got["error_ratio"], _rms(dm - y) / _rms(nm - y), rtol=1e-5)
    np.testing.assert_allclose(got["std_ratio"], np.sqrt(dv.mean(0)) / np.sqrt(nv.mean(0)), rtol=1e-5)
    np.testing.assert_allclose(got["epistemic_std_ratio"], np.sqrt(de.mean(0)) / np.sqrt(ne.mean(0)), rtol=1e-4)
    np.testing.assert_allclose(got["z_rms"], np.sqrt(((dm - y) ** 2 / dv).mean(0)), rtol=1e-5)
    np.testing.assert_allclose(got["nominal_z_rms"], np.sqrt(((nm - y) ** 2 / nv).mean(0)), rtol=1e-5)
    np.testing.assert_allclose(got["rms_std"], np.sqrt(dv.mean(0)), rtol=1e-5)


@pytest.mark.filterwarnings("ignore::scipy.stats.ConstantInputWarning")  # constant stds: Spearman undefined
def test_std_ratio_compares_the_same_hit_intervals_degraded_and_nominal():
    f = 12
    hits = torch.zeros(f, dtype=torch.bool)
    hits[[1, 2, 7]] = True
    nominal_s = torch.full((8, f, 6), np.log(0.01))
    degraded_s = nominal_s.clone()
    degraded_s[:, hits] = np.log(0.04)  # four times the variance where hit: twice the std
    degraded_s[:, ~hits] = np.log(9.0)  # unhit intervals must not enter
    zeros = torch.zeros(8, f, 6)
    nominal = [item(torch.cat([zeros, nominal_s], -1), torch.ones(f, dtype=torch.bool), condition="nominal")]
    degraded = [item(torch.cat([zeros, degraded_s], -1), hits)]
    s = summarise(degraded, nominal)
    assert s["intervals"] == 3
    assert s["std_ratio"] == pytest.approx([2.0] * 6, rel=1e-5)
    assert s["rms_std"] == pytest.approx([0.2] * 6, rel=1e-5)


def _known_band(a=0.5, step=(0.0, 0.0, 1.0), jumps=(0, 0, 0, 0, 0, 5, 5, 5, 5, 5, 5, 5, 5, 5, 5, 5)):
    """Four sampled paths without rotation: per step the samples move tz = 1 ± a and tx = ±a in the four sign
    combinations, so at frame k their x-z positions have mean (0, k) and covariance (4/3)(ak)² I (ddof 1). The
    ground truth moves tx = ``jumps[k]``, tz = 1: inside the prediction ellipse of radius r iff
    |x_k| / k ≤ 2ra/√3 (r = ``prediction_radius(4)``, 4.9)."""
    n = len(jumps)
    signs = torch.tensor([[1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=torch.float64)
    out = torch.zeros(4, n, 6, dtype=torch.float64)
    out[..., 0] = a * signs[:, None, 0]
    out[..., 2] = 1.0 + a * signs[:, None, 1]
    targets = torch.zeros(n, 6, dtype=torch.float64)
    targets[:, 0] = torch.tensor(jumps, dtype=torch.float64)
    targets[:, 2] = 1.0
    u = item(out.float(), torch.ones(n, dtype=torch.bool), noise=torch.full((6,), 1e-12), targets=targets.float())
    x = np.cumsum(jumps)
    k = np.arange(1, n + 1)
    return u, float(np.mean(np.abs(x) / k <= 2 * prediction_radius(4) * a / np.sqrt(3))), x, k


@pytest.mark.filterwarnings("ignore::scipy.stats.ConstantInputWarning")  # constant stds: Spearman undefined
def test_band_coverage_counts_the_frames_whose_truth_lies_in_the_two_sigma_ellipse():
    u, expected, x, k = _known_band()
    assert 0 < expected < 1  # a case with frames inside and outside
    assert u.band_coverage() == pytest.approx(expected)
    std, error = u.end_position()
    assert std == pytest.approx(np.sqrt(2 * 4 / 3) * 0.5 * k[-1], rel=1e-5)  # sqrt(trace) of (4/3)(ak)² I
    assert error == pytest.approx(abs(x[-1]), rel=1e-5)
    s = summarise([u])
    assert s["band_coverage"] == {"07": pytest.approx(expected)}
    assert s["end_position_std"] == pytest.approx(std) and s["end_position_error"] == pytest.approx(error)


@pytest.mark.parametrize("samples", [4, 10, 30])
def test_the_prediction_ellipse_holds_a_new_gaussian_draw_with_the_two_sigma_probability(samples):
    """Per frame S draws of a correlated 2-D Gaussian and one more (the truth): the truth lies inside the
    prediction ellipse with probability 1 − e^{−2} = 0.8647 (Hotelling's T²); inside the naive 2σ ellipse of
    the sample covariance less often (0.743 for S = 10)."""
    rng = np.random.default_rng(0)
    frames = 40_000
    chol = np.array([[2.0, 0.0], [1.5, 0.5]])
    paths = rng.standard_normal((samples, frames, 2)) @ chol.T + np.array([3.0, -1.0])
    truth = rng.standard_normal((frames, 2)) @ chol.T + np.array([3.0, -1.0])
    assert ellipse_coverage(paths, truth) == pytest.approx(1 - np.exp(-2), abs=0.008)
    m, c = paths.mean(0), paths - paths.mean(0)
    cov = np.einsum("sni,snj->nij", c, c) / (samples - 1)
    d = truth - m
    naive = np.mean(np.einsum("ni,nij,nj->n", d, np.linalg.inv(cov), d) <= 4)
    assert naive < 1 - np.exp(-2) - 0.02
    if samples == 10:
        assert naive == pytest.approx(0.743, abs=0.008)
    with pytest.raises(ValueError, match="at least 3"):
        prediction_radius(2)


def test_the_expected_band_coverage_of_paths_drawn_like_the_truth_averages_the_two_sigma_probability():
    """Each sampled path in turn as the truth, inside the band of the others: over independent frames its mean
    is 1 − e^{−2}, and a path far from the others is covered less than the rest."""
    rng = np.random.default_rng(1)
    s, frames = 10, 20_000
    u, _, _, _ = _known_band()
    traj = np.tile(np.eye(4), (s, frames, 1, 1))
    traj[:, :, [0, 2], 3] = rng.standard_normal((s, frames, 2))
    u._trajectories = traj  # the cache that ``trajectories`` fills from the samples
    cover = u.expected_band_coverage()
    assert cover.shape == (s,)
    assert cover.mean() == pytest.approx(1 - np.exp(-2), abs=0.01)
    traj[0, :, 0, 3] += 3.0  # path 0 now lies 3 σ off in x
    cover = u.expected_band_coverage()
    assert cover[0] < cover[1:].min() - 0.2


def test_ar1_noise_has_unit_variance_and_the_stated_lag_correlation():
    rho = torch.tensor([0.0, 0.5, 0.9, 0.0, 0.5, 0.9])
    e = ar1_normal((400, 200, 6), rho, torch.Generator().manual_seed(0)).numpy()
    np.testing.assert_allclose(e.var((0, 1)), 1.0, atol=0.03)
    lag = (e[:, 1:] * e[:, :-1]).mean((0, 1))
    np.testing.assert_allclose(lag, rho.numpy(), atol=0.04)


def test_block_variance_is_the_sum_of_the_ar1_covariance_and_the_fit_recovers_rho():
    for rho, length in ((0.0, 5), (0.6, 10), (0.95, 40)):
        i = np.arange(length)
        dense = rho ** np.abs(i[:, None] - i[None, :])
        assert ar1_block_variance(rho, length) == pytest.approx(dense.sum() / length)
    truth = torch.tensor([0.0, 0.3, 0.7, 0.9, 0.0, 0.8])
    z = list(ar1_normal((60, 400, 6), truth, torch.Generator().manual_seed(1)).unbind(0))
    fitted = fit_noise_correlation(z)
    np.testing.assert_allclose(fitted.rho.numpy(), truth.numpy(), atol=0.08)
    np.testing.assert_allclose(fitted.bias.numpy(), 0.0, atol=0.03)  # an AR(1) holds no persistent bias
    assert fitted.rho.min() >= 0 and fitted.rho.max() <= 0.999


def test_a_persistent_bias_has_the_dense_block_variance_and_the_stated_correlations():
    """Cov(ε_s, ε_t) = (1 − β) ρ^|s−t| + β: its dense block sum against ``block_variance``, and the sampled
    noise's variance and correlations at lags 1 and 150 against it."""
    for rho, beta, length in ((0.5, 0.1, 20), (0.9, 0.3, 60)):
        i = np.arange(length)
        dense = (1 - beta) * rho ** np.abs(i[:, None] - i[None, :]) + beta
        assert block_variance(rho, beta, length) == pytest.approx(dense.sum() / length)
    c = NoiseCorrelation(torch.tensor([0.0, 0.5, 0.9]), torch.tensor([0.2, 0.0, 0.4]))
    e = correlated_normal((3000, 200, 3), c, torch.Generator().manual_seed(4)).numpy()
    np.testing.assert_allclose(e.var((0, 1)), 1.0, atol=0.05)
    rho, beta = c.rho.numpy(), c.bias.numpy()
    np.testing.assert_allclose((e[:, 1:] * e[:, :-1]).mean((0, 1)), (1 - beta) * rho + beta, atol=0.04)
    np.testing.assert_allclose((e[:, 150:] * e[:, :-150]).mean((0, 1)), (1 - beta) * rho ** 150 + beta, atol=0.04)


def test_the_fit_recovers_a_persistent_bias_an_ar1_alone_would_miss():
    truth = NoiseCorrelation(torch.tensor([0.3, 0.6, 0.0, 0.8, 0.5, 0.0]),
                             torch.tensor([0.1, 0.05, 0.2, 0.1, 0.0, 0.0]))
    z = list(correlated_normal((400, 300, 6), truth, torch.Generator().manual_seed(5)).unbind(0))
    fitted = fit_noise_correlation(z)
    np.testing.assert_allclose(fitted.bias.numpy(), truth.bias.numpy(), atol=0.03)
    np.testing.assert_allclose(fitted.rho.numpy(), truth.rho.numpy(), atol=0.1)


def test_short_sequences_fit_the_ar1_alone_at_the_length_they_hold():
    """Validation sequences of 30 frames hold no two block lengths (10 and 15 < 2·10): the AR(1) alone at
    L = 15, ρ still recovered, β = 0."""
    truth = torch.tensor([0.8] * 6)
    z = list(ar1_normal((400, 30, 6), truth, torch.Generator().manual_seed(2)).unbind(0))
    fitted = fit_noise_correlation(z)
    np.testing.assert_allclose(fitted.rho.numpy(), truth.numpy(), atol=0.1)
    assert fitted.bias.abs().max() == 0


def test_the_grid_search_finds_tau_where_a_dense_scan_puts_the_objectives_minimum():
    # an objective of the epistemic variance alone, least where its mean is 10^-1.3: a dense scan of τ with
    # the posterior's own predictive is the oracle, and the coarse-then-fine grid must land within its step
    from examples.vio_mha.laplace_step import tune_on_grid

    torch.manual_seed(0)
    x, y = torch.randn(64, 3), torch.randn(64, 1)
    model = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    post = lt.fit_laplace(model, [(x, y)], structure="diag", fisher="mc", progress=False)
    val = [(x[:32], y[:32])]

    def objective(prediction, targets):
        return float((torch.log10(prediction.variance.mean()) + 1.3) ** 2)

    def value(tau):
        post.prior_precision = tau
        return objective(post.predict(x[:32], n_samples=10, seed=0, method="mc"), y[:32])

    scale = post.scale
    dense = [10.0 ** (k / 20) for k in range(-80, 201)]
    best_dense = min(dense, key=value)
    post.prior_precision = 1.0
    seen = tune_on_grid(post, val, objective, n_samples=10, seed=0, progress=False)
    taus = sorted(t for t, _ in seen)
    assert post.scale == pytest.approx(scale)  # N kept
    assert post.prior_precision == min(seen, key=lambda tv: tv[1])[0]  # left at the best point it saw
    assert len(taus) == 15 + 6 and taus[0] == pytest.approx(1e-4) and taus[-1] == pytest.approx(1e10)
    assert abs(np.log10(post.prior_precision) - np.log10(best_dense)) <= 0.125 + 1e-9
    for tau, v in seen:  # the values it compared are the objective of the posterior's own predictive
        assert v == pytest.approx(value(tau), rel=1e-4, abs=1e-6)


@pytest.mark.filterwarnings("ignore::scipy.stats.ConstantInputWarning")  # constant stds: Spearman undefined
def test_the_band_verdict_reads_the_unrounded_coverage_against_the_band_s_own_range():
    assert band_verdict(0.999, (0.70, 0.98, 0.998)) == "wide"  # both print as 100 % when rounded to the percent
    assert band_verdict(0.998, (0.70, 0.98, 0.998)) == "inside"  # the range's ends belong to it
    assert band_verdict(0.70, (0.70, 0.98, 0.998)) == "inside"
    assert band_verdict(0.42, (0.575, 0.985, 1.0)) == "narrow"
    assert band_verdict(1.0, (0.23, 1.0, 1.0)) == "inside"
    u, expected, _, _ = _known_band()
    s = summarise([u])
    low, _, high = s["band_coverage_expected"]["07"]
    want = "narrow" if expected < low else "wide" if expected > high else "inside"
    assert s["band_verdict"] == {"07": want}
    u.targets = u.targets + torch.tensor([1e3, 0, 0, 0, 0, 0])  # the truth 1 km off per frame: no frame covered
    assert summarise([u])["band_verdict"] == {"07": "narrow"}
