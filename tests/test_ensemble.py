"""Oracles for Laplace ensembles: the mixture's moments computed by hand in numpy from each member's prediction and
against a large sample of the mixture, its log density against scipy's, M = 1 against the posterior itself, the
one call against the calls it stands for, save / load round trips and the errors."""

import numpy as np
import pytest
import torch
from scipy import stats
from torch import nn

import laplace_toolkit as lt
from tests.models import mlp

SEEDS = (0, 1, 2)


def _data(n=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 3, generator=g, dtype=torch.float64)
    y = torch.stack([torch.sin(x[:, 0]) + x[:, 1], x[:, 2] ** 2], 1) + 0.2 * torch.randn(n, 2, generator=g,
                                                                                        dtype=torch.float64)
    return x, y


def _trained(seed, steps=150):
    """A small float64 MLP trained from its own seed: the members differ, so the spread of their means matters."""
    torch.manual_seed(seed)
    model = mlp(3, 2, 6)
    x, y = _data()
    opt = torch.optim.Adam(model.parameters(), lr=0.03)
    for _ in range(steps):
        opt.zero_grad()
        nn.functional.mse_loss(model(x), y).backward()
        opt.step()
    return model


@pytest.fixture(scope="module")
def problem():
    x, y = _data()
    xv, yv = _data(20, seed=1)
    xt, yt = _data(15, seed=2)
    models = [_trained(s) for s in SEEDS]
    # the evidence's τ leaves the members' spread a sizeable part of the variance, which the tests need
    ens = lt.fit_ensemble(models, [(x[:20], y[:20]), (x[20:], y[20:])], tune_kwargs={"objective": "evidence"},
                          progress=False)
    return ens, models, (x, y), (xv, yv), (xt, yt)


def _moments_by_hand(preds):
    mu = np.stack([p.mean.numpy() for p in preds])
    v = np.stack([p.variance.numpy() for p in preds])
    t = np.stack([p.total_variance.numpy() for p in preds])
    spread = mu.var(0, ddof=0)
    return mu.mean(0), v.mean(0) + spread, t.mean(0) + spread, spread


@pytest.mark.parametrize("method", ["glm", "mc"])
def test_the_mixture_moments_are_those_of_the_members_predictions(problem, method):
    ens, _, _, _, (xt, _) = problem
    preds = [p.predict(xt, n_samples=20, seed=5 + m, method=method) for m, p in enumerate(ens.posteriors)]
    mean, var, total, spread = _moments_by_hand(preds)
    assert spread.mean() > 0.1 * var.mean()  # the spread term is no rounding error: leaving it out would fail
    pred = ens.predict(xt, n_samples=20, seed=5, method=method)
    np.testing.assert_allclose(pred.mean.numpy(), mean, rtol=1e-12)
    np.testing.assert_allclose(pred.variance.numpy(), var, rtol=1e-12)
    np.testing.assert_allclose(pred.total_variance.numpy(), total, rtol=1e-12)


@pytest.mark.parametrize("method", ["glm", "mc"])
def test_the_mixture_covariance_is_the_law_of_total_covariance_of_the_members(problem, method):
    """``covariance=True``: the mixture's joint covariance of the two outputs against numpy's
    ``(1/M) Σ_m (C_m + μ_m μ_mᵀ) − μ μᵀ`` from each member's own joint prediction; its diagonal is the variance."""
    ens, _, _, _, (xt, _) = problem
    preds = [p.predict(xt, n_samples=20, seed=5 + m, method=method, covariance=True)
             for m, p in enumerate(ens.posteriors)]
    mu = np.stack([p.mean.numpy() for p in preds])  # [M, B, 2]
    second = np.mean([p.covariance.numpy() + np.einsum("bk,bl->bkl", m, m) for p, m in zip(preds, mu)], 0)
    expected = second - np.einsum("bk,bl->bkl", mu.mean(0), mu.mean(0))
    noise = np.mean([(p.total_covariance - p.covariance).numpy() for p in preds], 0)
    pred = ens.predict(xt, n_samples=20, seed=5, method=method, covariance=True)
    off = expected[:, 0, 1]
    assert np.abs(off).max() > 0.1 * np.abs(expected[:, 0, 0]).mean()  # the cross terms are no rounding error
    np.testing.assert_allclose(pred.covariance.numpy(), expected, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(pred.total_covariance.numpy(), expected + noise, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.diagonal(pred.covariance.numpy(), axis1=1, axis2=2), pred.variance.numpy(),
                               rtol=1e-9)
    np.testing.assert_allclose(np.diagonal(pred.total_covariance.numpy(), axis1=1, axis2=2),
                               pred.total_variance.numpy(), rtol=1e-9)
    assert ens.predict(xt, method=method).covariance is None
    empty = ens.predict(xt[:0], n_samples=4, method=method, covariance=True)
    assert empty.covariance.shape == (0, 2, 2) and empty.mean.shape == (0, 2)


@pytest.mark.parametrize("method", ["glm", "mc"])
def test_one_member_is_the_posterior(problem, method):
    ens, _, _, _, (xt, yt) = problem
    post = ens.posteriors[1]
    one = lt.LaplaceEnsemble([post])
    a, b = one.predict(xt, seed=3, method=method), post.predict(xt, seed=3, method=method)
    for f in ("mean", "variance", "total_variance"):
        torch.testing.assert_close(getattr(a, f), getattr(b, f), rtol=0, atol=0)
    gaussian = lt.metrics.gaussian_nll(b.mean, b.total_variance, yt)
    torch.testing.assert_close(one.nll(xt, yt, seed=3, method=method), gaussian, rtol=1e-12, atol=0)


def test_log_prob_is_the_mixture_density(problem):
    ens, _, _, _, (xt, yt) = problem
    preds = [p.predict(xt) for p in ens.posteriors]
    density = np.mean([stats.norm.pdf(yt.numpy(), p.mean.numpy(), np.sqrt(p.total_variance.numpy()))
                       for p in preds], 0)
    log_prob = ens.log_prob(xt, yt)
    assert log_prob.shape == yt.shape and log_prob.dtype == torch.float64
    np.testing.assert_allclose(log_prob.numpy(), np.log(density), rtol=1e-10)
    assert float(ens.nll(xt, yt)) == pytest.approx(-np.log(density).mean(), rel=1e-10)
    pred = ens.predict(xt)  # the mixture's own density is not the Gaussian of its moments
    assert abs(float(ens.nll(xt, yt)) - float(lt.metrics.gaussian_nll(pred.mean, pred.total_variance, yt))) > 1e-3


def test_the_moments_are_those_of_a_large_sample_of_the_mixture(problem):
    ens, _, _, _, (xt, _) = problem
    preds = ens.predict_members(xt)
    rng = np.random.default_rng(0)
    n = 400_000
    member = rng.integers(len(preds), size=n)
    mu = np.stack([p.mean.numpy() for p in preds])[member]  # [n, B, D]
    pred = ens.predict(xt)
    for field, target in (("variance", pred.variance), ("total_variance", pred.total_variance)):
        sd = np.sqrt(np.stack([getattr(p, field).numpy() for p in preds])[member])
        draws = mu + sd * rng.standard_normal(mu.shape)
        se_mean = np.sqrt(target.numpy() / n)
        assert np.all(np.abs(draws.mean(0) - pred.mean.numpy()) < 5 * se_mean)
        np.testing.assert_allclose(draws.var(0), target.numpy(), rtol=0.03)


def test_fit_ensemble_is_fit_and_tune_of_each_model(problem):
    _, models, (x, y), val, (xt, _) = problem
    train = [(x, y)]
    ens = lt.fit_ensemble(models[:2], train, [val], tune_kwargs={"objective": "evidence+nll"}, progress=False,
                          structure="diag")
    tuned = lt.fit_ensemble(models[:2], train, progress=False, structure="diag", tune=False)
    for model, member, untuned in zip(models, ens.posteriors, tuned.posteriors):
        post = lt.fit_laplace(model, train, structure="diag", progress=False)
        assert untuned.hyperparameters == post.hyperparameters  # tune=False: the fit's hyperparameters
        lt.tune(post, [val], objective="evidence+nll", progress=False)
        assert member.structure == "diag" and member.hyperparameters == post.hyperparameters
        assert post.hyperparameters != untuned.hyperparameters
        torch.testing.assert_close(member.predict(xt).total_variance, post.predict(xt).total_variance)


def test_save_and_load_give_the_same_predictions(problem, tmp_path):
    ens, models, _, _, (xt, yt) = problem
    path = tmp_path / "ensemble.pt"
    ens.save(path)
    loaded = lt.load_ensemble(path, models)
    assert len(loaded) == len(ens)
    for method in ("glm", "mc"):
        a, b = ens.predict(xt, seed=4, method=method), loaded.predict(xt, seed=4, method=method)
        for f in ("mean", "variance", "total_variance"):
            torch.testing.assert_close(getattr(a, f), getattr(b, f), rtol=0, atol=0)
    torch.testing.assert_close(loaded.nll(xt, yt), ens.nll(xt, yt), rtol=0, atol=0)
    fresh = [mlp(3, 2, 6) for _ in models]  # other weights: load_map=True copies each member's MAP in
    with_map = lt.load_ensemble(path, fresh, load_map=True)
    torch.testing.assert_close(with_map.predict(xt).mean, ens.predict(xt).mean, rtol=0, atol=0)
    torch.testing.assert_close(fresh[2](xt), models[2](xt), rtol=0, atol=0)


def test_load_refuses_a_wrong_model_a_wrong_count_and_a_wrong_file(problem, tmp_path):
    ens, models, _, _, _ = problem
    path = tmp_path / "ensemble.pt"
    ens.save(path)
    with pytest.raises(ValueError, match=r"not the MAP of the posterior in .*ensemble\.pt \(member 0\)"):
        lt.load_ensemble(path, [models[1], models[0], models[2]])
    with pytest.raises(ValueError, match=r"holds 3 members, got 2 models"):
        lt.load_ensemble(path, models[:2])
    single = tmp_path / "posterior.pt"
    ens.posteriors[0].save(single)
    with pytest.raises(ValueError, match="use load_posterior"):
        lt.load_ensemble(single, models)
    with pytest.raises(ValueError, match="holds no laplace_toolkit posterior"):
        lt.load_posterior(path, models[0])
    state = ens.state_dict()
    state["members"][1] = {"format_version": 99}
    lt.persistence.save_state(state, path)
    with pytest.raises(ValueError, match=r"member 1\) is posterior format 99"):
        lt.load_ensemble(path, models)
    (tmp_path / "junk.pt").write_bytes(b"not a file torch wrote")
    with pytest.raises(ValueError, match="not readable as a laplace_toolkit ensemble"):
        lt.load_ensemble(tmp_path / "junk.pt", models)


def test_the_errors_name_what_is_wrong(problem):
    ens, models, (x, y), _, _ = problem
    train = [(x, y)]
    with pytest.raises(ValueError, match="at least one model"):
        lt.fit_ensemble([], train)
    with pytest.raises(TypeError, match=r"models\[1\] must be a torch.nn.Module, got str"):
        lt.fit_ensemble([models[0], "model"], train)
    with pytest.raises(ValueError, match=r"models\[1\] outputs shape \(40, 1\).*models\[0\] \(40, 2\)"):
        lt.fit_ensemble([models[0], mlp(3, 1, 6)], train)
    with pytest.raises(ValueError, match="train_loader is a one-shot iterator"):
        lt.fit_ensemble(models, iter(train))
    with pytest.raises(ValueError, match=r"models\[2\] is models\[0\]: .*\[model\] \* M repeats one object"):
        lt.fit_ensemble([models[0], models[1], models[0]], train)
    copy = mlp(3, 2, 6)
    copy.load_state_dict(models[1].state_dict())
    with pytest.raises(ValueError, match=r"models\[2\] has the weights of models\[1\]"):
        lt.fit_ensemble([models[0], models[1], copy], train)
    with pytest.raises(ValueError, match="at least one posterior"):
        lt.LaplaceEnsemble([])
    with pytest.raises(TypeError, match=r"posteriors\[1\] must be a laplace_toolkit.Posterior, got Sequential"):
        lt.LaplaceEnsemble([ens.posteriors[0], models[1]])
    other = lt.fit_laplace(mlp(3, 1, 6), [(x, y[:, :1])], progress=False)
    with pytest.raises(ValueError, match=r"member 1 predicts shape \(40, 1\), member 0 \(40, 2\)"):
        lt.LaplaceEnsemble([ens.posteriors[0], other]).predict(x)
    with pytest.raises(ValueError, match="targets have shape"):
        ens.log_prob(x, y[:, :1])
