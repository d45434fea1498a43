"""``structure="full"``: the dense ``N·F + τI`` against a brute-force float64 reference."""

import pytest
import torch

import laplace_toolkit as lt
from laplace_toolkit.curvature.blocks import FullBlock
from tests.dense import dense_fisher, flat, per_sample_jacobians
from tests.models import RecurrentAttention, mlp


def _problem(n=24, seed=0):
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    model = mlp()
    x = torch.randn(n, 3, generator=g, dtype=torch.float64)
    y = torch.randn(n, 2, generator=g, dtype=torch.float64)
    return model, [(x[i:i + 8], y[i:i + 8]) for i in range(0, n, 8)], x


@pytest.mark.parametrize("fisher", ["exact", "empirical", "mc"])
def test_full_fisher_is_the_dense_fisher(fisher):
    model, loader, _ = _problem()
    prec = torch.tensor([2.0, 0.5], dtype=torch.float64)
    post = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(prec), structure="full", fisher=fisher,
                          mc_samples=2, seed=4, noise_scale=1.0, progress=False)
    assert len(post.blocks) == 1 and isinstance(post.blocks[0], FullBlock)
    F = dense_fisher(model, post.names, loader, prec, fisher, mc_samples=2, seed=4)
    torch.testing.assert_close(post.blocks[0].F, F)


def test_full_variance_samples_logdet_and_glm_match_dense():
    model, loader, x = _problem()
    post = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(), structure="full", fisher="exact",
                          progress=False)
    post.scale, post.prior_precision, post.noise_scale = 9.0, 0.4, 0.25
    F = dense_fisher(model, post.names, loader, 1.0, "exact")
    prec = 9.0 / 0.25 * F + 0.4 * torch.eye(F.shape[0], dtype=torch.float64)
    cov = torch.linalg.inv(prec)
    torch.testing.assert_close(flat(post.variance(), post.names), torch.diagonal(cov))
    torch.testing.assert_close(post.log_det_precision(), torch.logdet(prec))
    J = per_sample_jacobians(model, post.names, x[:5])
    dense = torch.einsum("bkp,pq,bkq->bk", J, cov, J)
    torch.testing.assert_close(post.predict(x[:5], method="glm").variance, dense)
    draws = post.sample_stacked(20000, seed=1)
    d = torch.cat([(draws[n] - post.map_params[n]).reshape(20000, -1) for n in post.names], 1)
    torch.testing.assert_close(d.T @ d / 20000, cov, atol=0.05 * cov.diagonal().max().item(), rtol=0)


def test_full_on_a_recurrent_attention_model_with_sequence_outputs():
    torch.manual_seed(0)
    model = RecurrentAttention().double()
    g = torch.Generator().manual_seed(1)
    x = torch.randn(6, 4, 3, generator=g, dtype=torch.float64)
    y = torch.randn(6, 4, 2, generator=g, dtype=torch.float64)
    post = lt.fit_laplace(model, [(x, y)], likelihood=lt.GaussianLikelihood(), structure="full", fisher="exact",
                          noise_scale=1.0, progress=False)
    assert post.num_params == sum(p.numel() for p in model.parameters())
    F = dense_fisher(model, post.names, [(x, y)], 1.0, "exact")
    torch.testing.assert_close(post.blocks[0].F, F)


def test_full_refuses_a_large_parameter_set_naming_the_alternatives():
    model = torch.nn.Linear(100, 100)
    x = torch.randn(4, 100)
    with pytest.raises(ValueError, match=r"10100.*structure='kfac'.*subset="):
        lt.fit_laplace(model, [(x, x)], structure="full", progress=False)
    post = lt.fit_laplace(model, [(x, x)], structure="full", subset="bias", progress=False)
    assert post.num_params == 100


def test_full_posterior_saves_and_loads(tmp_path):
    model, loader, x = _problem()
    post = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(), structure="full", fisher="exact",
                          progress=False)
    post.prior_precision, post.noise_scale = 0.7, 0.3
    post.save(tmp_path / "p.pt")
    back = lt.load_posterior(tmp_path / "p.pt", model)
    assert (back.noise_scale, back.prior_precision, back.structure) == (0.3, 0.7, "full")
    torch.testing.assert_close(back.predict(x, method="glm").total_variance,
                               post.predict(x, method="glm").total_variance)
