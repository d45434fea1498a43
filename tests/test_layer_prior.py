"""A prior precision per layer against independent oracles: the evidence against a dense float64 brute force (the
data's log likelihood summed directly, ``torch.logdet`` of the dense precision), the maximiser against a
brute-force Nelder–Mead maximisation of that dense function, the closed-form maximum of independent layers with
equal curvature, and every predictive, the marginals and samples against the dense ``(N·c·F + diag(τ))⁻¹``."""

import math

import pytest
import torch
from scipy import optimize
from torch import nn

import laplace_toolkit as lt
from laplace_toolkit.batches import call
from laplace_toolkit.evidence import maximise_layer_evidence
from laplace_toolkit.layer_prior import layer_log_evidence
from tests.dense import dense_curvature, dense_fisher, dense_posterior_covariance, jacobians_at_map
from tests.models import noisy_mlp_problem

PREC = torch.tensor([2.0, 0.5], dtype=torch.float64)
STRUCTURES = ("diag", "kfac", "full", "lowrank")


def _problem(seed: int = 0, n: int = 24):
    return noisy_mlp_problem(seed, n, 0.3, 3.0)  # layers of different scales


def _fit(structure: str, seed: int = 0):
    model, loader = _problem(seed)
    post = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(PREC), structure=structure,
                          fisher="exact", progress=False)
    return post, model, loader


def _dense_setup(post, model, loader, structure):
    """The dense F (by brute force for diag / full, from the Kronecker factors for kfac), the data's Gaussian
    log likelihood as a function of σ², the flattened MAP and each parameter's layer index."""
    if structure == "kfac":
        F = dense_curvature(post)
    else:
        F = dense_fisher(model, post.names, loader, PREC, "exact")
        F = torch.diag(torch.diagonal(F)) if structure == "diag" else F
    with torch.no_grad():
        residuals = [(y - call(model, x)) for x, y in loader]
    n = sum(r.shape[0] for r in residuals)

    def log_lik(s2):
        var = s2 / PREC
        return sum(float((-0.5 * torch.log(2 * math.pi * var) - 0.5 * r ** 2 / var).sum()) for r in residuals)

    params = dict(model.named_parameters())
    theta = torch.cat([params[k].detach().reshape(-1) for k in post.names])
    layers = list(post.layers)
    index = torch.cat([torch.full((params[k].numel(),), layers.index(k.rpartition(".")[0])) for k in post.names])
    return F, log_lik, n, theta, index


def _dense_evidence(setup, N, taus, s2):
    """``(N/n)·log p(D|θ*; σ²) + Σ_p [½ log τ_p − ½ τ_p θ_p²] − ½ log det(N·F/σ² + diag(τ_p))``."""
    F, log_lik, n, theta, index = setup
    tau = torch.as_tensor(taus, dtype=torch.float64)[index]
    logdet = torch.logdet(N * F / s2 + torch.diag(tau))
    return (N / n) * log_lik(s2) + float(0.5 * torch.log(tau).sum() - 0.5 * (tau * theta ** 2).sum()) \
        - 0.5 * float(logdet)


@pytest.mark.parametrize("structure", STRUCTURES)
def test_layer_evidence_equals_the_dense_brute_force(structure):
    post, model, loader = _fit(structure)
    setup = _dense_setup(post, model, loader, structure)
    for N, taus, s2 in ((24.0, (1.0, 1.0), 1.0), (24.0, (0.3, 7.0), 0.4), (60.0, (5.0, 0.2), 2.0)):
        priors = dict(zip(post.layers, taus))
        dense = _dense_evidence(setup, N, taus, s2)
        assert layer_log_evidence(post, priors, N, s2) == pytest.approx(dense, rel=1e-9, abs=1e-8)
        post.scale, post.noise_scale, post.layer_prior_precision = N, s2, priors  # the posterior's own evidence
        assert post.log_evidence() == pytest.approx(dense, rel=1e-9, abs=1e-8)


@pytest.mark.parametrize("structure", STRUCTURES)
def test_the_maximiser_matches_a_brute_force_maximisation(structure):
    post, model, loader = _fit(structure)
    setup = _dense_setup(post, model, loader, structure)
    N = post.scale
    result = lt.tune(post, objective="evidence", prior="layer")
    res = optimize.minimize(lambda z: -_dense_evidence(setup, N, [10 ** z[0], 10 ** z[1]], 10 ** z[2]),
                            [0.0, 0.0, 0.0], method="Nelder-Mead",
                            options={"xatol": 1e-9, "fatol": 1e-13, "maxiter": 20000, "maxfev": 20000})
    brute_taus, brute_s2 = [10 ** v for v in res.x[:2]], 10 ** res.x[2]
    got = post.layer_prior_precision
    for layer, tau in zip(post.layers, brute_taus):
        assert got[layer] == pytest.approx(tau, rel=1e-4)
    assert post.noise_scale == pytest.approx(brute_s2, rel=1e-4)
    assert -result.value == pytest.approx(-res.fun, rel=1e-10, abs=1e-8)
    assert result.layer_prior_precision == got
    assert result.prior_precision == pytest.approx(math.sqrt(brute_taus[0] * brute_taus[1]), rel=1e-4)
    # the per-layer maximum is at least the one-τ maximum (the same function restricted to τ_1 = τ_2)
    scalar = lt.tune(post, objective="evidence")
    assert -result.value >= -scalar.value - 1e-9
    assert post.hyperparameters.prior_ratios is None  # prior="scalar" is one τ again


class TwoIndependentLayers(nn.Module):
    """``y = a·x[:, :2] + b·x[:, 2:]``: two bias-free layers on orthogonal input columns."""

    def __init__(self):
        super().__init__()
        self.a = nn.Linear(2, 1, bias=False)
        self.b = nn.Linear(2, 1, bias=False)

    def forward(self, x):
        return self.a(x[:, :2]) + self.b(x[:, 2:])


@pytest.mark.parametrize("structure", STRUCTURES)
def test_independent_layers_reach_the_closed_form_maximum(structure):
    # x has orthogonal columns with xᵀx = n·I, so the exact Fisher is I and every parameter's precision is
    # N/σ² + τ_l: the evidence's stationary point in τ_l solves m·τ² + m·a·τ − P·a = 0, a = N/σ², m = ‖θ_l‖²
    h = torch.tensor([[1.0, 1.0], [1.0, -1.0]], dtype=torch.float64)
    x = torch.kron(torch.kron(h, h), h)[:, :4]  # 8 rows of a Hadamard matrix
    model = TwoIndependentLayers().double()
    with torch.no_grad():
        model.a.weight.copy_(torch.tensor([[0.8, -0.3]]))
        model.b.weight.copy_(torch.tensor([[2.5, 1.7]]))
        y = model(x) + 0.2 * torch.randn(8, 1, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    post = lt.fit_laplace(model, [(x, y)], structure=structure, fisher="exact", progress=False)
    assert torch.allclose(dense_curvature(post), torch.eye(4, dtype=torch.float64))
    post.noise_scale = 0.05
    lt.tune(post, objective="evidence", prior="layer", learn_noise=False)
    a = post.scale / 0.05
    for layer, w in (("a", model.a.weight), ("b", model.b.weight)):
        m, P = float((w.detach() ** 2).sum()), 2
        closed = (-m * a + math.sqrt((m * a) ** 2 + 4 * m * P * a)) / (2 * m)
        assert post.layer_prior_precision[layer] == pytest.approx(closed, rel=1e-6)
    assert post.noise_scale == 0.05


def _identity_noise(post):
    """Per block, standard-normal draws replaced by the rows of an identity over all P coordinates, so the
    deviations ``D`` ``[P, P]`` satisfy ``DᵀD = Σ``."""
    noise = post.noise(post.num_params)
    P, start, out = post.num_params, 0, []
    for block in noise:
        d = {}
        for k, z in block.items():
            size = z[0].numel()
            eye = torch.zeros(P, size, dtype=z.dtype)
            eye[start:start + size] = torch.eye(size, dtype=z.dtype)
            d[k], start = eye.reshape(z.shape), start + size
        out.append(d)
    assert start == P
    return out


@pytest.mark.parametrize("structure", STRUCTURES)
def test_every_predictive_uses_the_layer_priors_and_one_percent_in_one_layer_moves_them(structure):
    post, model, loader = _fit(structure)
    x = loader[0][0][:5]
    J = jacobians_at_map(post, x)

    def check_against_dense():
        Sigma = dense_posterior_covariance(post)
        flat_var = torch.cat([v.reshape(-1) for v in post.variance().values()])
        assert torch.allclose(flat_var, torch.diagonal(Sigma), rtol=1e-8, atol=1e-12)
        dev = post.deviations(_identity_noise(post))
        D = torch.cat([dev[n].reshape(dev[n].shape[0], -1) for n in post.names], 1)
        assert torch.allclose(D.T @ D, Sigma, rtol=1e-7, atol=1e-10)  # the samples' covariance
        assert float(post.log_det_precision()) == pytest.approx(-float(torch.logdet(Sigma)), rel=1e-9)
        dense = torch.einsum("bkp,pq,blq->bkl", J, Sigma, J)
        pred = post.predict(x, method="glm", covariance=True)
        assert torch.allclose(pred.variance.reshape(5, -1), torch.diagonal(dense, dim1=1, dim2=2), rtol=1e-7)
        assert torch.allclose(pred.covariance, dense, rtol=1e-7, atol=1e-10)
        return pred

    post.layer_prior_precision = {"0": 0.7, "2": 4.0}
    before = check_against_dense()
    mc_before = post.predict(x, method="mc", n_samples=50, seed=3)
    post.layer_prior_precision = {"0": 0.7, "2": 4.0 * 1.01}
    after = check_against_dense()
    mc_after = post.predict(x, method="mc", n_samples=50, seed=3)
    change = (after.variance / before.variance - 1).abs().max()
    assert 1e-5 < change < 0.01  # a 1 % larger precision of one layer: each variance shrinks by under 1 %
    assert (after.variance <= before.variance + 1e-15).all()
    assert not torch.allclose(mc_after.variance, mc_before.variance, rtol=1e-6, atol=0)


def test_layer_priors_are_saved_loaded_and_shown(tmp_path):
    post, model, loader = _fit("full")
    lt.tune(post, objective="evidence", prior="layer")
    taus = post.layer_prior_precision
    assert taus["0"] != pytest.approx(taus["2"], rel=1e-3)
    assert "layer_prior_precision={'0': " in repr(post)
    post.save(tmp_path / "p.pt")
    back = lt.load_posterior(tmp_path / "p.pt", model)
    assert back.layer_prior_precision == pytest.approx(taus, rel=1e-12)
    x = loader[0][0]
    assert torch.allclose(back.predict(x).variance, post.predict(x).variance, rtol=1e-10)
    assert back.log_evidence() == pytest.approx(post.log_evidence(), rel=1e-12)
    back.layer_prior_precision = None  # one τ again: the geometric mean
    assert back.hyperparameters.prior_ratios is None
    assert back.prior_precision == pytest.approx(math.sqrt(taus["0"] * taus["2"]), rel=1e-12)


def test_layer_ratios_stay_when_a_validation_objective_tunes_the_level():
    post, model, loader = _fit("kfac")
    best = maximise_layer_evidence(post, (1e-4, 1e10))
    result = lt.tune(post, [loader[1]], prior="layer", objective="predictive")
    ratio = best.layer_prior_precision["2"] / best.layer_prior_precision["0"]
    got = post.layer_prior_precision
    assert got["2"] / got["0"] == pytest.approx(ratio, rel=1e-9)
    assert result.layer_prior_precision == got


def test_bad_layer_priors_are_refused_by_name():
    post, _, _ = _fit("diag")
    with pytest.raises(ValueError, match="prior='bogus'"):
        lt.tune(post, prior="bogus")
    every = r"each of the posterior's layers \['0', '2'\] and to no other; "
    with pytest.raises(ValueError, match=every + r"missing: \['2'\]"):
        post.layer_prior_precision = {"0": 1.0}
    with pytest.raises(ValueError, match=r"unknown: \['9'\]$"):  # a misspelt layer is not ignored
        post.layer_prior_precision = {"0": 1.0, "2": 1.0, "9": 4.0}
    with pytest.raises(ValueError, match=r"unknown: \['2\.weight'\]; missing: \['2'\]"):
        post.layer_prior_precision = {"0": 1.0, "2.weight": 1.0}
    with pytest.raises(ValueError, match="layer '0'"):
        post.layer_prior_precision = {"0": -1.0, "2": 1.0}
    assert post.hyperparameters.prior_ratios is None  # a refused value changes nothing
