"""A likelihood written by a user against ``lt.Likelihood`` alone (no library class inherited): a unit-precision
Gaussian, re-implemented. Through every structure, Fisher type, both predictives, tuning and save / load it must
give what the built-in ``GaussianLikelihood`` gives, which the other tests check against dense oracles."""

import math
from typing import ClassVar

import pytest
import torch
from torch import nn

import laplace_toolkit as lt
from laplace_toolkit.likelihood import REGISTRY


class MyGaussian:
    """``y ~ N(f, σ²)``, σ² the posterior's noise scale."""

    name: ClassVar[str] = "test_my_gaussian"
    learns_noise: ClassVar[bool] = True

    def target_shape(self, output):
        return output.shape

    def mean(self, output):
        return output

    def loss(self, output, target):
        return 0.5 * ((output - target) ** 2).reshape(len(output), -1).sum(1).mean()

    def log_prob(self, output, target, noise_scale=1.0):
        return -0.5 * (math.log(2 * math.pi * noise_scale) + (target - output) ** 2 / noise_scale)

    def backward_vectors(self, output, target, fisher, mc_samples, generator):
        if fisher == "empirical":
            return (output - target).detach()[None], [1.0]
        if fisher == "mc":
            eps = torch.randn((mc_samples, *output.shape), generator=generator, dtype=output.dtype)
            return eps, [1.0 / mc_samples] * mc_samples
        if fisher == "exact":
            K = output[0].numel()
            eye = torch.eye(K, dtype=output.dtype).reshape(K, 1, *output.shape[1:])
            return eye.expand(K, *output.shape).clone(), [1.0] * K
        raise ValueError(f"unknown fisher {fisher!r}")

    def fisher_scale(self, noise_scale, fisher):
        return 1.0 / noise_scale ** (2 if fisher == "empirical" else 1)

    def noise_variance(self, noise_scale, like):
        return torch.full_like(like, noise_scale)

    def sample_moments(self, output, noise_variance):
        return output, noise_variance.expand(output.shape)

    def glm_prediction(self, mean, variance, noise_variance):
        return lt.Prediction(mean, variance, variance + noise_variance)

    def evidence_statistics(self, output, target):
        return ((output - target) ** 2).sum()[None]  # Σ r² over every element

    def log_likelihood(self, residuals, noise_scale):
        n = residuals.rows * residuals.residual_variance.numel()
        return float(-0.5 * n * math.log(2 * math.pi * noise_scale) - 0.5 * residuals.statistics[0] / noise_scale)

    def default_noise_scale(self, residuals):
        return float(residuals.residual_variance.mean())

    def state_dict(self):
        return {}

    @classmethod
    def from_state(cls, state):
        return cls()


def _problem():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 6), nn.Tanh(), nn.Linear(6, 2)).double()
    x = torch.randn(24, 3, dtype=torch.float64)
    y = torch.sin(x[:, :2]) + 0.2 * torch.randn(24, 2, dtype=torch.float64)
    return model, [(x[:12], y[:12]), (x[12:], y[12:])], [(x[:6], y[:6] + 0.1)], x


def _pair(model, train, structure, fisher):
    kw = dict(structure=structure, fisher=fisher, progress=False, mc_samples=3, seed=4)
    return (lt.fit_laplace(model, train, likelihood=MyGaussian(), **kw),
            lt.fit_laplace(model, train, likelihood=lt.GaussianLikelihood(), **kw))


@pytest.mark.parametrize("structure", ["diag", "kfac", "full", "lowrank"])
@pytest.mark.parametrize("fisher", ["mc", "empirical", "exact"])
def test_a_user_likelihood_gives_the_built_in_posterior(structure, fisher):
    model, train, _, x = _problem()
    mine, ref = _pair(model, train, structure, fisher)
    assert mine.noise_scale == pytest.approx(ref.noise_scale, rel=1e-12)
    for post in (mine, ref):
        post.hyperparameters = lt.Hyperparameters(20.0, 0.5, 0.05)
    for n in ref.names:
        torch.testing.assert_close(mine.variance()[n], ref.variance()[n])
    assert mine.log_evidence() == pytest.approx(ref.log_evidence(), rel=1e-10)
    for method in ("glm", "mc"):
        a, b = mine.predict(x, method=method, n_samples=7), ref.predict(x, method=method, n_samples=7)
        torch.testing.assert_close(a.total_variance, b.total_variance)
        torch.testing.assert_close(a.mean, b.mean)


def test_a_user_likelihood_tunes_and_saves_like_the_built_in(tmp_path):
    model, train, val, x = _problem()
    mine, ref = _pair(model, train, "kfac", "mc")
    for objective in ("evidence", "evidence+nll"):
        r_mine = lt.tune(mine, None if objective == "evidence" else val, objective=objective)
        r_ref = lt.tune(ref, None if objective == "evidence" else val, objective=objective)
        assert r_mine.prior_precision == pytest.approx(r_ref.prior_precision, rel=1e-6)
        assert r_mine.noise_scale == pytest.approx(r_ref.noise_scale, rel=1e-6)
    r_mine = lt.tune(mine, val, objective="nll", n_trials=4, progress=False, method="mc", n_samples=5)
    r_ref = lt.tune(ref, val, objective="nll", n_trials=4, progress=False, method="mc", n_samples=5)
    assert r_mine.value == pytest.approx(r_ref.value, rel=1e-9)
    assert (mine.scale, mine.prior_precision) == pytest.approx((ref.scale, ref.prior_precision), rel=1e-9)

    with pytest.raises(ValueError, match="not registered"):
        mine.save(tmp_path / "mine.pt")
    lt.register_likelihood(MyGaussian)
    try:
        mine.save(tmp_path / "mine.pt")
        back = lt.load_posterior(tmp_path / "mine.pt", model)
        assert isinstance(back.likelihood, MyGaussian)
        assert back.hyperparameters == mine.hyperparameters
        assert back.log_evidence() == mine.log_evidence()
        torch.testing.assert_close(back.predict(x).total_variance, mine.predict(x).total_variance, rtol=0, atol=0)
    finally:
        del REGISTRY[MyGaussian.name]
    with pytest.raises(ValueError, match="'test_my_gaussian', which is not registered"):
        lt.load_posterior(tmp_path / "mine.pt", model)
    back = lt.load_posterior(tmp_path / "mine.pt", model, likelihood=MyGaussian())
    assert back.log_evidence() == mine.log_evidence()


def test_an_object_that_is_not_a_likelihood_is_refused_naming_what_it_lacks():
    model, train, _, _ = _problem()
    with pytest.raises(TypeError, match=r"lacks \[.*'backward_vectors'"):
        lt.fit_laplace(model, train, likelihood=object(), progress=False)


@pytest.mark.parametrize("cls", [lt.GaussianLikelihood, lt.StudentTLikelihood, lt.HeteroscedasticGaussianLikelihood])
def test_a_likelihood_class_given_for_an_instance_is_refused_naming_it(cls):
    model, train, _, _ = _problem()
    with pytest.raises(TypeError, match=rf"an instance, got the class {cls.__name__}: pass {cls.__name__}\(\.\.\.\)"):
        lt.fit_laplace(model, train, likelihood=cls, progress=False)


def test_load_posterior_checks_the_likelihood_it_is_given(tmp_path):
    model, train, _, _ = _problem()
    post = lt.fit_laplace(model, train, progress=False)
    post.save(tmp_path / "post.pt")
    with pytest.raises(TypeError, match="an instance, got the class GaussianLikelihood"):
        lt.load_posterior(tmp_path / "post.pt", model, likelihood=lt.GaussianLikelihood)
    with pytest.raises(TypeError, match=r"lacks \[.*'backward_vectors'"):
        lt.load_posterior(tmp_path / "post.pt", model, likelihood=object())
    assert isinstance(lt.load_posterior(tmp_path / "post.pt", model, likelihood=lt.GaussianLikelihood()).likelihood,
                      lt.GaussianLikelihood)
