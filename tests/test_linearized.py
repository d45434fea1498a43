"""GLM predictive, Laplace evidence and region splits against closed forms and dense references."""

import math

import numpy as np
import pytest
import torch
from torch import nn

import laplace_toolkit as lt
from tests.dense import per_sample_jacobians


def linear_problem(d_in=3, d_out=2, n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, d_in, generator=g, dtype=torch.float64)
    y = torch.randn(n, d_out, generator=g, dtype=torch.float64)
    model = nn.Linear(d_in, d_out).double()
    return model, [(x[:32], y[:32]), (x[32:], y[32:])], x


def test_glm_of_a_linear_model_is_the_closed_form_and_the_mc_limit():
    model, loader, x = linear_problem()
    post = lt.fit_laplace(model, loader, structure="diag", fisher="exact", progress=False)
    post.scale, post.prior_precision = 7.0, 2.0
    pred = post.predict(x[:5], method="glm")
    var = post.variance()
    # f_k = Σ_j W_kj x_j + b_k ⇒ Var f_k = Σ_j x_j² Var W_kj + Var b_k (diagonal posterior)
    closed = (x[:5, None, :] ** 2 * var["weight"][None]).sum(-1) + var["bias"][None]
    torch.testing.assert_close(pred.variance, closed)
    torch.testing.assert_close(pred.mean, model(x[:5]).detach())
    torch.testing.assert_close(pred.total_variance, closed + post.noise_variance)
    mc = post.predict(x[:5], n_samples=40000, seed=1, method="mc")
    torch.testing.assert_close(mc.variance, closed, rtol=0.04, atol=0)


def test_glm_of_kfac_single_linear_equals_dense():
    model, loader, x = linear_problem(d_in=4, d_out=3)
    post = lt.fit_laplace(model, loader, structure="kfac", fisher="exact", noise_scale=1.0, progress=False)
    post.scale, post.prior_precision = 5.0, 0.7
    blk = post.blocks[0]
    # dense precision N·(G⊗A) + τI over the row-major flattening of [W, b]
    prec = post.scale * torch.kron(blk.G, blk.A) + post.prior_precision * torch.eye(blk.G.shape[0] * blk.A.shape[0],
                                                                                   dtype=torch.float64)
    cov = torch.linalg.inv(prec)
    J = per_sample_jacobians(model, ["weight", "bias"], x[:6])  # [B, K, P] in the order (W row-major, b)
    o, i = 3, 4
    perm = torch.tensor([r * (i + 1) + c for r in range(o) for c in range(i)] + [r * (i + 1) + i for r in range(o)])
    cov_wb = cov[perm][:, perm]
    dense = torch.einsum("bkp,pq,bkq->bk", J, cov_wb, J)
    torch.testing.assert_close(post.predict(x[:6], method="glm").variance, dense)


def test_glm_sequence_outputs_match_dense_jacobians():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 5), nn.Tanh(), nn.Linear(5, 2)).double()
    g = torch.Generator().manual_seed(2)
    x = torch.randn(6, 4, 3, generator=g, dtype=torch.float64)  # [B, T, D]
    post = lt.fit_laplace(model, [(x, torch.zeros(6, 4, 2, dtype=torch.float64))], structure="diag", progress=False)
    post.prior_precision = 3.0
    names = post.names
    J = per_sample_jacobians(model, names, x)  # [B, T·2, P]
    v = torch.cat([post.variance()[n].reshape(-1) for n in names])
    dense = torch.einsum("bkp,p->bk", J ** 2, v).reshape(6, 4, 2)
    torch.testing.assert_close(post.predict(x, method="glm", chunk_size=4).variance, dense)
    torch.testing.assert_close(post.predict(x, method="glm").variance, dense)


def test_log_evidence_of_bayesian_linear_regression_is_the_closed_form():
    """y = Xw + ε, ε ~ N(0, 1/λ), w ~ N(0, I/τ): log p(y) = log N(y; 0, XXᵀ/τ + I/λ) exactly."""
    g = torch.Generator().manual_seed(0)
    n, d, lam, tau = 50, 3, 4.0, 0.5
    x = torch.randn(n, d, generator=g, dtype=torch.float64)
    y = (x @ torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64) + 0.3 + torch.randn(n, generator=g,
                                                                                  dtype=torch.float64) / 2)[:, None]
    X = torch.cat([x, torch.ones(n, 1, dtype=torch.float64)], 1)  # the bias is a parameter with the same prior
    w_map = torch.linalg.solve(lam * X.T @ X + tau * torch.eye(d + 1, dtype=torch.float64), lam * X.T @ y)
    model = nn.Linear(d, 1).double()
    with torch.no_grad():
        model.weight.copy_(w_map[:d].T)
        model.bias.copy_(w_map[d])
    post = lt.fit_laplace(model, [(x, y)], likelihood=lt.GaussianLikelihood(lam), structure="kfac", fisher="exact",
                          prior_precision=tau, noise_scale=1.0, progress=False)
    cov_y = X @ X.T / tau + torch.eye(n, dtype=torch.float64) / lam
    closed = torch.distributions.MultivariateNormal(torch.zeros(n, dtype=torch.float64), cov_y).log_prob(y[:, 0])
    assert post.log_evidence() == pytest.approx(float(closed), rel=1e-9)
    # the evidence-chosen τ maximises it
    best = lt.tune(post, objective="evidence", prior_range=(1e-3, 1e3))
    for t in (best.prior_precision * 0.8, best.prior_precision * 1.25):
        assert post.log_evidence(prior_precision=t) < -best.value
    assert post.prior_precision == best.prior_precision and best.study is None


def test_glm_tuning_matches_glm_prediction():
    model, loader, x = linear_problem()
    post = lt.fit_laplace(model, loader, progress=False)
    from laplace_toolkit.tuning import ValidationEvaluator

    ev = ValidationEvaluator(post, loader, method="glm")
    value = ev.evaluate(3.0, 0.5, "nll")
    post.scale, post.prior_precision = 3.0, 0.5
    preds = [post.predict(xb, method="glm") for xb, _ in loader]
    y = torch.cat([yb for _, yb in loader])
    mean = torch.cat([p.mean for p in preds])
    var = torch.cat([p.total_variance for p in preds])
    assert value == pytest.approx(float(lt.metrics.gaussian_nll(mean, var, y)), rel=1e-9)


def test_region_split_groups_never_straddle():
    labels = np.repeat(np.array(["00", "01", "02", "05", "08", "09"]), [30, 10, 25, 15, 20, 5])
    for seed in range(5):
        train, val = lt.region_split(labels, 0.25, seed=seed)
        assert set(labels[train.numpy()]).isdisjoint(labels[val.numpy()])
        assert len(train) + len(val) == len(labels) and len(val) >= 0.25 * len(labels)
    scores = torch.linspace(0, 8, 101)
    train, val = lt.region_split(scores, 0.2)
    assert scores[val].min() > scores[train].max() and len(val) == 20
    train, val = lt.region_split(scores, 0.2, side="both")
    assert set(val.tolist()) == set(range(10)) | set(range(91, 101))
    with pytest.raises(ValueError, match="val_fraction"):
        lt.region_split(scores, 1.5)
    with pytest.raises(ValueError, match="1 of 101 are NaN or inf"):
        lt.region_split(torch.cat([scores[:50], torch.tensor([float("nan")]), scores[51:]]), 0.2)


def test_predict_rejects_unknown_method():
    model, loader, x = linear_problem()
    post = lt.fit_laplace(model, loader, progress=False)
    with pytest.raises(ValueError, match="method must be"):
        post.predict(x, method="laplace")
    assert math.isfinite(post.log_evidence())


def _dense_glm_variance(post, x):
    """Independent path: dense per-sample Jacobians (plain autograd) contracted by each block's own
    ``jacobian_variance`` (rows of J Σ Jᵀ from full Jacobian rows)."""
    J = per_sample_jacobians(post.model, post.names, x)  # [B, K, P]
    B, K, _ = J.shape
    rows = J.reshape(B * K, -1)
    shapes = [post.map_params[n].shape for n in post.names]
    jac = dict(zip(post.names, [r.reshape(B * K, *s) for r, s in
                                zip(rows.split([s.numel() for s in shapes], dim=1), shapes)]))
    Nc = post.curvature_scale()
    var = sum(b.jacobian_variance({n: jac[n] for n in b.names}, Nc, post.prior_precision) for b in post.blocks)
    return var.reshape(B, K)


@pytest.mark.parametrize("structure", ["diag", "kfac", "full", "lowrank"])
@pytest.mark.parametrize("kind", ["mlp", "conv", "lstm_mha", "gru", "dict", "custom"])
def test_fast_glm_variance_equals_dense_jacobians(kind, structure):
    from tests.models import ConvBN, Custom, DictTupleModel, GRUHead, RecurrentAttention, mlp

    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    if kind == "mlp":
        model, x, y = mlp(), r(5, 3), r(5, 2)
    elif kind == "conv":
        model, x, y = ConvBN().double(), r(5, 2, 8, 8), r(5, 2)
    elif kind == "lstm_mha":
        model, x, y = RecurrentAttention().double(), r(5, 4, 3), r(5, 4, 2)
    elif kind == "gru":
        model, x, y = GRUHead().double(), r(5, 4, 3), r(5, 2)
    elif kind == "dict":
        model = DictTupleModel().double()
        x = (r(5, 4), torch.randint(0, 5, (5, 3), generator=g))
        y = r(5, 2)
    else:
        model, x, y = Custom().double(), r(5, 3), r(5, 2)
    post = lt.fit_laplace(model, [(x, y)], structure=structure, fisher="exact", progress=False)
    post.prior_precision, post.noise_scale = 0.7, 0.4
    got = post.predict(x, method="glm", chunk_size=3).variance
    flat_x = x if not isinstance(x, tuple) else x
    dense = _dense_glm_variance(post, flat_x).reshape(got.shape)
    torch.testing.assert_close(got, dense)
