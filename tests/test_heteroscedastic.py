"""``HeteroscedasticGaussianLikelihood``: the Fisher against a brute-force float64 one, a closed-form linear case,
the evidence, the predictives, persistence."""

import math

import pytest
import torch
from torch import nn

import laplace_toolkit as lt
from laplace_toolkit.batches import call
from tests.dense import flat, per_sample_jacobians

HET = lt.HeteroscedasticGaussianLikelihood()


def _problem(seed=0, n=12):
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    model = nn.Sequential(nn.Linear(3, 5), nn.Tanh(), nn.Linear(5, 4)).double()  # D = 2 means, 2 log-variances
    x = torch.randn(n, 3, generator=g, dtype=torch.float64)
    y = torch.randn(n, 2, generator=g, dtype=torch.float64)
    return model, [(x[:6], y[:6]), (x[6:], y[6:])], x, y


def _dense_exact_fisher(model, names, x):
    """``mean_n J_nᵀ diag(e^{−s_n}, ½) J_n`` with plain-autograd Jacobians."""
    J = per_sample_jacobians(model, names, x)  # [B, 4, P]
    with torch.no_grad():
        s = model(x)[:, 2:]
    lam = torch.cat([torch.exp(-s), torch.full_like(s, 0.5)], 1)  # [B, 4]
    return torch.einsum("bkp,bk,bkq->pq", J, lam, J) / len(x)


@pytest.mark.parametrize("structure", ["full", "diag", "lowrank"])
def test_exact_fisher_equals_the_dense_brute_force(structure):
    model, loader, x, _ = _problem()
    post = lt.fit_laplace(model, loader, likelihood=HET, structure=structure, fisher="exact", progress=False)
    F = _dense_exact_fisher(model, post.names, x)
    if structure == "full":
        torch.testing.assert_close(post.blocks[0].F, F)
    else:
        torch.testing.assert_close(flat(post.fisher_diagonal(), post.names), torch.diagonal(F))


def test_mc_fisher_converges_to_the_exact_one_and_empirical_is_its_formula():
    model, loader, x, y = _problem()
    exact = lt.fit_laplace(model, loader, likelihood=HET, structure="full", fisher="exact", progress=False)
    mc = lt.fit_laplace(model, loader, likelihood=HET, structure="full", fisher="mc", mc_samples=6000, seed=1,
                        progress=False)
    F = exact.blocks[0].F
    torch.testing.assert_close(mc.blocks[0].F, F, atol=0.04 * F.abs().max().item(), rtol=0)
    emp = lt.fit_laplace(model, loader, likelihood=HET, structure="full", fisher="empirical", progress=False)
    J = per_sample_jacobians(model, emp.names, x)
    with torch.no_grad():
        out = model(x)
    mu, s = out[:, :2], out[:, 2:]
    r = mu - y
    v = torch.cat([r * torch.exp(-s), 0.5 * (1 - r ** 2 * torch.exp(-s))], 1)  # ∂NLL/∂(μ, s)
    g = torch.einsum("bkp,bk->bp", J, v)
    torch.testing.assert_close(emp.blocks[0].F, g.T @ g / len(x))


def test_linear_model_closed_form_fisher_and_predictive():
    """μ = w_μᵀx̃, s = w_sᵀx̃: F = mean_n [e^{−s_n} x̃x̃ᵀ ⊕ ½ x̃x̃ᵀ]; the GLM total variance is
    x̃ᵀΣ_μx̃ + exp(s + ½ x̃ᵀΣ_s x̃), and the MC predictive tends to it."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    model = nn.Linear(2, 2).double()  # row 0: μ, row 1: s
    x = torch.randn(40, 2, generator=g, dtype=torch.float64)
    y = torch.randn(40, 1, generator=g, dtype=torch.float64)
    post = lt.fit_laplace(model, [(x, y)], likelihood=HET, structure="full", fisher="exact", progress=False)
    post.prior_precision = 2.0
    X = torch.cat([x, torch.ones(40, 1, dtype=torch.float64)], 1)  # x̃
    with torch.no_grad():
        s = model(x)[:, 1]
    F_mu = (X.T * torch.exp(-s)) @ X / 40
    F_s = 0.5 * X.T @ X / 40
    # flat parameter order: weight [2, 2] row-major (μ row, s row), then bias [μ, s]
    F = torch.zeros(6, 6, dtype=torch.float64)
    idx_mu, idx_s = [0, 1, 4], [2, 3, 5]
    F[[[i] for i in idx_mu], idx_mu] = F_mu
    F[[[i] for i in idx_s], idx_s] = F_s
    torch.testing.assert_close(post.blocks[0].F, F)
    cov = torch.linalg.inv(40 * F + 2.0 * torch.eye(6, dtype=torch.float64))
    xt = torch.randn(5, 2, generator=g, dtype=torch.float64)
    Xt = torch.cat([xt, torch.ones(5, 1, dtype=torch.float64)], 1)
    var_mu = torch.einsum("bi,ij,bj->b", Xt, cov[idx_mu][:, idx_mu], Xt)
    var_s = torch.einsum("bi,ij,bj->b", Xt, cov[idx_s][:, idx_s], Xt)
    with torch.no_grad():
        out = model(xt)
    pred = post.predict(xt)
    assert pred.mean.shape == pred.variance.shape == pred.total_variance.shape == (5, 1)
    torch.testing.assert_close(pred.mean[:, 0], out[:, 0])
    torch.testing.assert_close(pred.variance[:, 0], var_mu)
    torch.testing.assert_close(pred.total_variance[:, 0], var_mu + torch.exp(out[:, 1] + 0.5 * var_s))
    mc = post.predict(xt, method="mc", n_samples=40000, seed=2)
    torch.testing.assert_close(mc.variance, pred.variance, rtol=0.04, atol=0)
    torch.testing.assert_close(mc.total_variance, pred.total_variance, rtol=0.02, atol=0)


def test_evidence_is_the_dense_brute_force_and_tuning_learns_only_tau():
    model, loader, x, y = _problem()
    post = lt.fit_laplace(model, loader, likelihood=HET, structure="full", fisher="exact", progress=False)
    with torch.no_grad():
        out = call(model, x)
    mu, s = out[:, :2], out[:, 2:]
    ll = float((-0.5 * (math.log(2 * math.pi) + s + (y - mu) ** 2 * torch.exp(-s))).sum())
    assert post.log_likelihood() == pytest.approx(ll, rel=1e-12)
    F = _dense_exact_fisher(model, post.names, x)
    theta = flat(post.map_params, post.names)
    P = theta.numel()
    for N, tau in ((12.0, 1.0), (5.0, 0.3)):
        dense = (N / 12) * ll + 0.5 * P * math.log(tau) - 0.5 * tau * float(theta @ theta) \
            - 0.5 * float(torch.logdet(N * F + tau * torch.eye(P, dtype=torch.float64)))
        assert post.log_evidence(N, tau) == pytest.approx(dense, rel=1e-10)
    r = lt.tune(post)
    assert post.noise_scale == 1.0 and r.noise_scale == 1.0
    grid = [r.prior_precision * 10 ** (k / 20) for k in range(-20, 21)]
    assert -r.value >= max(post.log_evidence(None, t) for t in grid) - 1e-9
    r = lt.tune(post, [(x[:4], y[:4])])
    assert math.isfinite(r.value) and post.noise_scale == 1.0


def _dense_sequence_kfac(model, x):
    """The expand-KFAC factors of both Linear layers of ``model`` for the exact heteroscedastic Fisher, by plain
    autograd: ``A = mean_n (1/S) Σ_s ã ãᵀ``, ``G = mean_n Σ_k Σ_s g gᵀ`` with ``g`` the gradient of
    ``√Λ_k f_k`` (``Λ = [e^{−s}, ½]``) in the layer's output at position ``s``."""
    first, last = model[0], model[2]
    factors = {0: [0, 0], 2: [0, 0]}
    for n in range(x.shape[0]):
        z1 = first(x[n])                                      # [S, 6]
        h = torch.tanh(z1)
        z2 = last(h)                                          # [S, 4]
        lam = torch.cat([torch.exp(-z2[:, 2:]), torch.full_like(z2[:, 2:], 0.5)], 1).detach()
        for layer, a, z in ((0, x[n], z1), (2, h.detach(), z2)):
            at = torch.cat([a, torch.ones(a.shape[0], 1, dtype=a.dtype)], 1)
            factors[layer][0] = factors[layer][0] + at.T @ at / a.shape[0]
            for k in range(z2.numel()):
                s, d = divmod(k, 4)
                g = torch.autograd.grad(lam[s, d].sqrt() * z2[s, d], z, retain_graph=True)[0]  # [S, out]
                factors[layer][1] = factors[layer][1] + g.T @ g
    B = x.shape[0]
    return {layer: (A / B, G / B) for layer, (A, G) in factors.items()}


def _dense_glm_variance(model, post, x):
    """``diag(J Σ Jᵀ)`` ``[B, S, 4]`` with the dense ``Σ = (N·G⊗A + τI)⁻¹`` of each Kronecker block (the
    row-major ``[W | b]`` flattening) and dense per-sample Jacobians."""
    names = post.names
    J = per_sample_jacobians(model, names, x)            # [B, S·4, P] in the order of names
    cov = torch.zeros(J.shape[-1], J.shape[-1], dtype=J.dtype)
    offsets = dict(zip(names, torch.tensor([0] + [post.map_params[n].numel() for n in names]).cumsum(0).tolist()))
    for b in post.blocks:
        out, inp = b.weight_shape
        prec = post.curvature_scale() * torch.kron(b.G, b.A).double() + post.prior_precision * torch.eye(
            out * (inp + 1), dtype=torch.float64)
        # [W | b] row-major index i·(in+1)+j → the flat index of W[i, j] or b[i]
        idx = torch.tensor([offsets[b.weight] + i * inp + j if j < inp else offsets[b.bias] + i
                            for i in range(out) for j in range(inp + 1)])
        cov[idx[:, None], idx[None, :]] = torch.linalg.inv(prec)
    return torch.einsum("bkp,pq,bkq->bk", J, cov, J).reshape(x.shape[0], x.shape[1], 4)


def test_kfac_sequence_outputs_save_load_and_bad_targets(tmp_path):
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 6), nn.Tanh(), nn.Linear(6, 4))
    x, y = torch.randn(8, 5, 3), torch.randn(8, 5, 2)
    post = lt.fit_laplace(model, [(x, y)], likelihood=HET, structure="kfac", progress=False)
    # the oracle: the exact Fisher's Kronecker factors and the GLM predictive by brute force, in float64
    model64, x64 = model.double(), x.double()
    exact = lt.fit_laplace(model64, [(x64, y.double())], likelihood=HET, structure="kfac", fisher="exact",
                           progress=False)
    exact.prior_precision = 0.7
    dense = _dense_sequence_kfac(model64, x64)
    for block, layer in zip(exact.blocks, (0, 2)):
        torch.testing.assert_close(block.A, dense[layer][0])
        torch.testing.assert_close(block.G, dense[layer][1])
    var = _dense_glm_variance(model64, exact, x64)
    with torch.no_grad():
        s = model64(x64)[..., 2:]
    pred = exact.predict(x64)
    torch.testing.assert_close(pred.variance, var[..., :2])
    torch.testing.assert_close(pred.total_variance, var[..., :2] + torch.exp(s + 0.5 * var[..., 2:]))
    model.float()
    for method in ("glm", "mc"):
        p = post.predict(x, method=method, n_samples=8)
        assert p.mean.shape == p.variance.shape == p.total_variance.shape == (8, 5, 2)
        assert bool((p.total_variance > p.variance).all())
    post.save(tmp_path / "h.pt")
    back = lt.load_posterior(tmp_path / "h.pt", model)
    assert isinstance(back.likelihood, lt.HeteroscedasticGaussianLikelihood)
    assert back.log_evidence() == post.log_evidence()
    torch.testing.assert_close(back.predict(x).total_variance, post.predict(x).total_variance)
    with pytest.raises(ValueError, match=r"expects targets of shape \(8, 5, 2\)"):
        lt.fit_laplace(model, [(x, torch.randn(8, 5, 4))], likelihood=HET, progress=False)
    with pytest.raises(ValueError, match="even last dimension"):
        lt.fit_laplace(nn.Linear(3, 3), [(x, y)], likelihood=HET, progress=False)
