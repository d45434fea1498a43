"""The leave-one-out likelihood of a model that predicts its own noise (``HeteroscedasticGaussianLikelihood``)
against a brute-force refit: for each sample, the dense float64 posterior of the linearised network from the other
samples, with each output element's likelihood replaced by its Laplace (Gaussian) approximation at θ*, and the
linearised predictive of the sample left out."""

import math

import pytest
import torch
from torch import nn

import laplace_toolkit as lt
from laplace_toolkit.leave_one_out import leave_one_out, leave_one_out_unavailable
from tests.dense import dense_prior, per_sample_jacobians


class Sequence(nn.Module):
    """A per-step MLP on ``[B, T, 3]`` inputs: outputs ``[B, T, 2]`` (a mean and a log-variance per step)."""

    def __init__(self, hidden: int = 6):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(3, hidden), nn.Tanh(), nn.Linear(hidden, 2))

    def forward(self, x):
        return self.net(x)


def _problem(n=12, seed=0, means=2, hidden=8, sequence=False):
    """A tanh MLP with ``means`` means and as many log-variances (3-8-8-4: 140 parameters) on ``n`` samples in
    batches of 5, 5, rest: fewer rows than parameters; with ``sequence``, :class:`Sequence` over 3 steps."""
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    if sequence:
        model = Sequence().double()
        x = torch.randn(n, 3, 3, generator=g, dtype=torch.float64)
        y = torch.randn(n, 3, 1, generator=g, dtype=torch.float64)
    else:
        model = nn.Sequential(nn.Linear(3, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                              nn.Linear(hidden, 2 * means)).double()
        x = torch.randn(n, 3, generator=g, dtype=torch.float64)
        y = torch.randn(n, means, generator=g, dtype=torch.float64)
    return model, [(x[:5], y[:5]), (x[5:10], y[5:10]), (x[10:], y[10:])], x, y


def _fit(model, loader, **kw):
    return lt.fit_laplace(model, loader, likelihood=lt.HeteroscedasticGaussianLikelihood(), structure="lowrank",
                          fisher="exact", progress=False, **kw)


def brute_force(post, x, y, tau, N, folds=None):
    """``Σ_i Σ_d log N(y_id; m_μ, v_μ + exp(m_s + ½ v_s))`` with ``(m, v)`` the mean and variance of
    ``J_i θ + f_i − J_i θ*`` under ``N(A_−i⁻¹ b_−i, A_−i⁻¹)``: ``A_−i = diag(τ_p) + (N/n) Σ_{j≠i} J_jᵀ Λ_j J_j``,
    ``b_−i = (N/n) Σ_{j≠i} J_jᵀ Λ_j (t_j − f_j + J_j θ*)``, per output element ``Λ = e^{−s}`` and target ``t = y``
    for a mean, ``Λ = ½`` and ``t = s + (y − μ)² e^{−s} − 1`` for a log-variance (the Newton step of its NLL)."""
    post.prior_precision = tau
    prior = dense_prior(post)
    n = x.shape[0]
    J = per_sample_jacobians(post.model, post.names, x)  # [n, K, P], K the flattened output elements
    with torch.no_grad():
        out = post.model(x)
    mu, s = out[..., : out.shape[-1] // 2], out[..., out.shape[-1] // 2:]
    lam = torch.cat([torch.exp(-s), torch.full_like(s, 0.5)], -1).reshape(n, -1)
    t = torch.cat([y, s + (y - mu) ** 2 * torch.exp(-s) - 1], -1).reshape(n, -1)
    f = out.reshape(n, -1)
    theta = torch.cat([post.map_params[k].reshape(-1) for k in post.names])
    linear_targets = t - f + torch.einsum("nkp,p->nk", J, theta)
    w = N / n
    total = 0.0
    fold_of = {int(j): list(map(int, f)) for f in folds for j in f} if folds is not None else {}
    for i in range(n):
        others = [j for j in range(n) if j not in fold_of.get(i, [i])]  # with folds, without i's whole fold
        A = torch.diag(prior) + w * torch.einsum("nkp,nk,nkq->pq", J[others], lam[others], J[others])
        m = torch.linalg.solve(A, w * torch.einsum("nkp,nk,nk->p", J[others], lam[others], linear_targets[others]))
        mean = (J[i] @ m + f[i] - J[i] @ theta).reshape(out.shape[1:])
        var = torch.diagonal(J[i] @ torch.linalg.solve(A, J[i].T)).reshape(out.shape[1:])
        D = out.shape[-1] // 2
        total_var = var[..., :D] + torch.exp(mean[..., D:] + 0.5 * var[..., D:])
        log_p = -0.5 * (math.log(2 * math.pi) + total_var.log() + (y[i] - mean[..., :D]) ** 2 / total_var)
        total += float(log_p.sum())
    return total


@pytest.mark.parametrize("tau, N", [(1.0, 12.0), (0.1, 12.0), (3.0, 30.0), (20.0, 4.0)])
def test_matches_a_refit_without_each_sample(tau, N):
    model, loader, x, y = _problem()
    post = _fit(model, loader)
    assert leave_one_out_unavailable(post) is None
    assert post.blocks[0].U.shape[0] < post.num_params
    torch.testing.assert_close(leave_one_out(post).log_likelihood(tau, 1.0, N), brute_force(post, x, y, tau, N),
                               rtol=1e-9, atol=1e-9)


def test_one_mean_with_a_null_space_matches_a_refit():
    # 24 samples × 2 rows against 17 parameters: the rows' span leaves a null space
    model, loader, x, y = _problem(n=24, means=1, hidden=2, seed=2)
    post = _fit(model, loader)
    assert leave_one_out(post).V.shape[2] < 48
    values = leave_one_out(post).log_likelihoods([0.3, 5.0], [1.0, 1.0])
    expected = [brute_force(post, x, y, t, 24.0) for t in (0.3, 5.0)]
    torch.testing.assert_close(values, torch.tensor(expected, dtype=torch.float64), rtol=1e-9, atol=1e-9)


def test_sequence_outputs_match_a_refit():
    # [B, 3, 2] outputs: each step's mean and log-variance, the rows of a sample over its 6 output elements
    model, loader, x, y = _problem(sequence=True, seed=5)
    post = _fit(model, loader)
    assert post.blocks[0].linearisation.sample_shape == (3, 2)
    torch.testing.assert_close(leave_one_out(post).log_likelihood(2.0, 1.0), brute_force(post, x, y, 2.0, 12.0),
                               rtol=1e-9, atol=1e-9)


def test_matches_a_refit_with_a_prior_per_layer():
    model, loader, x, y = _problem(seed=1)
    post = _fit(model, loader)
    post.layer_prior_precision = {"0": 0.3, "2": 2.0, "4": 7.0}
    tau = post.prior_precision
    torch.testing.assert_close(leave_one_out(post).log_likelihood(tau, 1.0), brute_force(post, x, y, tau, 12.0),
                               rtol=1e-9, atol=1e-9)


def test_tune_takes_it_and_finds_the_maximum_of_a_dense_grid():
    model, loader, x, y = _problem(seed=3)
    post = _fit(model, loader)
    loo = leave_one_out(post)
    result = lt.tune(post, progress=False)
    assert result.objective == "loo"
    assert post.noise_scale == 1.0  # the model's noise: no σ² to learn
    torch.testing.assert_close(-result.value, loo.log_likelihood(post.prior_precision, 1.0))
    grid = [loo.log_likelihood(10 ** a, 1.0) for a in torch.linspace(-4, 6, 81).tolist()]
    assert -result.value >= max(grid) - 1e-6


def test_the_linearisation_point_survives_save_and_load(tmp_path):
    model, loader, _, y = _problem()
    _fit(model, loader).save(tmp_path / "p.pt")
    again = lt.load_posterior(tmp_path / "p.pt", model)
    point = again.blocks[0].linearisation
    with torch.no_grad():
        out = model(torch.cat([x for x, _ in loader]))
    torch.testing.assert_close(point.outputs, out.reshape(-1))  # sample-major, as the rows
    torch.testing.assert_close(point.weights, torch.cat([torch.exp(-out[:, 2:] / 2), torch.full_like(out[:, 2:],
                                                          0.5 ** 0.5)], 1).reshape(-1))
    torch.testing.assert_close(point.targets, y)
    torch.testing.assert_close(leave_one_out(again).log_likelihood(2.0, 1.0),
                               leave_one_out(_fit(model, loader)).log_likelihood(2.0, 1.0))


class WithoutWorkingResiduals(lt.HeteroscedasticGaussianLikelihood):
    """The heteroscedastic likelihood without the optional ``working_residuals`` (reading it raises
    ``AttributeError``, as for a class that never defined it)."""

    name = "heteroscedastic-without-working-residuals"

    @property
    def working_residuals(self):  # type: ignore[override]
        raise AttributeError("working_residuals")


@pytest.mark.parametrize("likelihood, fisher, reason", [
    (WithoutWorkingResiduals(), "exact", "defines working_residuals"),
    (lt.HeteroscedasticGaussianLikelihood(), "mc", "fisher='exact'")])
def test_refused_without_what_it_needs(likelihood, fisher, reason):
    model, loader, _, _ = _problem()
    post = lt.fit_laplace(model, loader, likelihood=likelihood, structure="lowrank", fisher=fisher, progress=False)
    assert reason in str(leave_one_out_unavailable(post))
    assert lt.tune(post, progress=False).objective == "evidence"


@pytest.mark.parametrize("sequence", [False, True])
def test_clusters_left_out_match_a_refit_without_each_fold(sequence):
    model, loader, x, y = _problem(sequence=sequence)
    post = _fit(model, loader)
    loo = leave_one_out(post, 4)
    assert loo.folds is not None and len(loo.folds) == 4
    for tau, N in [(1.0, 12.0), (5.0, 30.0)]:
        torch.testing.assert_close(loo.log_likelihood(tau, 1.0, N), brute_force(post, x, y, tau, N, folds=loo.folds),
                                   rtol=1e-9, atol=1e-9)
