"""Dense outputs (a map per sample): the sampled GLM variance ``(1/S) Σ_s (J δ_s)²`` against the exact
``diag(J Σ Jᵀ)`` from ``torch.func.jacrev`` Jacobians and the dense ``Σ``, its unbiasedness, the automatic
switches (GLM variance and Fisher) by the output count, and the refusals.

Tolerances come from the estimator's own distribution: with ``δ ~ N(0, Σ)`` exactly, ``S·v̂ / v ~ χ²_S`` per
element, so ``v̂ / v − 1`` has standard deviation ``sqrt(2/S)``; the covariance estimate's element (k, l) has
variance ``(C_kk C_ll + C_kl²) / S``. Every bound below is 5 such standard deviations, at a fixed seed.
"""

import functools
import math

import pytest
import torch
from torch import nn

import laplace_toolkit as lt
from laplace_toolkit import sampled_glm, sampling
from laplace_toolkit.curvature.chunks import CHUNK_ELEMENTS
from laplace_toolkit.fit import AUTO_EXACT_MAX_OUTPUTS
from tests.dense import dense_posterior_covariance, jacobians_at_map


def encoder_decoder() -> nn.Module:
    """1×S×S → a 1×S×S map: strided conv, tanh, 2× upsample, conv (77 parameters), float64."""
    torch.manual_seed(0)
    return nn.Sequential(nn.Conv2d(1, 4, 3, 2, 1), nn.Tanh(), nn.Upsample(scale_factor=2),
                         nn.Conv2d(4, 1, 3, 1, 1)).double()


def problem(side: int, structure: str, fisher: str = "auto"):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(6, 1, side, side, generator=g, dtype=torch.float64)
    y = x.roll(1, -1) + 0.1 * torch.randn(x.shape, generator=g, dtype=torch.float64)
    model = encoder_decoder()
    post = lt.fit_laplace(model, [(x[:3], y[:3]), (x[3:], y[3:])], structure=structure, fisher=fisher,
                          progress=False)
    return post, x[:2]


@functools.cache
def case(side: int, structure: str):
    """``(posterior, x, J [B, K, P], diag(J Σ Jᵀ) [B, K], J Σ Jᵀ [B, K, K])``: dense Jacobians, dense ``Σ``."""
    post, x = problem(side, structure)
    J = jacobians_at_map(post, x).double()
    C = J @ dense_posterior_covariance(post) @ J.transpose(1, 2)
    return post, x, J, C.diagonal(dim1=1, dim2=2), C


@pytest.mark.parametrize("structure", ["diag", "kfac", "full"])
def test_jvps_are_the_jacobian_times_the_deviations(structure):
    post, x, J, _, _ = case(8, structure)
    g = torch.Generator().manual_seed(3)
    dev = sampling.deviations(post.blocks, post.names, sampling.block_noise(post.blocks, 5, g),
                              post.curvature_scale(), post.prior_precision)
    mean, tangents = sampled_glm.output_deviations(post, x, dev)
    flat = torch.cat([dev[n].reshape(5, -1) for n in post.names], 1)  # [S, P]
    torch.testing.assert_close(tangents.reshape(5, 2, -1), torch.einsum("bkp,sp->sbk", J, flat))
    with torch.no_grad():
        torch.testing.assert_close(mean, post.model(x))


@pytest.mark.parametrize("side, structure", [(8, "diag"), (8, "kfac"), (8, "full"),
                                             pytest.param(16, "kfac", marks=pytest.mark.slow)])
def test_sampled_variance_matches_the_exact_one_within_its_standard_error(side, structure):
    post, x, _, v, _ = case(side, structure)
    S = 2000
    pred = post.predict(x, n_samples=S, seed=7, glm_variance="sampled")
    ratio = pred.variance.reshape(2, -1) / v
    assert float((ratio - 1).abs().max()) < 5 * math.sqrt(2 / S)
    assert pred.variance_samples == S
    exact = post.predict(x, glm_variance="exact")
    torch.testing.assert_close(exact.variance.reshape(2, -1), v)  # the exact path, for reference
    torch.testing.assert_close(pred.mean, exact.mean)
    torch.testing.assert_close(pred.total_variance - pred.variance, exact.total_variance - exact.variance)


@pytest.mark.slow
def test_sampled_variance_is_unbiased_its_mean_over_seeds_converges():
    """S = 2 draws per seed, 300 seeds: the mean of the estimates is within 5·sqrt(2/600) = 29% of v (a biased
    estimator, e.g. one centred on its own mean with divisor S, is off by a factor 1/2)."""
    post, x, _, v, _ = case(8, "kfac")
    S, M = 2, 300
    total = torch.zeros_like(v)
    for seed in range(M):
        _, var, _ = sampled_glm.sampled_moments(post, x, S, seed)
        total += var.reshape(v.shape)
    ratio = total / M / v
    assert float((ratio - 1).abs().max()) < 5 * math.sqrt(2 / (S * M))
    one = sampled_glm.sampled_moments(post, x, S, 0)[1].reshape(v.shape) / v
    assert float((one - 1).abs().mean()) > float((ratio - 1).abs().mean())  # averaging seeds helps


def test_sampled_covariance_matches_the_exact_one_within_its_standard_error():
    post, x, _, _, C = case(8, "full")
    S = 4000
    pred = post.predict(x, n_samples=S, seed=2, glm_variance="sampled", covariance=True)
    d = C.diagonal(dim1=1, dim2=2)
    sd = ((d[:, :, None] * d[:, None, :] + C ** 2) / S).sqrt()
    assert float(((pred.covariance - C).abs() / sd).max()) < 5
    torch.testing.assert_close(pred.covariance.diagonal(dim1=1, dim2=2), pred.variance.reshape(2, -1))


def test_auto_switches_at_the_output_count():
    side = int(math.isqrt(sampled_glm.GLM_EXACT_MAX_OUTPUTS))
    post, x = problem(side, "diag")
    auto, exact = post.predict(x), post.predict(x, glm_variance="exact")
    assert auto.variance_samples is None
    torch.testing.assert_close(auto.variance, exact.variance)
    post, x = problem(side + 2, "diag")  # (side + 2)² output elements, over the threshold
    auto = post.predict(x, n_samples=12, seed=5)
    sampled = post.predict(x, n_samples=12, seed=5, glm_variance="sampled")
    assert auto.variance_samples == 12
    torch.testing.assert_close(auto.variance, sampled.variance)
    assert post.predict(x, glm_variance="exact").variance_samples is None  # the keyword overrides it


def test_chunked_draws_are_reproducible_and_within_the_standard_error():
    post, x, _, v, _ = case(8, "kfac")
    S = 999
    a = post.predict(x, n_samples=S, seed=4, glm_variance="sampled", chunk_size=100)
    b = post.predict(x, n_samples=S, seed=4, glm_variance="sampled", chunk_size=100)
    torch.testing.assert_close(a.variance, b.variance, rtol=0, atol=0)
    assert float((a.variance.reshape(v.shape) / v - 1).abs().max()) < 5 * math.sqrt(2 / S)


def test_fisher_auto_is_mc_above_the_output_count():
    side = int(math.isqrt(AUTO_EXACT_MAX_OUTPUTS))
    small, _ = problem(side, "full")
    assert small.fisher == "exact"
    large, _ = problem(side + 2, "full")
    mc, _ = problem(side + 2, "full", fisher="mc")
    assert large.fisher == "mc"
    torch.testing.assert_close(large.blocks[0].F, mc.blocks[0].F)
    exact, _ = problem(side + 2, "full", fisher="exact")  # asked for, it is kept
    assert exact.fisher == "exact"


def test_refusals_name_the_argument():
    post, x = problem(8, "diag")
    with pytest.raises(ValueError, match=r"glm_variance='dense': glm_variance must be one of \['exact', 'sampled', "
                                         r"'auto'\]"):
        post.predict(x, glm_variance="dense")
    with pytest.raises(ValueError, match="n_samples for the sampled GLM variance must be a whole number at least 1, "
                                         "got 0"):
        post.predict(x, n_samples=0, glm_variance="sampled")
    with pytest.raises(ValueError, match="differentiable=True needs glm_variance='exact'"):
        post.predict(x.requires_grad_(), glm_variance="sampled", differentiable=True)


def test_covariance_of_one_sample_over_the_chunk_policy_is_refused():
    side = math.isqrt(math.isqrt(CHUNK_ELEMENTS)) + 2   # K = side² with K² over the policy
    side += side % 2
    post, _ = problem(8, "diag")
    x = torch.randn(1, 1, side, side, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"one sample's K×K covariance holds K² = .* whatever chunk_size is"):
        post.predict(x, covariance=True, chunk_size=1)


def test_tuning_evaluates_the_sampled_variance_with_fixed_draws():
    """The validation objective of a dense-output posterior: the sampled GLM at the trial's (N, τ, σ²) from draws
    fixed once, the same as ``predict`` from that seed in one chunk; exact at or below the threshold."""
    from laplace_toolkit.validation import ValidationEvaluator

    side = int(math.isqrt(sampled_glm.GLM_EXACT_MAX_OUTPUTS))
    post, x = problem(side + 2, "kfac")
    y = torch.zeros_like(x)
    ev = ValidationEvaluator(post, [(x, y)], n_samples=6, seed=3)
    assert ev.sampled
    post.prior_precision, post.noise_scale = 3.0, 0.5
    got = next(iter(ev.predictions(post.scale, 3.0, 0.5)))
    want = post.predict(x, n_samples=6, seed=3, glm_variance="sampled", chunk_size=6)
    torch.testing.assert_close(got.variance, want.variance)
    torch.testing.assert_close(got.total_variance, want.total_variance)
    small, xs = problem(side, "kfac")
    assert not ValidationEvaluator(small, [(xs, torch.zeros_like(xs))]).sampled
