"""The Laplace evidence, the learned noise and the tuners against independent oracles: a dense float64 brute
force, the closed-form type-II maximum of Bayesian linear regression, brute-force grids of the same objective."""

import math

import pytest
import torch
from scipy import optimize
from torch import nn

import laplace_toolkit as lt
from laplace_toolkit.batches import call
from laplace_toolkit.tuning import ValidationEvaluator, largest_supported_prior
from tests.dense import dense_fisher

PREC = torch.tensor([2.0, 0.5], dtype=torch.float64)


def _sequence_problem(model_kind: str, seed: int = 0):
    """Sequence outputs ``[B, T, 2]`` with per-output precision ratios."""
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(12, 3, 3, generator=g, dtype=torch.float64)
    if model_kind == "linear":
        model = nn.Linear(3, 2).double()
    else:
        model = nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.Linear(4, 2)).double()
    with torch.no_grad():
        y = model(x) + 0.3 * torch.randn(12, 3, 2, generator=g, dtype=torch.float64)
    return model, [(x[:6], y[:6]), (x[6:], y[6:])]


def _dense_log_evidence(model, loader, names, N, tau, s2, structure):
    """``(N/n)·Σ log N(y; f, σ²/λ) + (P/2) log τ − (τ/2)‖θ‖² − ½ log det(N·F/σ² + τI)`` by brute force."""
    F = dense_fisher(model, names, loader, PREC, "exact")
    if structure == "diag":
        F = torch.diag(torch.diagonal(F))
    n, ll = 0, 0.0
    with torch.no_grad():
        for x, y in loader:
            f = call(model, x)
            var = s2 / PREC
            ll += float((-0.5 * torch.log(2 * math.pi * var) - 0.5 * (y - f) ** 2 / var).sum())
            n += x.shape[0]
    theta = torch.cat([dict(model.named_parameters())[k].detach().reshape(-1) for k in names])
    P = theta.numel()
    logdet = torch.logdet(N * F / s2 + tau * torch.eye(P, dtype=torch.float64))
    return (N / n) * ll + 0.5 * P * math.log(tau) - 0.5 * tau * float(theta @ theta) - 0.5 * float(logdet)


@pytest.mark.parametrize("structure,model_kind", [("diag", "mlp"), ("kfac", "linear"), ("full", "mlp")])
def test_log_evidence_equals_the_dense_brute_force(structure, model_kind):
    model, loader = _sequence_problem(model_kind)
    post = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(PREC), structure=structure,
                          fisher="exact", progress=False)
    for N, tau, s2 in ((12.0, 1.0, 1.0), (7.0, 0.8, 0.3), (40.0, 3.0, 2.5)):
        dense = _dense_log_evidence(model, loader, post.names, N, tau, s2, structure)
        assert post.log_evidence(N, tau, s2) == pytest.approx(dense, rel=1e-9, abs=1e-8)


def _blr_problem(n=80, d=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, d, generator=g, dtype=torch.float64)
    y = (x @ torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64) + 0.3
         + 0.7 * torch.randn(n, generator=g, dtype=torch.float64))[:, None]
    return x, y


def _type2_maximum(x, y):
    """Closed-form marginal likelihood ``log N(y; 0, XXᵀ/τ + σ²I)`` maximised by scipy over (log τ, log σ²)."""
    X = torch.cat([x, torch.ones(len(x), 1, dtype=torch.float64)], 1)
    n = len(x)

    def neg(z):
        tau, s2 = math.exp(z[0]), math.exp(z[1])
        cov = X @ X.T / tau + s2 * torch.eye(n, dtype=torch.float64)
        return -float(torch.distributions.MultivariateNormal(torch.zeros(n, dtype=torch.float64), cov)
                      .log_prob(y[:, 0]))

    res = optimize.minimize(neg, [0.0, 0.0], method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-12,
                                                                           "maxiter": 4000})
    return math.exp(res.x[0]), math.exp(res.x[1]), -res.fun, X


@pytest.mark.parametrize("structure", ["kfac", "full", "lowrank"])
def test_learned_noise_and_prior_are_the_closed_form_type2_maximum(structure):
    x, y = _blr_problem()
    tau, s2, log_ml, X = _type2_maximum(x, y)
    # θ* is the MAP at the type-II maximum: there the Laplace evidence is exact and stationary in (τ, σ²)
    w = torch.linalg.solve(X.T @ X / s2 + tau * torch.eye(4, dtype=torch.float64), X.T @ y / s2)
    model = nn.Linear(3, 1).double()
    with torch.no_grad():
        model.weight.copy_(w[:3].T)
        model.bias.copy_(w[3])
    post = lt.fit_laplace(model, [(x[:40], y[:40]), (x[40:], y[40:])], structure=structure, fisher="exact",
                          progress=False)
    assert post.log_evidence(None, tau, s2) == pytest.approx(log_ml, rel=1e-10)
    result = lt.tune(post, objective="evidence")
    assert result.prior_precision == pytest.approx(tau, rel=1e-3)
    assert result.noise_scale == pytest.approx(s2, rel=1e-3)
    assert (post.prior_precision, post.noise_scale) == (result.prior_precision, result.noise_scale)
    torch.testing.assert_close(post.noise_variance, torch.tensor([s2], dtype=torch.float64), rtol=1e-3, atol=0)
    assert -result.value == pytest.approx(log_ml, rel=1e-8)
    assert result.study is None


def _mlp_problem(seed=0):
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(90, 1, generator=g, dtype=torch.float64) * 6
    y = torch.sin(x) + 0.2 * torch.randn(x.shape, generator=g, dtype=torch.float64)
    model = nn.Sequential(nn.Linear(1, 12), nn.Tanh(), nn.Linear(12, 1)).double()
    opt = torch.optim.Adam(model.parameters(), lr=0.02)
    for _ in range(400):
        opt.zero_grad()
        ((model(x[:70]) - y[:70]) ** 2).mean().backward()
        opt.step()
    return model, [(x[:35], y[:35]), (x[35:70], y[35:70])], [(x[70:], y[70:])]


@pytest.mark.parametrize("method", ["glm", "mc"])
def test_evidence_plus_validation_tuning_is_the_grid_optimum(method):
    model, train, val = _mlp_problem()
    post = lt.fit_laplace(model, train, structure="kfac", fisher="exact", progress=False)
    result = lt.tune(post, val, method=method, objective="evidence+nll")
    assert result.objective == "evidence+nll"
    ev = ValidationEvaluator(post, val, 30, 0, method)
    objective = lambda t, s: -post.log_evidence(None, t, s) - ev.log_likelihood(post.scale, t, s)  # noqa: E731
    assert result.value == pytest.approx(objective(result.prior_precision, result.noise_scale), rel=1e-9)
    lt0, ls0 = math.log10(result.prior_precision), math.log10(result.noise_scale)
    grid = [(lt0 + a / 10, ls0 + b / 20) for a in range(-15, 16) for b in range(-15, 16)]
    values = [objective(10 ** a, 10 ** b) for a, b in grid]
    assert result.value <= min(values) + 1e-6
    # the brute-force grid's best point sits next to the tuned one
    ga, gb = grid[min(range(len(grid)), key=values.__getitem__)]
    assert abs(ga - lt0) <= 0.1 + 1e-9 and abs(gb - ls0) <= 0.05 + 1e-9


def test_evidence_tuning_is_the_grid_optimum_for_a_diagonal_posterior():
    model, train, _ = _mlp_problem()
    post = lt.fit_laplace(model, train, structure="diag", fisher="mc", progress=False)
    result = lt.tune(post, objective="evidence")
    lt0, ls0 = math.log10(result.prior_precision), math.log10(result.noise_scale)
    grid = [(lt0 + a / 10, ls0 + b / 20) for a in range(-20, 21) for b in range(-20, 21)]
    values = [post.log_evidence(None, 10 ** a, 10 ** b) for a, b in grid]
    assert -result.value >= max(values) - 1e-7


def test_mc_validation_objective_equals_predict_at_the_same_hyperparameters():
    model, train, val = _mlp_problem()
    post = lt.fit_laplace(model, train, structure="kfac", fisher="exact", progress=False)
    ev = ValidationEvaluator(post, val, n_samples=30, seed=3, method="mc")
    ev_glm = ValidationEvaluator(post, val, method="glm")
    # the posterior holds other hyperparameters while evaluating: an evaluator that ignored its arguments and
    # read the posterior's would give the value at (7, 0.3, 0.5), which differs
    post.scale, post.prior_precision, post.noise_scale = 7.0, 0.3, 0.5
    got = ev.evaluate(55.0, 2.5, "nll", noise_scale=0.07)
    glm = ev_glm.evaluate(55.0, 2.5, "nll", noise_scale=0.07)
    elsewhere = ev.evaluate(7.0, 0.3, "nll", noise_scale=0.5), ev_glm.evaluate(7.0, 0.3, "nll", noise_scale=0.5)
    post.scale, post.prior_precision, post.noise_scale = 55.0, 2.5, 0.07
    pred, y = post.predict_loader(val, n_samples=30, seed=3, method="mc")
    assert got == pytest.approx(float(lt.metrics.gaussian_nll(pred.mean, pred.total_variance, y)), rel=1e-12)
    pred, y = post.predict_loader(val, method="glm")
    assert glm == pytest.approx(float(lt.metrics.gaussian_nll(pred.mean, pred.total_variance, y)), rel=1e-12)
    assert abs(elsewhere[0] - got) > 0.1 and abs(elsewhere[1] - glm) > 0.1


def test_learn_noise_false_keeps_the_noise():
    model, train, val = _mlp_problem()
    post = lt.fit_laplace(model, train, structure="kfac", fisher="exact", noise_scale=0.5, progress=False)
    r = lt.tune(post, objective="evidence", learn_noise=False)
    assert post.noise_scale == 0.5 and r.noise_scale == 0.5
    r = lt.tune(post, val, learn_noise=False)
    assert post.noise_scale == 0.5


def _least_squares_problem(n, p, seed, noise=0.3, val_noise=0.3, n_val=60, w_scale=1.0):
    """``y = x w + noise·ε`` (validation: ``val_noise``), θ* the least-squares (minimum-norm) solution."""
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(p, generator=g, dtype=torch.float64) * w_scale
    x, xv = torch.randn(n, p, generator=g, dtype=torch.float64), torch.randn(n_val, p, generator=g, dtype=torch.float64)
    y = (x @ w + noise * torch.randn(n, generator=g, dtype=torch.float64))[:, None]
    yv = (xv @ w + val_noise * torch.randn(n_val, generator=g, dtype=torch.float64))[:, None]
    model = nn.Linear(p, 1, bias=False).double()
    with torch.no_grad():
        model.weight.copy_((torch.linalg.pinv(x) @ y).T)
    return model, x, y, xv, yv


def _interpolating_linear_problem(n=10, p=30, seed=0):
    """More features than training points: θ* interpolates the training targets (minimum-norm solution)."""
    return _least_squares_problem(n, p, seed, w_scale=1 / math.sqrt(p))


def _dense_predictive_log_likelihood(x, xv, yv, theta, N, tau, s2):
    """``Σ_i log N(y_i; x_iᵀθ*, x_iᵀ (N·XᵀX/(n·σ²) + τI)⁻¹ x_i + σ²)`` over the validation rows, densely."""
    n, p = x.shape
    cov = torch.linalg.inv(N / n * x.T @ x / s2 + tau * torch.eye(p, dtype=torch.float64))
    var = torch.einsum("ip,pq,iq->i", xv, cov, xv) + s2
    r = yv[:, 0] - xv @ theta
    return float((-0.5 * torch.log(2 * math.pi * var) - 0.5 * r ** 2 / var).sum())


@pytest.mark.parametrize("structure", ["full", "kfac", "lowrank"])
def test_predictive_tuning_is_the_dense_maximum_of_the_validation_likelihood(structure):
    model, x, y, xv, yv = _interpolating_linear_problem(n=20, seed=1)
    post = lt.fit_laplace(model, [(x, y)], structure=structure, fisher="exact", progress=False)
    theta = model.weight.detach()[0]
    ev = ValidationEvaluator(post, [(xv, yv)])
    ll = ev.row_log_likelihoods(post.scale, 0.7, 0.2)
    assert float(ll.sum()) == pytest.approx(
        _dense_predictive_log_likelihood(x, xv, yv, theta, post.scale, 0.7, 0.2), rel=1e-10)
    assert float(ll.sum()) == pytest.approx(ev.log_likelihood(post.scale, 0.7, 0.2), rel=1e-10)

    def neg(z):
        return -_dense_predictive_log_likelihood(x, xv, yv, theta, post.scale, 10 ** z[0], 10 ** z[1])

    grid = [(a / 2, b / 2) for a in range(-8, 12) for b in range(-12, 4)]  # τ 1e-4…1e6, σ² 1e-6…1e2
    start = min(grid, key=neg)
    free = optimize.minimize(neg, start, method="Nelder-Mead", options={"xatol": 1e-8, "fatol": 1e-12})
    # τ is kept at most P / ‖θ*‖² (the largest τ at which the evidence can be stationary); here it binds
    cap = math.log10(x.shape[1] / float(theta.pow(2).sum()))
    assert largest_supported_prior(post) == pytest.approx(10 ** cap, rel=1e-12)
    assert free.x[0] > cap + 0.05
    res = optimize.minimize(neg, [min(start[0], cap - 0.1), start[1]], method="Nelder-Mead",
                            bounds=[(-4, cap), (-12, 2)], options={"xatol": 1e-8, "fatol": 1e-12})
    assert -10 < res.x[1] < 1  # an interior maximum in σ² (this problem has one; σ² → 0 is a ridge on others)
    result = lt.tune(post, [(xv, yv)], objective="predictive")
    assert result.objective == "predictive"
    assert math.log10(result.prior_precision) == pytest.approx(res.x[0], abs=2e-3)
    assert math.log10(result.noise_scale) == pytest.approx(res.x[1], abs=2e-3)
    assert result.value == pytest.approx(res.fun, rel=1e-6)
    assert (post.prior_precision, post.noise_scale) == (result.prior_precision, result.noise_scale)


def test_predictive_tuning_keeps_the_noise_above_the_training_residuals():
    """σ² is at least the MAP's training residual σ² (whose expectation, σ²·(1 − γ/n), is below the noise): with
    validation targets far less noisy than the training ones the bound binds, and the result is the dense maximum
    of the validation likelihood over τ with σ² on it."""
    p = 4
    model, x, y, xv, yv = _least_squares_problem(80, p, 3, noise=0.5, val_noise=0.01, n_val=40)
    theta = model.weight.detach()[0]
    post = lt.fit_laplace(model, [(x, y)], structure="full", progress=False)
    floor = float((y[:, 0] - x @ theta).pow(2).mean())
    assert post.residual_noise_scale() == pytest.approx(floor, rel=1e-10)
    result = lt.tune(post, [(xv, yv)], objective="predictive")
    assert result.noise_scale == pytest.approx(floor, rel=1e-9)
    cap = math.log10(p / float(theta.pow(2).sum()))
    res = optimize.minimize_scalar(
        lambda a: -_dense_predictive_log_likelihood(x, xv, yv, theta, post.scale, 10 ** a, floor),
        bounds=(-4, cap), method="bounded", options={"xatol": 1e-9})
    assert math.log10(result.prior_precision) == pytest.approx(res.x, abs=2e-3)


def test_largest_supported_prior_weighs_each_layer_by_its_prior_ratio():
    """``P / Σ_l ρ_l ‖θ*_l‖²``, by hand, with and without per-layer ratios."""
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 5), nn.Tanh(), nn.Linear(5, 1)).double()
    x = torch.randn(20, 3, dtype=torch.float64)
    post = lt.fit_laplace(model, [(x, model(x).detach())], structure="diag", progress=False)
    norms = [sum(float(q.detach().pow(2).sum()) for q in m.parameters()) for m in (model[0], model[2])]
    P = sum(q.numel() for q in model.parameters())
    assert largest_supported_prior(post) == pytest.approx(P / sum(norms), rel=1e-12)
    post.layer_prior_precision = {"0": 2.0, "2": 8.0}
    tau = post.prior_precision  # the geometric mean of the layers' τ_l
    assert largest_supported_prior(post) == pytest.approx(P / (2.0 / tau * norms[0] + 8.0 / tau * norms[1]),
                                                          rel=1e-12)


@pytest.mark.parametrize("structure", ["full", "lowrank"])
def test_auto_picks_the_strategy_that_cross_validates_better(structure):
    """``objective="auto"`` refits both candidates on 4 of 5 folds of the validation rows (the folds of the
    documented seeded permutation) and keeps the one whose held-out folds' log likelihood, computed densely, is
    higher; its result equals that strategy's own call."""
    from laplace_toolkit.validation_fits import AUTO_CANDIDATES as candidates
    from laplace_toolkit.validation_fits import CV_FOLDS

    model, x, y, xv, yv = _interpolating_linear_problem(seed=2)
    theta = model.weight.detach()[0]
    fold = torch.randperm(len(xv), generator=torch.Generator().manual_seed(0)) % CV_FOLDS
    held_out = {}
    for name in candidates:
        total = 0.0
        for k in range(CV_FOLDS):
            post = lt.fit_laplace(model, [(x, y)], structure=structure, progress=False)
            r = lt.tune(post, [(xv[fold != k], yv[fold != k])], objective=name)
            total += _dense_predictive_log_likelihood(x, xv[fold == k], yv[fold == k], theta, post.scale,
                                                      r.prior_precision, r.noise_scale)
        held_out[name] = total
    expected = max(held_out, key=held_out.__getitem__)
    post = lt.fit_laplace(model, [(x, y)], structure=structure, progress=False)
    auto = lt.tune(post, [(xv, yv)])
    assert auto.objective == expected
    same = lt.tune(lt.fit_laplace(model, [(x, y)], structure=structure, progress=False), [(xv, yv)],
                   objective=expected)
    assert (auto.prior_precision, auto.noise_scale, auto.value) == (same.prior_precision, same.noise_scale,
                                                                   same.value)
    # under 2·K validation rows there is nothing to cross-validate: the evidence keeps its voice
    few = lt.tune(lt.fit_laplace(model, [(x, y)], structure=structure, progress=False), [(xv[:2 * CV_FOLDS - 1],
                                                                                         yv[:2 * CV_FOLDS - 1])])
    assert few.objective == candidates[0]
