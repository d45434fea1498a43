"""``structure="lowrank"``: the Fisher as its gradient rows ``F = Uᵀ U``, against a brute-force float64 reference
and against ``structure="full"`` on the same model (the same posterior, so every quantity must agree)."""

import importlib
import math

import pytest
import torch
from torch import nn

import laplace_toolkit as lt
from laplace_toolkit.curvature.lowrank import LOWRANK_MAX_ROWS, LowRankBlock
from tests.dense import dense_fisher, flat, per_sample_jacobians


def _problem(n=12, seed=0, width=10):
    """A 3-10-10-2 tanh MLP (172 parameters) on 12 samples: the exact Fisher has rank ≤ 24, far below P."""
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    model = nn.Sequential(nn.Linear(3, width), nn.Tanh(), nn.Linear(width, width), nn.Tanh(),
                          nn.Linear(width, 2)).double()
    x = torch.randn(n, 3, generator=g, dtype=torch.float64)
    y = torch.randn(n, 2, generator=g, dtype=torch.float64)
    return model, [(x[i:i + 4], y[i:i + 4]) for i in range(0, n, 4)], x


@pytest.mark.parametrize("fisher", ["exact", "empirical", "mc"])
def test_the_rows_give_the_dense_fisher(fisher):
    model, loader, _ = _problem()
    prec = torch.tensor([2.0, 0.5], dtype=torch.float64)
    post = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(prec), structure="lowrank", fisher=fisher,
                          mc_samples=2, seed=4, noise_scale=1.0, progress=False)
    block = post.blocks[0]
    assert len(post.blocks) == 1 and isinstance(block, LowRankBlock)
    F = dense_fisher(model, post.names, loader, prec, fisher, mc_samples=2, seed=4)
    torch.testing.assert_close(block.U.T @ block.U, F)
    rank = int(torch.linalg.matrix_rank(F))
    assert block.rank == rank < post.num_params
    torch.testing.assert_close(block.W.T @ block.W, torch.eye(rank, dtype=torch.float64))


def test_variance_samples_logdet_and_glm_match_the_dense_posterior():
    model, loader, x = _problem()
    post = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(), structure="lowrank", fisher="exact",
                          progress=False)
    post.scale, post.prior_precision, post.noise_scale = 9.0, 0.4, 0.25
    F = dense_fisher(model, post.names, loader, 1.0, "exact")
    prec = 9.0 / 0.25 * F + 0.4 * torch.eye(F.shape[0], dtype=torch.float64)
    cov = torch.linalg.inv(prec)
    torch.testing.assert_close(flat(post.variance(), post.names), torch.diagonal(cov))
    torch.testing.assert_close(post.log_det_precision().double(), torch.logdet(prec))
    J = per_sample_jacobians(model, post.names, x[:5])
    torch.testing.assert_close(post.predict(x[:5], method="glm").variance,
                               torch.einsum("bkp,pq,bkq->bk", J, cov, J))
    torch.testing.assert_close(post.predict(x[:5], method="glm", covariance=True).covariance,
                               torch.einsum("bkp,pq,blq->bkl", J, cov, J))
    draws = post.sample_stacked(20000, seed=1)
    d = torch.cat([(draws[n] - post.map_params[n]).reshape(20000, -1) for n in post.names], 1)
    torch.testing.assert_close(d.T @ d / 20000, cov, atol=0.05 * cov.diagonal().max().item(), rtol=0)


#: 172 parameters on 24 rows (the Gram matrix's side), and 20 on 24 (``Uᵀ U``'s side)
WIDTHS = pytest.mark.parametrize("width", [10, 2])


@WIDTHS
def test_it_is_the_full_posterior_through_evidence_tuning_and_both_predictives(width):
    model, loader, x = _problem(width=width)
    assert (width == 2) == (sum(p.numel() for p in model.parameters()) < 24)
    fits = {s: lt.fit_laplace(model, loader, structure=s, progress=False) for s in ("full", "lowrank")}
    full, low = fits["full"], fits["lowrank"]
    for tau, s2 in [(1.0, None), (0.03, 0.5), (30.0, 2e-3)]:
        # eigenvalues under 1e-10 of the largest count as zero: at most ~1e-8 in log det here
        assert low.log_evidence(None, tau, s2) == pytest.approx(full.log_evidence(None, tau, s2), rel=1e-9, abs=1e-6)
    r_full, r_low = (lt.tune(p, objective="evidence", progress=False) for p in (full, low))
    assert r_low.prior_precision == pytest.approx(r_full.prior_precision, rel=1e-5)
    assert r_low.noise_scale == pytest.approx(r_full.noise_scale, rel=1e-5)
    val = [(x[:6] + 0.1, torch.randn(6, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64))]
    r_full, r_low = lt.tune(full, val, progress=False), lt.tune(low, val, progress=False)
    assert r_low.objective == r_full.objective
    assert r_low.prior_precision == pytest.approx(r_full.prior_precision, rel=1e-4)
    torch.testing.assert_close(low.predict(x, method="glm").total_variance,
                               full.predict(x, method="glm").total_variance)
    # the same standard-normal draws give the same MC moments only through the same Σ: compare by moments
    mc_low = low.predict(x, method="mc", n_samples=4000, seed=0)
    mc_full = full.predict(x, method="mc", n_samples=4000, seed=0)
    torch.testing.assert_close(mc_low.variance, mc_full.variance, rtol=0.15, atol=0.0)


@WIDTHS
def test_layer_priors_match_the_full_posterior(width):
    model, loader, _ = _problem(width=width)
    full = lt.fit_laplace(model, loader, structure="full", progress=False)
    low = lt.fit_laplace(model, loader, structure="lowrank", progress=False)
    lt.tune(full, objective="evidence", prior="layer", progress=False)
    lt.tune(low, objective="evidence", prior="layer", progress=False)
    for layer, tau in full.layer_prior_precision.items():
        assert low.layer_prior_precision[layer] == pytest.approx(tau, rel=1e-4)
    low.layer_prior_precision = full.layer_prior_precision  # the same hyperparameters: the same Σ and log det
    low.noise_scale = full.noise_scale
    torch.testing.assert_close(flat(low.variance(), low.names), flat(full.variance(), full.names))
    assert float(low.log_det_precision()) == pytest.approx(float(full.log_det_precision()), rel=1e-8)
    assert low.log_evidence() == pytest.approx(full.log_evidence(), rel=1e-8)


def test_output_noise_matches_the_full_posterior():
    model, loader, _ = _problem()
    like = lt.GaussianLikelihood(torch.ones(2, dtype=torch.float64))
    full = lt.fit_laplace(model, loader, likelihood=like, structure="full", output_noise=True, progress=False)
    low = lt.fit_laplace(model, loader, likelihood=like, structure="lowrank", output_noise=True, progress=False)
    lt.tune(full, noise="output", progress=False)
    lt.tune(low, noise="output", progress=False)
    torch.testing.assert_close(low.noise_variance, full.noise_variance, rtol=1e-4, atol=0.0)
    assert low.prior_precision == pytest.approx(full.prior_precision, rel=1e-4)


def test_saves_and_loads(tmp_path):
    model, loader, x = _problem()
    post = lt.fit_laplace(model, loader, structure="lowrank", progress=False)
    post.prior_precision, post.noise_scale = 0.7, 0.3
    post.save(tmp_path / "p.pt")
    back = lt.load_posterior(tmp_path / "p.pt", model)
    assert (back.noise_scale, back.prior_precision, back.structure) == (0.3, 0.7, "lowrank")
    torch.testing.assert_close(back.predict(x, method="glm").total_variance,
                               post.predict(x, method="glm").total_variance)


def test_goes_past_full_and_refuses_too_many_rows_naming_the_alternatives():
    model = nn.Linear(100, 100)  # 10,100 parameters: past "full"'s limit
    x = torch.randn(4, 100)
    post = lt.fit_laplace(model, [(x, x)], structure="lowrank", fisher="mc", progress=False)
    assert post.num_params == 10100 and post.blocks[0].rank <= 4
    lt.tune(post, progress=False)
    assert math.isfinite(post.log_evidence())
    rows = LOWRANK_MAX_ROWS // 100 + 1  # the exact Fisher: one row per sample and output element
    with pytest.raises(ValueError, match=r"structure='lowrank'.*fisher='mc'.*structure='kfac'"):
        lt.fit_laplace(model, [(torch.randn(rows, 100), torch.randn(rows, 100))], structure="lowrank",
                       fisher="exact", progress=False)


def test_auto_takes_lowrank_past_full_and_kfac_once_the_rows_pass_the_limits(monkeypatch):
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 70), nn.Tanh(), nn.Linear(70, 60), nn.Tanh(), nn.Linear(60, 2)).double()
    x = torch.randn(20, 3, dtype=torch.float64)
    loader = [(x[:10], torch.randn(10, 2, dtype=torch.float64)), (x[10:], torch.randn(10, 2, dtype=torch.float64))]
    assert sum(p.numel() for p in model.parameters()) > lt.fit.AUTO_FULL_MAX_PARAMS
    auto = lt.fit_laplace(model, loader, progress=False)
    low = lt.fit_laplace(model, loader, structure="lowrank", fisher="exact", progress=False)
    assert (auto.structure, auto.fisher, auto.blocks[0].rank) == ("lowrank", "exact", low.blocks[0].rank)
    torch.testing.assert_close(auto.predict(x).variance, low.predict(x).variance)
    monkeypatch.setattr("laplace_toolkit.curvature.lowrank.LOWRANK_MAX_ROWS", 30)  # the second batch passes it
    auto = lt.fit_laplace(model, loader, progress=False)
    kfac = lt.fit_laplace(model, loader, structure="kfac", fisher="mc", progress=False)
    assert (auto.structure, auto.fisher) == ("kfac", "mc")
    torch.testing.assert_close(auto.predict(x).variance, kfac.predict(x).variance)
    with pytest.raises(ValueError, match="structure='lowrank'"):  # asked for by name, it is refused instead
        lt.fit_laplace(model, loader, structure="lowrank", progress=False)


def test_auto_takes_lowrank_below_full_and_full_once_the_rows_pass_the_limits(monkeypatch):
    """Up to full's limit ``"auto"`` takes the same posterior as the rows while they fit (so that ``tune(post)``
    has the leave-one-out likelihood), and ``"full"`` once they pass the limits or from a one-shot iterator."""
    model, loader, x = _problem()
    auto = lt.fit_laplace(model, loader, progress=False)
    full = lt.fit_laplace(model, loader, structure="full", progress=False)
    assert (auto.structure, auto.fisher) == ("lowrank", "exact")
    torch.testing.assert_close(auto.predict(x).variance, full.predict(x).variance)
    assert lt.fit_laplace(model, iter(loader), likelihood=lt.GaussianLikelihood(), progress=False).structure == "full"
    monkeypatch.setattr("laplace_toolkit.curvature.lowrank.LOWRANK_MAX_ROWS", 10)  # the second batch passes it
    again = lt.fit_laplace(model, loader, progress=False)
    assert (again.structure, again.fisher) == ("full", "exact")
    torch.testing.assert_close(again.predict(x).variance, full.predict(x).variance)
    assert lt.tune(auto, progress=False).objective == "loo"
    assert lt.tune(full, progress=False).objective == "evidence"


@pytest.mark.parametrize("threshold, shown", [(1, True), (10_000, False)])
def test_a_bar_names_the_gram_eigendecomposition_of_many_rows(monkeypatch, capsys, threshold, shown):
    estimate = importlib.import_module("laplace_toolkit.curvature.estimate")  # the module, not the function

    monkeypatch.setattr(estimate, "LARGE_GRAM_ROWS", threshold)
    model, loader, _ = _problem()
    rows = sum(y.numel() for _, y in loader)  # the exact Fisher: one row per output element
    lt.fit_laplace(model, loader, structure="lowrank", fisher="exact", progress=True)
    assert (f"eigendecomposition of the {rows} × {rows} Gram matrix" in capsys.readouterr().err) == shown
