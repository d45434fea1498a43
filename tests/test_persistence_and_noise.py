"""Oracles for the empirical Fisher's ``1/σ⁴`` once σ² is learned, and for reading a format-1 file (built by hand
the way the first release wrote it)."""

import math

import pytest
import torch
from torch import nn

import laplace_toolkit as lt
from tests.dense import flat

LAM = torch.tensor([1.0, 4.0], dtype=torch.float64)


def _problem():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(2, 5), nn.Tanh(), nn.LayerNorm(5), nn.Linear(5, 2)).double()
    x = torch.randn(30, 2, dtype=torch.float64)
    y = torch.stack([torch.sin(x[:, 0]), x[:, 1] ** 2], 1) + 0.3 * torch.randn(30, 2, dtype=torch.float64)
    return model, [(x[:15], y[:15]), (x[15:], y[15:])], x, y


def _score_outer_products(model, names, x, y, noise_scale):
    """``mean_n g_n g_nᵀ``, ``g_n = ∇θ Σ_d λ_d (f_d − y_d)² / (2σ²)`` by plain autograd (the empirical Fisher of
    the Gaussian at the noise level σ²)."""
    params = dict(model.named_parameters())
    rows = []
    for i in range(len(x)):
        nll = (LAM * (model(x[i:i + 1]) - y[i:i + 1]) ** 2).sum() / (2 * noise_scale)
        rows.append(torch.cat([g.reshape(-1) for g in torch.autograd.grad(nll, [params[n] for n in names])]))
    g = torch.stack(rows)
    return g.T @ g / len(x)


@pytest.mark.parametrize("structure", ["full", "diag", "lowrank"])
def test_empirical_fisher_once_the_noise_is_learned_is_the_score_at_that_noise(structure):
    model, train, x, y = _problem()
    post = lt.fit_laplace(model, train, likelihood=lt.GaussianLikelihood(LAM), structure=structure,
                          fisher="empirical", progress=False)
    lt.tune(post)
    s2 = post.noise_scale
    assert abs(math.log10(s2)) > 0.3  # learned away from the fitting level σ² = 1, so 1/σ⁴ matters
    F = _score_outer_products(model, post.names, x, y, s2)
    prec = post.scale * F + post.prior_precision * torch.eye(F.shape[0], dtype=torch.float64)
    if structure in ("full", "lowrank"):
        torch.testing.assert_close(flat(post.variance(), post.names), torch.diagonal(torch.linalg.inv(prec)))
        logdet = float(torch.logdet(prec))
    else:
        torch.testing.assert_close(flat(post.variance(), post.names), 1.0 / torch.diagonal(prec))
        logdet = float(torch.log(torch.diagonal(prec)).sum())
    with torch.no_grad():
        loglik = float(torch.distributions.Normal(model(x), (s2 / LAM).sqrt()).log_prob(y).sum())
    theta = flat(post.map_params, post.names)
    tau = post.prior_precision
    dense = loglik + 0.5 * post.num_params * math.log(tau) - 0.5 * tau * float(theta @ theta) - 0.5 * logdet
    assert post.log_evidence() == pytest.approx(dense, rel=1e-9)


def _format_1(post):
    """The state the first release saved (``Posterior.state_dict`` of commit 17b37f2): the MAP residual variance
    as ``noise_variance``, the likelihood as its precision alone, no noise level, no residual rows."""
    return {
        "format_version": 1,
        "names": list(post.names),
        "shapes": [list(post.map_params[n].shape) for n in post.names],
        "map_params": {n: post.map_params[n] for n in post.names},
        "blocks": [b.state_dict() for b in post.blocks],
        "likelihood": {"precision": LAM.clone()},
        "num_train": post.num_train,
        "noise_variance": post.residual_variance,
        "structure": "kfac",
        "fisher": "mc",
        "scale": post.scale,
        "prior_precision": post.prior_precision,
    }


def test_a_format_1_file_loads_with_the_noise_level_of_its_residuals(tmp_path):
    model, train, x, y = _problem()
    post = lt.fit_laplace(model, train, likelihood=lt.GaussianLikelihood(LAM), structure="kfac", progress=False)
    kinds = sorted(b.state_dict()["kind"] for b in post.blocks)
    assert kinds == ["diag", "kfac", "kfac"]  # the LayerNorm's diagonal block and the two Linear layers
    post.scale, post.prior_precision = 12.0, 0.4
    torch.save(_format_1(post), tmp_path / "old.pt")
    back = lt.load_posterior(tmp_path / "old.pt", model)
    with torch.no_grad():
        residual = ((model(x) - y) ** 2).mean(0)
    # the noise level: the maximum-likelihood σ² of the residuals for the ratios λ, mean_d λ_d r²_d
    assert back.noise_scale == pytest.approx(float((LAM * residual).mean()), rel=1e-10)
    assert (back.scale, back.prior_precision) == (12.0, 0.4)
    assert back.noise_scale == pytest.approx(post.noise_scale, rel=1e-12)
    for n in post.names:
        torch.testing.assert_close(back.variance()[n], post.variance()[n], rtol=1e-12, atol=0)
    assert back.log_evidence() == pytest.approx(post.log_evidence(), rel=1e-12)
    torch.testing.assert_close(back.predict(x).total_variance, post.predict(x).total_variance)
