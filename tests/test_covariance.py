"""The joint predictive covariance ``predict(..., covariance=True)``: the GLM's ``J Σ Jᵀ`` against per-sample
Jacobians from ``torch.func.jacrev`` at θ_MAP and the dense ``Σ = (N·c·F + τI)⁻¹`` for every structure, layer
kind and both Gaussian likelihoods; the MC's against ``np.cov`` of the sampled means; each diagonal against
``variance`` / ``total_variance``."""

import numpy as np
import pytest
import torch

import laplace_toolkit as lt
from tests.dense import dense_posterior_covariance, jacobians_at_map
from tests.models import ConvBN, Custom, DictTupleModel, RecurrentAttention, mlp

HET = lt.HeteroscedasticGaussianLikelihood()


def _problem(kind: str, heteroscedastic: bool = False):
    """A float64 model, its inputs and targets: ``[B, D]`` or sequence ``[B, T, D]`` outputs."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    D = 3 if kind in ("mlp", "sequence") else 2
    width = 2 * D if heteroscedastic else D
    if kind == "mlp":                  # [B, 3]
        model, x = mlp(d_out=width), r(7, 3)
    elif kind == "sequence":           # a Linear over [B, T, F] inputs: weights shared over 4 steps, [B, 4, 3]
        model, x = mlp(d_out=width), r(7, 4, 3)
    elif kind == "lstm_mha":           # LSTM → attention → LayerNorm → Linear per step, [B, 4, 2]
        model, x = RecurrentAttention(d_out=width).double(), r(5, 4, 3)
    elif kind == "conv":               # Conv2d (shared over positions) → BatchNorm2d → Conv2d → Linear, [B, 2]
        model, x = ConvBN().double(), r(6, 2, 8, 8)
    elif kind == "embedding":
        model = DictTupleModel().double()
        x = (r(6, 4), torch.randint(0, 5, (6, 3), generator=g))
    else:                              # a parameter outside any module: the torch.func fallback
        model, x = Custom().double(), r(6, 3)
    with torch.no_grad():
        out = model(*x) if isinstance(x, tuple) else model(x)
    y = r(*out.shape[:-1], D)
    return model, x, y


def _fit(kind, structure, heteroscedastic=False):
    model, x, y = _problem(kind, heteroscedastic)
    likelihood = HET if heteroscedastic else lt.GaussianLikelihood(torch.tensor([2.0, 0.5, 1.0][:y.shape[-1]]))
    loader = [((x[0][:4], x[1][:4]), y[:4]), ((x[0][4:], x[1][4:]), y[4:])] if isinstance(x, tuple) else \
        [(x[:4], y[:4]), (x[4:], y[4:])]
    post = lt.fit_laplace(model, loader, likelihood=likelihood, structure=structure, fisher="exact", progress=False)
    post.prior_precision = 0.7
    if not heteroscedastic:
        post.noise_scale = 0.4
    return post, x


def _dense_output_covariance(post, x):
    """``J Σ Jᵀ`` ``[B, K, K]`` over all the model's output elements, by brute force."""
    J = jacobians_at_map(post, x)
    return torch.einsum("bkp,pq,blq->bkl", J, dense_posterior_covariance(post), J)


# the full and low-rank blocks' contractions are the same for every model; the LSTM's full Fisher alone takes 20 s
CASES = [(k, s) for k in ("mlp", "sequence", "conv", "lstm_mha", "embedding", "fallback")
         for s in ("diag", "kfac", "full", "lowrank")
         if (k, s) not in {("lstm_mha", "full"), ("lstm_mha", "lowrank")}] + \
    [(k, "ekfac") for k in ("sequence", "conv", "lstm_mha", "embedding")]  # EKFAC: weights shared over positions


@pytest.mark.parametrize("kind, structure", CASES)
def test_glm_covariance_equals_dense_jacobians(kind, structure):
    post, x = _fit(kind, structure)
    pred = post.predict(x, method="glm", covariance=True, chunk_size=3)
    dense = _dense_output_covariance(post, x)
    torch.testing.assert_close(pred.covariance, dense)
    B, K = dense.shape[:2]
    noise = post.noise_variance.expand(pred.mean.shape).reshape(B, K)  # σ²/λ_d, repeated over a sequence's steps
    torch.testing.assert_close(pred.total_covariance, dense + torch.diag_embed(noise))
    assert pred.covariance.shape == (B, pred.mean[0].numel(), pred.mean[0].numel())


@pytest.mark.parametrize("structure", ["diag", "kfac", "ekfac", "full", "lowrank"])
@pytest.mark.parametrize("kind", ["mlp", "sequence"])
def test_heteroscedastic_glm_covariance_is_the_means_block_plus_the_lognormal_noise(kind, structure):
    post, x = _fit(kind, structure, heteroscedastic=True)
    pred = post.predict(x, method="glm", covariance=True)
    dense = _dense_output_covariance(post, x)  # over (μ, s) of every step
    out = post.model(x).detach()
    index = torch.arange(out[0].numel()).reshape(out.shape[1:])
    mu, s = index[..., :3].reshape(-1), index[..., 3:].reshape(-1)
    cov_mu = dense[:, mu[:, None], mu[None, :]]
    var_s = torch.diagonal(dense, dim1=1, dim2=2)[:, s]
    torch.testing.assert_close(pred.covariance, cov_mu)
    noise = torch.exp(out.reshape(len(out), -1)[:, s] + 0.5 * var_s)  # E[e^s] under the linearisation
    torch.testing.assert_close(pred.total_covariance, cov_mu + torch.diag_embed(noise))


@pytest.mark.parametrize("structure", ["diag", "kfac", "full", "lowrank"])
@pytest.mark.parametrize("heteroscedastic", [False, True])
def test_the_diagonals_are_variance_and_total_variance(structure, heteroscedastic):
    """To rounding: the variance comes from the diagonal contractions, the covariance from the cross terms."""
    post, x = _fit("sequence", structure, heteroscedastic)
    for method in ("glm", "mc"):
        plain = post.predict(x, method=method, n_samples=20, seed=3)
        pred = post.predict(x, method=method, n_samples=20, seed=3, covariance=True)
        B = len(x)
        torch.testing.assert_close(pred.variance, plain.variance, rtol=0, atol=0)
        torch.testing.assert_close(pred.total_variance, plain.total_variance, rtol=0, atol=0)
        torch.testing.assert_close(torch.diagonal(pred.covariance, dim1=1, dim2=2), plain.variance.reshape(B, -1),
                                   rtol=1e-12, atol=1e-15)
        torch.testing.assert_close(torch.diagonal(pred.total_covariance, dim1=1, dim2=2),
                                   plain.total_variance.reshape(B, -1), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("heteroscedastic", [False, True])
@pytest.mark.parametrize("chunk_size", [None, 7])
def test_mc_covariance_is_the_sample_covariance_of_the_sampled_means(heteroscedastic, chunk_size):
    post, x = _fit("sequence", "kfac", heteroscedastic)
    pred = post.predict(x, method="mc", n_samples=20, seed=5, chunk_size=chunk_size, covariance=True)
    sampled = post.sample_outputs(x, n_samples=20, seed=5, chunk_size=chunk_size)
    means = sampled.mean.reshape(20, len(x), -1).numpy()  # [T, B, K]
    ref = np.stack([np.cov(means[:, b].T) for b in range(len(x))])  # unbiased, rows the K variables
    torch.testing.assert_close(pred.covariance, torch.from_numpy(ref))
    noise = sampled.noise_variance.reshape(20, len(x), -1).mean(0)
    torch.testing.assert_close(pred.total_covariance, torch.from_numpy(ref) + torch.diag_embed(noise))


def test_sequence_covariance_across_time_steps_is_row_major():
    """Element (t, d) of a ``[T, D]`` output is row ``t·D + d``: the covariance of step 1 and step 3 of output 2
    is the dense ``Cov(f_{1,2}, f_{3,2})``."""
    post, x = _fit("sequence", "full")
    pred = post.predict(x, covariance=True)
    J = jacobians_at_map(post, x).reshape(len(x), 4, 3, -1)  # [B, T, D, P]
    Sigma = dense_posterior_covariance(post)
    expected = torch.einsum("bp,pq,bq->b", J[:, 1, 2], Sigma, J[:, 3, 2])
    torch.testing.assert_close(pred.covariance[:, 1 * 3 + 2, 3 * 3 + 2], expected)
    assert (pred.covariance[:, 1 * 3 + 2, 3 * 3 + 2].abs() > 1e-6).all()  # the steps are correlated


def test_covariance_over_the_chunk_policy_is_refused_unless_chunk_size(monkeypatch):
    import laplace_toolkit.predictive as predictive

    post, x = _fit("mlp", "diag")
    monkeypatch.setattr(predictive, "CHUNK_ELEMENTS", len(x) * 9 - 1)  # B·K² is one over
    for method in ("glm", "mc"):
        with pytest.raises(ValueError, match="B·K² = 63 numbers"):
            post.predict(x, method=method, covariance=True)
        assert post.predict(x, method=method, covariance=True, chunk_size=len(x)).covariance.shape == (len(x), 3, 3)


def test_loader_predictions_pool_the_covariance():
    post, x = _fit("mlp", "kfac")
    loader = [(x[:3], x[:3]), (x[3:], x[3:])]
    for method in ("glm", "mc"):
        whole = post.predict(x, method=method, covariance=True)
        pooled, _ = post.predict_loader(loader, method=method, covariance=True)
        torch.testing.assert_close(pooled.covariance, whole.covariance)
        torch.testing.assert_close(pooled.total_covariance, whole.total_covariance)
        assert post.predict_loader(loader, method=method)[0].covariance is None


class _ExpMean(lt.GaussianLikelihood):
    """A likelihood whose predicted mean ``e^f`` is not linear in the output."""

    def mean(self, output):
        return torch.exp(output)


def test_a_mean_not_linear_in_the_output_is_refused_for_the_glm_covariance():
    model, x, y = _problem("mlp")
    post = lt.fit_laplace(model, [(x, y)], likelihood=_ExpMean(), structure="diag", progress=False)
    with pytest.raises(NotImplementedError, match="_ExpMean.mean is not"):
        post.predict(x, method="glm", covariance=True)
