"""``StudentTLikelihood``: the Fisher against a float64 brute force (dense per-sample Jacobians, the closed-form
Fisher of the t, the score by autograd of ``torch.distributions.StudentT``), the evidence against a direct sum,
the predictive's noise, save / load."""

import math

import pytest
import torch
from scipy import optimize
from torch import nn

import laplace_toolkit as lt
from tests.dense import flat, per_sample_jacobians

NU = 4.0
LAM = torch.tensor([2.0, 0.5], dtype=torch.float64)  # precision per output: s_d² = σ² / λ_d


def _problem(seed=0, n=14):
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    model = nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.Linear(4, 2)).double()
    x = torch.randn(n, 3, generator=g, dtype=torch.float64)
    y = model(x).detach() + torch.distributions.StudentT(NU).sample((n, 2)).double() / LAM.sqrt()
    return model, [(x[:7], y[:7]), (x[7:], y[7:])], x, y


def _t_nll(out, y, noise_scale=1.0):
    """``−log t_ν(y; f, σ²/λ)`` per element, by torch.distributions (independent of the library)."""
    scale = (noise_scale / LAM).sqrt()
    return -torch.distributions.StudentT(NU, out, scale).log_prob(y)


@pytest.mark.parametrize("structure", ["full", "diag"])
def test_exact_fisher_is_the_closed_form_of_the_t(structure):
    model, loader, x, _ = _problem()
    post = lt.fit_laplace(model, loader, likelihood=lt.StudentTLikelihood(NU, LAM), structure=structure,
                          fisher="exact", progress=False)
    J = per_sample_jacobians(model, post.names, x)  # [B, 2, P]
    per_output = (NU + 1) / (NU + 3) * LAM  # the t's Fisher of its location, 1/s² = λ at σ² = 1
    F = torch.einsum("bkp,k,bkq->pq", J, per_output, J) / len(x)
    if structure == "full":
        torch.testing.assert_close(post.blocks[0].F, F)
    else:
        torch.testing.assert_close(flat(post.fisher_diagonal(), post.names), torch.diagonal(F))
    post.noise_scale = 0.3  # the true Fisher scales as 1/σ²
    dense_var = 1.0 / (post.scale * torch.diagonal(F) / 0.3 + post.prior_precision)
    if structure == "diag":
        torch.testing.assert_close(flat(post.variance(), post.names), dense_var)


def test_empirical_fisher_is_the_outer_product_of_the_score_and_mc_converges_to_the_exact():
    model, loader, x, y = _problem()
    lik = lt.StudentTLikelihood(NU, LAM)
    emp = lt.fit_laplace(model, loader, likelihood=lik, structure="full", fisher="empirical", progress=False)
    names = emp.names
    params = dict(model.named_parameters())
    rows = []
    for i in range(len(x)):
        loss = _t_nll(model(x[i:i + 1]), y[i:i + 1]).sum()
        rows.append(torch.cat([g.reshape(-1) for g in torch.autograd.grad(loss, [params[n] for n in names])]))
    g = torch.stack(rows)
    torch.testing.assert_close(emp.blocks[0].F, g.T @ g / len(x))
    exact = lt.fit_laplace(model, loader, likelihood=lik, structure="full", fisher="exact", progress=False)
    mc = lt.fit_laplace(model, loader, likelihood=lik, structure="full", fisher="mc", mc_samples=20000, seed=1,
                        progress=False)
    F = exact.blocks[0].F
    torch.testing.assert_close(mc.blocks[0].F, F, atol=0.03 * F.abs().max().item(), rtol=0)


def test_evidence_is_the_direct_sum_and_the_default_noise_its_maximum():
    model, loader, x, y = _problem()
    post = lt.fit_laplace(model, loader, likelihood=lt.StudentTLikelihood(NU, LAM), structure="full",
                          fisher="exact", progress=False)
    with torch.no_grad():
        out = model(x)
    direct = lambda s2: float(-_t_nll(out, y, s2).sum())  # noqa: E731
    for s2 in (1e-3, 0.37, 1.0, 2.9, 450.0):
        assert post.log_likelihood(s2) == pytest.approx(direct(s2), rel=1e-7, abs=1e-7)
    best = optimize.minimize_scalar(lambda t: -direct(10 ** t), bounds=(-3, 3), method="bounded",
                                    options={"xatol": 1e-8})
    assert math.log10(post.residual_noise_scale()) == pytest.approx(best.x, abs=2e-3)
    assert post.noise_scale == post.residual_noise_scale()
    F, P = post.blocks[0].F, post.num_params
    theta = flat(post.map_params, post.names)
    N, tau, s2 = 14.0, 0.7, 1.9
    dense = direct(s2) + 0.5 * P * math.log(tau) - 0.5 * tau * float(theta @ theta) \
        - 0.5 * float(torch.logdet(N * F / s2 + tau * torch.eye(P, dtype=torch.float64)))
    assert post.log_evidence(N, tau, s2) == pytest.approx(dense, rel=1e-9)


def test_predictive_noise_is_the_variance_of_the_t_and_save_load_round_trips(tmp_path):
    model, loader, x, _ = _problem()
    post = lt.fit_laplace(model, loader, likelihood=lt.StudentTLikelihood(NU, LAM), structure="kfac",
                          progress=False)
    lt.tune(post)
    noise = post.noise_scale / LAM * NU / (NU - 2)
    torch.testing.assert_close(post.noise_variance, noise)
    for method in ("glm", "mc"):
        pred = post.predict(x, method=method, n_samples=20)
        torch.testing.assert_close(pred.total_variance, pred.variance + noise)
    post.save(tmp_path / "t.pt")
    back = lt.load_posterior(tmp_path / "t.pt", model)
    assert isinstance(back.likelihood, lt.StudentTLikelihood) and back.likelihood.df == NU
    assert back.log_evidence() == post.log_evidence() and back.noise_scale == post.noise_scale
    torch.testing.assert_close(back.predict(x).total_variance, post.predict(x).total_variance, rtol=0, atol=0)


def test_df_at_most_two_is_refused():
    with pytest.raises(ValueError, match="df must be a number above 2"):
        lt.StudentTLikelihood(2.0)
