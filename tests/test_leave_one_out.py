"""The leave-one-out likelihood of the training data (:mod:`laplace_toolkit.leave_one_out`) against a brute-force
refit: for each sample, the linearised network's Gaussian posterior from the other samples (dense float64), and
its predictive density of the sample left out."""

import re

import pytest
import torch
from torch import nn

import laplace_toolkit as lt
from laplace_toolkit.leave_one_out import leave_one_out, leave_one_out_unavailable
from tests.dense import dense_prior, per_sample_jacobians

PRECISION = torch.tensor([1.0, 4.0], dtype=torch.float64)


def _problem(n=12, seed=0, outputs=2, hidden=8):
    """A 3-8-8-2 tanh MLP (122 parameters; ``outputs`` and ``hidden`` change its sizes) on 12 samples in batches
    of 5, 5, 2: fewer rows than parameters."""
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    model = nn.Sequential(nn.Linear(3, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                          nn.Linear(hidden, outputs)).double()
    x = torch.randn(n, 3, generator=g, dtype=torch.float64)
    y = torch.randn(n, outputs, generator=g, dtype=torch.float64)
    return model, [(x[:5], y[:5]), (x[5:10], y[5:10]), (x[10:], y[10:])], x, y


def _fit(model, loader, precision=PRECISION, **kw):
    return lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(precision), structure="lowrank",
                          fisher="exact", progress=False, **kw)


def brute_force(post, x, y, tau, s2, N, precision=PRECISION, folds=None):
    """``Σ_i log N(y_i; J_i m_−i + f_i − J_i θ*, J_i A_−i⁻¹ J_iᵀ + σ²Λ⁻¹)``, ``A_−i = diag(τ_p) + (N/n)/σ²
    Σ_{j≠i} J_jᵀ Λ J_j`` and ``m_−i = A_−i⁻¹ (N/n)/σ² Σ_{j≠i} J_jᵀ Λ (y_j − f_j + J_j θ*)``."""
    post.prior_precision = tau
    prior = dense_prior(post)
    n = x.shape[0]
    J = per_sample_jacobians(post.model, post.names, x)  # [n, 2, P]
    with torch.no_grad():
        f = post.model(x)
    theta = torch.cat([post.map_params[k].reshape(-1) for k in post.names])
    linear_targets = y - f + torch.einsum("nkp,p->nk", J, theta)
    w = (N / n) / s2
    total = 0.0
    fold_of = {int(j): list(map(int, f)) for f in folds for j in f} if folds is not None else {}
    for i in range(n):
        others = [j for j in range(n) if j not in fold_of.get(i, [i])]  # with folds, without i's whole fold
        A = torch.diag(prior) + w * torch.einsum("nkp,k,nkq->pq", J[others], precision, J[others])
        m = torch.linalg.solve(A, w * torch.einsum("nkp,k,nk->p", J[others], precision, linear_targets[others]))
        mean = J[i] @ m + f[i] - J[i] @ theta
        cov = J[i] @ torch.linalg.solve(A, J[i].T) + torch.diag(s2 / precision)
        total += float(torch.distributions.MultivariateNormal(mean, cov).log_prob(y[i]))
    return total


@pytest.mark.parametrize("tau, s2, N", [(1.0, 0.5, 12.0), (0.1, 2.0, 12.0), (3.0, 0.2, 30.0), (20.0, 0.05, 4.0)])
def test_matches_a_refit_without_each_sample(tau, s2, N):
    model, loader, x, y = _problem()
    post = _fit(model, loader)
    assert post.blocks[0].U.shape[0] < post.num_params
    torch.testing.assert_close(leave_one_out(post).log_likelihood(tau, s2, N), brute_force(post, x, y, tau, s2, N),
                               rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("n, hidden", [(12, 8), (24, 2)])
def test_one_output_at_many_pairs_at_once_matches_a_refit_without_each_sample(n, hidden):
    # one row per sample: the J pairs share two matrix products (LeaveOneOut.log_likelihoods); with 24 samples
    # and 17 parameters the rows' span leaves a null space
    model, loader, x, y = _problem(n=n, outputs=1, hidden=hidden)
    one = torch.tensor([1.0], dtype=torch.float64)
    post = _fit(model, loader, precision=one)
    assert (leave_one_out(post).V.shape[2] < n) == (n == 24)
    pairs = [(1.0, 0.5), (0.1, 2.0), (20.0, 0.05)]
    for N in (float(n), 30.0):
        values = leave_one_out(post).log_likelihoods([t for t, _ in pairs], [v for _, v in pairs], N)
        expected = [brute_force(post, x, y, t, v, N, precision=one) for t, v in pairs]
        torch.testing.assert_close(values, torch.tensor(expected, dtype=torch.float64), rtol=1e-9, atol=1e-9)


def test_matches_a_refit_with_a_prior_per_layer():
    model, loader, x, y = _problem(seed=1)
    post = _fit(model, loader)
    post.layer_prior_precision = {"0": 0.3, "2": 2.0, "4": 7.0}
    tau = post.prior_precision
    loo = leave_one_out(post)
    torch.testing.assert_close(loo.log_likelihood(tau, 0.3), brute_force(post, x, y, tau, 0.3, 12.0),
                               rtol=1e-9, atol=1e-9)


def test_tune_loo_finds_the_maximum_of_a_dense_grid(monkeypatch):
    monkeypatch.setattr(lt.loo_tuning, "LOO_PRIOR_STEP", 0.0)  # the maximum itself (the step: its own test below)
    model, loader, x, y = _problem(seed=3)
    post = _fit(model, loader)
    loo = leave_one_out(post)
    result = lt.tune(post, objective="loo", progress=False)
    assert result.objective == "loo"
    assert (post.prior_precision, post.noise_scale) == (result.prior_precision, result.noise_scale)
    torch.testing.assert_close(-result.value, loo.log_likelihood(post.prior_precision, post.noise_scale))
    grid = [loo.log_likelihood(10 ** a, 10 ** b) for a in torch.linspace(-4, 4, 33).tolist()
            for b in torch.linspace(-3, 1, 17).tolist()]
    assert -result.value >= max(grid) - 1e-6


def test_tune_loo_nll_finds_the_maximum_of_a_dense_grid():
    """``objective="loo+nll"``: the leave-one-out likelihood of the training data plus the validation rows' log
    likelihood (each checked against its own dense oracle), at least the best point of a dense grid."""
    from laplace_toolkit.tuning import ValidationEvaluator

    model, loader, x, y = _problem(seed=4)
    g = torch.Generator().manual_seed(9)
    val = [(torch.randn(10, 3, generator=g, dtype=torch.float64), torch.randn(10, 2, generator=g, dtype=torch.float64))]
    post = _fit(model, loader)
    loo, ev = leave_one_out(post), ValidationEvaluator(post, val)
    score = lambda t, s: loo.log_likelihood(t, s) + ev.log_likelihood(post.scale, t, s)  # noqa: E731
    result = lt.tune(post, val, objective="loo+nll", progress=False)
    assert result.objective == "loo+nll"
    torch.testing.assert_close(-result.value, score(post.prior_precision, post.noise_scale))
    grid = [score(10 ** a, 10 ** b) for a in torch.linspace(-4, 4, 33).tolist()
            for b in torch.linspace(-3, 1, 17).tolist()]
    assert -result.value >= max(grid) - 1e-6


def test_the_residuals_survive_save_and_load(tmp_path):
    model, loader, x, y = _problem()
    post = _fit(model, loader)
    post.save(tmp_path / "p.pt")
    again = lt.load_posterior(tmp_path / "p.pt", model)
    torch.testing.assert_close(leave_one_out(again).log_likelihood(1.0, 0.5),
                               leave_one_out(post).log_likelihood(1.0, 0.5))


@pytest.mark.parametrize("kw, reason", [({"structure": "full"}, "structure='lowrank' (the posterior's is 'full')"),
                                        ({"fisher": "mc"}, "fisher='exact' (the posterior's is 'mc')")])
def test_refused_where_the_rows_are_not_the_jacobian(kw, reason):
    model, loader, _, _ = _problem()
    post = lt.fit_laplace(model, loader, **{"structure": "lowrank", "fisher": "exact", "progress": False, **kw})
    assert reason in str(leave_one_out_unavailable(post))
    with pytest.raises(ValueError, match=re.escape(reason)):
        lt.tune(post, objective="loo", progress=False)


def test_refuses_a_validation_loader():
    model, loader, _, _ = _problem()
    with pytest.raises(ValueError, match="takes no val_loader"):
        lt.tune(_fit(model, loader), loader, objective="loo", progress=False)


@pytest.mark.parametrize("outputs, n, hidden, folds", [(2, 12, 8, 3), (1, 12, 8, 4), (1, 24, 2, 5)])
def test_clusters_left_out_match_a_refit_without_each_fold(outputs, n, hidden, folds):
    # the folds of leave_one_out(post, folds) against a dense refit without each whole fold; (1, 24, 2): a null
    # space outside the rows' span
    model, loader, x, y = _problem(n=n, outputs=outputs, hidden=hidden)
    precision = PRECISION if outputs == 2 else torch.tensor([1.0], dtype=torch.float64)
    post = _fit(model, loader, precision=precision)
    loo = leave_one_out(post, folds)
    assert loo.folds is not None and len(loo.folds) == folds
    assert sorted(torch.cat(loo.folds).tolist()) == list(range(n))
    assert (loo.fold_null is not None) == (n == 24)
    for tau, s2, N in [(1.0, 0.5, float(n)), (0.1, 2.0, float(n)), (20.0, 0.05, 30.0)]:
        torch.testing.assert_close(loo.log_likelihood(tau, s2, N),
                                   brute_force(post, x, y, tau, s2, N, precision, folds=loo.folds),
                                   rtol=1e-9, atol=1e-9)
    assert leave_one_out(post, folds) is loo and leave_one_out(post) is not loo  # cached per number of folds


def test_as_many_folds_as_samples_is_the_leave_one_out_likelihood():
    model, loader, x, y = _problem(outputs=1)
    post = _fit(model, loader, precision=torch.tensor([1.0], dtype=torch.float64))
    torch.testing.assert_close(leave_one_out(post, 12).log_likelihood(0.7, 0.4),
                               leave_one_out(post).log_likelihood(0.7, 0.4), rtol=1e-9, atol=1e-9)


def test_tune_cluster_loo_finds_the_maximum_of_a_dense_grid(monkeypatch):
    monkeypatch.setattr(lt.loo_tuning, "LOO_PRIOR_STEP", 0.0)
    model, loader, x, y = _problem(seed=3)
    post = _fit(model, loader)
    result = lt.tune(post, objective="cluster_loo", progress=False)
    assert result.objective == "cluster_loo"
    loo = leave_one_out(post, min(lt.loo_tuning.CLUSTER_FOLDS, post.num_train))
    torch.testing.assert_close(-result.value, loo.log_likelihood(post.prior_precision, post.noise_scale))
    grid = [loo.log_likelihood(10 ** a, 10 ** b) for a in torch.linspace(-4, 4, 33).tolist()
            for b in torch.linspace(-3, 1, 17).tolist()]
    assert -result.value >= max(grid) - 1e-6


def test_tune_reads_the_number_of_clusters_when_it_runs(monkeypatch):
    """``lt.loo_tuning.CLUSTER_FOLDS = 3``: the result is the 3-fold likelihood's maximum over a dense grid within
    the box (σ² ≥ the training residual σ²), and under that likelihood better than the 5-fold maximum."""
    monkeypatch.setattr(lt.loo_tuning, "LOO_PRIOR_STEP", 0.0)
    model, loader, x, y = _problem(seed=0)
    five = lt.tune(_fit(model, loader), objective="cluster_loo", progress=False)
    monkeypatch.setattr(lt.loo_tuning, "CLUSTER_FOLDS", 3)
    post = _fit(model, loader)
    result = lt.tune(post, objective="cluster_loo", progress=False)
    loo = leave_one_out(post, 3)
    torch.testing.assert_close(-result.value, loo.log_likelihood(post.prior_precision, post.noise_scale))
    floor = post.residual_noise_scale()
    grid = [loo.log_likelihood(10 ** a, floor * 10 ** b) for a in torch.linspace(-4, 10, 57).tolist()
            for b in torch.linspace(0, 1, 11).tolist()]
    assert -result.value >= max(grid) - 1e-6
    assert -result.value > loo.log_likelihood(five.prior_precision, five.noise_scale) + 1e-3


def _layer_weights(model) -> tuple[dict[str, int], dict[str, float]]:
    """``({module: P_l}, {module: ‖θ_l‖²})`` straight from the model's named parameters."""
    sizes: dict[str, int] = {}
    norms: dict[str, float] = {}
    for name, p in model.named_parameters():
        layer = name.rpartition(".")[0]
        sizes[layer] = sizes.get(layer, 0) + p.numel()
        norms[layer] = norms.get(layer, 0.0) + float(p.detach().pow(2).sum())
    return sizes, norms


@pytest.mark.parametrize("objective,seed,n,moves", [("loo", 0, 12, True), ("cluster_loo", 0, 12, True),
                                                   ("cluster_loo", 3, 24, True), ("cluster_loo", 6, 24, False)])
def test_the_maximum_s_prior_is_raised_per_layer_toward_the_supported_one(monkeypatch, objective, seed, n, moves):
    """With σ² tuned, ``tune(post)`` sets each layer's ``τ_l = τ̂ (max(τ_max, τ_max,l) / τ̂)^step`` where that exceeds
    the likelihood's τ̂, with ``τ_max = P / ‖θ*‖²`` and ``τ_max,l = P_l / ‖θ*_l‖²`` (brute force from the MAP's
    weights); σ² kept (the ratio below which it is re-chosen set to 0), and the value the dense refit's
    leave-one-out likelihood at the final per-layer prior. On
    seed 3 one layer moves and the others keep τ̂ (never lowered); a τ̂ above every layer's (seed 6) stays, one τ."""
    model, loader, x, y = _problem(seed=seed, n=n)
    monkeypatch.setattr(lt.interpolation, "INTERPOLATION_RATIO", 0.0)  # σ² kept at every ratio: the τ step alone
    monkeypatch.setattr(lt.loo_tuning, "LOO_PRIOR_STEP", 0.0)
    at_maximum = lt.tune(_fit(model, loader), objective=objective, progress=False)
    assert at_maximum.layer_prior_precision is None
    sizes, norms = _layer_weights(model)
    t_max = sum(sizes.values()) / sum(norms.values())
    tau = at_maximum.prior_precision
    assert (max(t_max, *(sizes[k] / norms[k] for k in sizes)) > tau) == moves
    for step in (0.5, 0.25):
        monkeypatch.setattr(lt.loo_tuning, "LOO_PRIOR_STEP", step)
        post = _fit(model, loader)
        result = lt.tune(post, objective=objective, progress=False)
        expected = {k: max(tau, tau * (max(t_max, sizes[k] / norms[k]) / tau) ** step) for k in sizes}
        assert (result.noise_scale, result.objective) == (at_maximum.noise_scale, objective)
        if not moves:
            assert result.layer_prior_precision is None and result.prior_precision == tau
            continue
        assert len(set(expected.values())) > 1  # the layers come apart: the oracle below checks each
        assert result.layer_prior_precision == pytest.approx(expected, rel=1e-9)
        assert post.layer_prior_precision == pytest.approx(expected, rel=1e-9)
        levels = torch.tensor(list(expected.values()), dtype=torch.float64)
        assert result.prior_precision == pytest.approx(float(levels.log().mean().exp()), rel=1e-9)
        folds = None if objective == "loo" else min(lt.loo_tuning.CLUSTER_FOLDS, post.num_train)
        groups = leave_one_out(post, folds).folds
        dense = brute_force(post, x, y, post.prior_precision, result.noise_scale, float(n), folds=groups)
        torch.testing.assert_close(-result.value, dense, rtol=1e-8, atol=1e-8)
    post = _fit(model, loader)
    assert lt.tuning.toward_supported_prior(post, t_max / 4, step=0.5) == pytest.approx(t_max / 2, rel=1e-9)
    assert lt.tuning.toward_supported_prior(post, 2 * t_max) == 2 * t_max
    # a layer whose own weights support a prior below the network's still moves as far as the network's
    low = min(sizes, key=lambda k: sizes[k] / norms[k])
    assert sizes[low] / norms[low] < t_max
    raised = lt.tuning.toward_supported_layer_priors(post, t_max / 4, step=0.5)
    assert raised[low] == pytest.approx(t_max / 2, rel=1e-9)
    assert all(v >= t_max / 2 * (1 - 1e-12) for v in raised.values())


def test_a_prior_per_layer_learned_by_the_evidence_keeps_its_ratios_under_the_step(monkeypatch):
    """``tune(post, prior="layer")`` then the leave-one-out likelihood: the evidence's ratios between the layers
    are kept and only their level is raised, by ``toward_supported_prior`` with the ratios' weighted τ_max."""
    model, loader, x, y = _problem(seed=0)
    monkeypatch.setattr(lt.loo_tuning, "LOO_PRIOR_STEP", 0.0)
    at_maximum = lt.tune(_fit(model, loader), objective="loo", prior="layer", progress=False)
    monkeypatch.setattr(lt.loo_tuning, "LOO_PRIOR_STEP", 0.5)
    post = _fit(model, loader)
    result = lt.tune(post, objective="loo", prior="layer", progress=False)
    ratios = {k: v / at_maximum.prior_precision for k, v in at_maximum.layer_prior_precision.items()}
    sizes, norms = _layer_weights(model)
    t_max = sum(sizes.values()) / sum(ratios[k] * norms[k] for k in sizes)
    level = at_maximum.prior_precision
    expected = level * (t_max / level) ** 0.5 if t_max > level else level
    assert result.prior_precision == pytest.approx(expected, rel=1e-9)
    assert {k: v / result.prior_precision for k, v in result.layer_prior_precision.items()} == \
        pytest.approx(ratios, rel=1e-9)


@pytest.mark.parametrize("objective,seed,n", [("loo", 0, 12), ("loo", 3, 12), ("cluster_loo", 4, 24)])
def test_noise_is_rechosen_at_the_raised_prior_where_the_map_does_not_interpolate(monkeypatch, objective, seed, n):
    """Below :data:`INTERPOLATION_RATIO` ``tune(post)`` re-chooses σ² at the raised τ_l: the leave-one-out
    likelihood's maximum over σ² alone. Against the dense refit: its value is the refit's at the result, no point of
    a fine log grid over the noise box scores more than half a grid step's worth better, and it is at least the
    likelihood at the kept σ̂² (what the ratio at 0 gives, compared on the same posterior); the ratio is computed
    before tuning. (The clusters' case: τ̂ at the box's top, above every supported prior, so τ stays and the grid
    still finds a better σ² than the two-dimensional search, at or above the residual floor.)"""
    model, loader, x, y = _problem(seed=seed, n=n)
    ratio = lt.interpolation_ratio(_fit(model, loader))
    monkeypatch.setattr(lt.interpolation, "INTERPOLATION_RATIO", 0.0)
    kept = lt.tune(_fit(model, loader), objective=objective, progress=False)
    monkeypatch.setattr(lt.interpolation, "INTERPOLATION_RATIO", ratio * 1.01)  # just above this posterior's ratio
    post = _fit(model, loader)
    result = lt.tune(post, objective=objective, progress=False)
    assert result.prior_precision == pytest.approx(kept.prior_precision, rel=1e-12)  # the same τ_l, or one τ
    assert (result.layer_prior_precision is None) == (kept.layer_prior_precision is None)
    if kept.layer_prior_precision is not None:
        assert result.layer_prior_precision == pytest.approx(kept.layer_prior_precision, rel=1e-12)
    assert result.noise_scale != kept.noise_scale
    folds = None if objective == "loo" else leave_one_out(post, min(lt.loo_tuning.CLUSTER_FOLDS, post.num_train)).folds
    tau = post.prior_precision
    dense = brute_force(post, x, y, tau, result.noise_scale, float(n), folds=folds)
    torch.testing.assert_close(-result.value, dense, rtol=1e-8, atol=1e-8)
    assert dense > brute_force(post, x, y, tau, kept.noise_scale, float(n), folds=folds)
    if folds is not None:  # with clusters left out, σ² stays at or above the MAP's training residual σ²
        assert result.noise_scale >= post.residual_noise_scale()
    low = result.noise_scale / 10 ** 0.5
    fine = [brute_force(post, x, y, tau, low * 10 ** (a / 100), float(n), folds=folds) for a in range(101)]
    assert dense >= max(fine) - 1e-3 * abs(max(fine))
    monkeypatch.setattr(lt.interpolation, "INTERPOLATION_RATIO", ratio * 0.99)  # just below: σ² kept
    assert lt.tune(_fit(model, loader), objective=objective, progress=False).noise_scale == kept.noise_scale


@pytest.mark.parametrize("name", ["LOO_PRIOR_STEP", "LOO_NOISE_GRID_DECADES", "CLUSTER_FOLDS"])
def test_the_leave_one_out_settings_are_read_from_their_own_module(name):
    """``lt.tuning.LOO_PRIOR_STEP`` (where setting it would change nothing) fails and names ``lt.loo_tuning``."""
    assert isinstance(getattr(lt.loo_tuning, name), (int, float))
    with pytest.raises(AttributeError, match=f"laplace_toolkit.loo_tuning.{name}"):
        getattr(lt.tuning, name)
    with pytest.raises(AttributeError, match="no attribute 'NOT_A_SETTING'"):
        lt.tuning.NOT_A_SETTING
