"""Each output's noise learned by the evidence, against independent oracles: the recombined curvature against a
fit at the new precisions and the brute-force dense Fisher, the evidence's maximum against a brute-force
maximisation of the dense evidence, and the closed-form per-output maximum of independent linear-Gaussian outputs."""

import math

import pytest
import torch
from scipy import optimize
from torch import nn

import laplace_toolkit as lt
from laplace_toolkit.batches import call
from laplace_toolkit.evidence import maximise_output_noise_evidence
from laplace_toolkit.output_noise import set_output_noise
from tests.dense import dense_curvature, dense_fisher
from tests.models import noisy_mlp_problem

PREC = torch.tensor([2.0, 0.5], dtype=torch.float64)
STRUCTURES = ("diag", "kfac", "full", "lowrank")


def _problem(seed: int = 0, n: int = 24):
    return noisy_mlp_problem(seed, n, [0.1, 0.8])


@pytest.mark.parametrize("structure", STRUCTURES)
def test_the_recombined_curvature_is_the_fisher_at_the_new_precisions(structure):
    model, loader = _problem()
    post = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(PREC), structure=structure,
                          fisher="exact", output_noise=True, progress=False)
    plain = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(PREC), structure=structure,
                           fisher="exact", progress=False)
    assert torch.allclose(dense_curvature(post), dense_curvature(plain), rtol=1e-10, atol=1e-12)
    set_output_noise(post, [0.04, 1.0])  # σ_d²: λ_d = σ²/σ_d² with σ² = 0.2, their geometric mean
    assert post.noise_scale == pytest.approx(0.2)
    assert torch.allclose(post.noise_variance, torch.tensor([0.04, 1.0], dtype=torch.float64))
    lam = torch.tensor([0.2 / 0.04, 0.2], dtype=torch.float64)
    refit = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(lam), structure=structure,
                           fisher="exact", progress=False)
    assert torch.allclose(dense_curvature(post), dense_curvature(refit), rtol=1e-10, atol=1e-12)
    if structure == "full":  # and against the brute-force dense GGN J^T diag(λ) J
        assert torch.allclose(dense_curvature(post), dense_fisher(model, post.names, loader, lam, "exact"),
                              rtol=1e-9, atol=1e-12)


def _dense_evidence(model, loader, names, F_parts, N, tau, s2):
    """``(N/n)·Σ log N(y; f, σ_d²) + (P/2) log τ − (τ/2)‖θ‖² − ½ log det(N·Σ_d F_d/σ_d² + τI)``, ``F_d`` at unit
    precision."""
    n, ll = 0, 0.0
    var = torch.as_tensor(s2, dtype=torch.float64)
    with torch.no_grad():
        for x, y in loader:
            r = y - call(model, x)
            ll += float((-0.5 * torch.log(2 * math.pi * var) - 0.5 * r ** 2 / var).sum())
            n += x.shape[0]
    theta = torch.cat([dict(model.named_parameters())[k].detach().reshape(-1) for k in names])
    F = sum(Fd / v for Fd, v in zip(F_parts, s2))
    logdet = torch.logdet(N * F + tau * torch.eye(theta.numel(), dtype=torch.float64))
    return (N / n) * ll + 0.5 * theta.numel() * math.log(tau) - 0.5 * tau * float(theta @ theta) - 0.5 * float(logdet)


@pytest.mark.parametrize("structure", ["diag", "full"])
def test_the_maximum_matches_a_brute_force_maximisation(structure):
    model, loader = _problem()
    post = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(PREC), structure=structure,
                          fisher="exact", output_noise=True, progress=False)
    parts = []
    for d in range(2):  # the Fisher of output d alone at unit precision, by brute force
        unit = torch.tensor([1.0, 1e-300], dtype=torch.float64) if d == 0 else torch.tensor([1e-300, 1.0])
        F = dense_fisher(model, post.names, loader, unit.double(), "exact")
        parts.append(torch.diag(torch.diagonal(F)) if structure == "diag" else F)
    N = post.scale
    result = lt.tune(post, noise="output")
    f = lambda z: -_dense_evidence(model, loader, post.names, parts, N, 10 ** z[0], [10 ** z[1], 10 ** z[2]])  # noqa
    res = optimize.minimize(f, [0.0, -1.0, -1.0], method="Nelder-Mead",
                            options={"xatol": 1e-9, "fatol": 1e-13, "maxiter": 20000, "maxfev": 20000})
    assert post.prior_precision == pytest.approx(10 ** res.x[0], rel=1e-4)
    assert post.noise_variance.tolist() == pytest.approx([10 ** res.x[1], 10 ** res.x[2]], rel=1e-4)
    assert -result.value == pytest.approx(-res.fun, rel=1e-9)
    assert post.log_evidence() == pytest.approx(-res.fun, rel=1e-9)
    shared = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(PREC), structure=structure,
                            fisher="exact", progress=False)
    assert -result.value > -lt.tune(shared).value  # the shared-ratio maximum is a special case


@pytest.mark.parametrize("structure", STRUCTURES)
def test_independent_linear_outputs_reach_their_closed_form_maxima(structure):
    # y_d = w_dᵀx with xᵀx = n·I (Hadamard rows): output d's precision is N/σ_d² + τ on its own 4 weights, so for
    # fixed τ its evidence's stationary point in u = 1/σ_d² solves σ̂²N·u² − (N − σ̂²τ − k)·u − τ = 0 (k = 4)
    h = torch.tensor([[1.0, 1.0], [1.0, -1.0]], dtype=torch.float64)
    x = torch.kron(torch.kron(h, h), h)[:, :4]
    model = nn.Linear(4, 2, bias=False).double()
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        y = model(x) + torch.randn(8, 2, generator=g, dtype=torch.float64) * torch.tensor([0.1, 1.0]).double()
    post = lt.fit_laplace(model, [(x, y)], structure=structure, fisher="exact", output_noise=True, progress=False)
    tau = 0.7
    post.prior_precision = tau
    best = maximise_output_noise_evidence(post, (1e-4, 1e10), learn_prior=False)
    with torch.no_grad():
        rv = ((model(x) - y) ** 2).mean(0)
    N, k = post.scale, 4
    for d in range(2):
        s = float(rv[d])
        b = N - s * tau - k
        u = (b + math.sqrt(b * b + 4 * s * N * tau)) / (2 * s * N)
        assert best.noise_variance[d] == pytest.approx(1 / u, rel=1e-6)
    assert best.prior_precision == tau


def test_output_noise_is_saved_and_refused_where_it_cannot_hold(tmp_path):
    model, loader = _problem()
    post = lt.fit_laplace(model, loader, structure="kfac", fisher="mc", output_noise=True, progress=False)
    lt.tune(post, noise="output")
    post.save(tmp_path / "p.pt")
    back = lt.load_posterior(tmp_path / "p.pt", model)
    assert torch.allclose(back.noise_variance, post.noise_variance)
    x = loader[0][0]
    assert torch.allclose(back.predict(x).variance, post.predict(x).variance, rtol=1e-10)
    set_output_noise(back, [0.5, 0.5])  # the per-output pieces came back too
    set_output_noise(post, [0.5, 0.5])
    assert back.log_evidence() == pytest.approx(post.log_evidence(), rel=1e-12)
    plain = lt.fit_laplace(model, loader, progress=False)
    with pytest.raises(ValueError, match="output_noise=True"):
        lt.tune(plain, noise="output")
    with pytest.raises(ValueError, match="empirical"):
        lt.fit_laplace(model, loader, fisher="empirical", output_noise=True, progress=False)
    with pytest.raises(ValueError, match="several outputs"):
        one = nn.Linear(3, 1).double()
        lt.fit_laplace(one, [(loader[0][0], loader[0][1][:, :1])], output_noise=True, progress=False)
    with pytest.raises(ValueError, match="noise='output'"):
        lt.tune(post, [loader[1]], noise="output")
    with pytest.raises(ValueError, match="noise='bogus'"):
        lt.tune(post, noise="bogus")
    het = lt.fit_laplace(model, [(x, loader[0][1][:, :1])], likelihood=lt.HeteroscedasticGaussianLikelihood(),
                         progress=False)  # the two outputs: a mean and its log-variance
    with pytest.raises(ValueError, match="HeteroscedasticGaussianLikelihood does not have"):
        lt.tune(het, objective="evidence", noise="output")
