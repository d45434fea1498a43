"""KFAC: exact for a single Linear layer, factors equal hand-made ones, diagonal for everything else."""

import pytest
import torch
from dense import dense_fisher, flat
from models import RecurrentAttention
from torch import nn

import laplace_toolkit as lt
from laplace_toolkit.curvature.blocks import DiagonalBlock, KroneckerBlock


def _linear_problem(n=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    model = nn.Linear(3, 2).double()
    x = torch.randn(n, 3, generator=g, dtype=torch.float64)
    y = torch.randn(n, 2, generator=g, dtype=torch.float64)
    return model, [(x[i:i + 10], y[i:i + 10]) for i in range(0, n, 10)]


def test_single_linear_exact_kfac_is_exact():
    model, loader = _linear_problem()
    prec = torch.tensor([2.0, 0.5], dtype=torch.float64)
    post = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(prec), structure="kfac", noise_scale=1.0,
                          fisher="exact", progress=False)
    assert isinstance(post.blocks[0], KroneckerBlock) and len(post.blocks) == 1
    post.scale, post.prior_precision = 7.0, 0.3
    F = dense_fisher(model, post.names, loader, prec, "exact")
    cov = torch.linalg.inv(7.0 * F + 0.3 * torch.eye(F.shape[0], dtype=F.dtype))
    torch.testing.assert_close(flat(post.variance(), post.names), torch.diagonal(cov))
    torch.testing.assert_close(flat(post.fisher_diagonal(), post.names), torch.diagonal(F))
    s = post.sample_stacked(60000, seed=0)
    dev = torch.cat([(s[n] - post.map_params[n]).reshape(60000, -1) for n in post.names], 1)
    emp = dev.T @ dev / 60000
    assert (emp - cov).abs().max() < 0.03 * cov.abs().max()


def test_block_variance_is_diagonal_of_dense_inverse():
    g = torch.Generator().manual_seed(1)
    a = torch.randn(5, 4, generator=g, dtype=torch.float64)
    b = torch.randn(4, 3, generator=g, dtype=torch.float64)
    A, G = a.T @ a, b.T @ b
    blk = KroneckerBlock("layer", "w", "b", torch.Size([3, 3]), A, G)
    P = 2.5 * torch.kron(G, A) + 0.7 * torch.eye(12, dtype=torch.float64)
    var = torch.diagonal(torch.linalg.inv(P)).reshape(3, 4)
    v = blk.variance(2.5, 0.7)
    torch.testing.assert_close(v["w"], var[:, :3])
    torch.testing.assert_close(v["b"], var[:, 3])
    torch.testing.assert_close(blk.log_det_precision(2.5, 0.7), torch.logdet(P))


def test_two_layer_factors_match_hand_computed():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.Linear(4, 2)).double()
    x = torch.randn(8, 3, dtype=torch.float64)
    y = torch.randn(8, 2, dtype=torch.float64)
    prec = torch.tensor([1.5, 3.0], dtype=torch.float64)
    post = lt.fit_laplace(model, [(x, y)], likelihood=lt.GaussianLikelihood(prec), structure="kfac", noise_scale=1.0,
                          fisher="exact", progress=False)
    blocks = {b.weight: b for b in post.blocks}
    # by hand: activations and, per output k, gradients of sqrt(λ_k) f_k w.r.t. each pre-activation
    h_pre = x @ model[0].weight.T + model[0].bias
    h_pre.retain_grad()
    h = torch.tanh(h_pre)
    out = h @ model[2].weight.T + model[2].bias
    G0 = torch.zeros(4, 4, dtype=torch.float64)
    G2 = torch.zeros(2, 2, dtype=torch.float64)
    for k in range(2):
        (g0,) = torch.autograd.grad((prec[k].sqrt() * out[:, k]).sum(), h_pre, retain_graph=True)
        g2 = torch.zeros(8, 2, dtype=torch.float64)
        g2[:, k] = prec[k].sqrt()
        G0 += g0.T @ g0
        G2 += g2.T @ g2
    a0 = torch.cat([x, torch.ones(8, 1, dtype=torch.float64)], 1)
    a2 = torch.cat([h.detach(), torch.ones(8, 1, dtype=torch.float64)], 1)
    torch.testing.assert_close(blocks["0.weight"].A, a0.T @ a0 / 8)
    torch.testing.assert_close(blocks["0.weight"].G, G0 / 8)
    torch.testing.assert_close(blocks["2.weight"].A, a2.T @ a2 / 8)
    torch.testing.assert_close(blocks["2.weight"].G, G2 / 8)


def test_lstm_attention_model_under_kfac_keeps_every_parameter():
    torch.manual_seed(0)
    model = RecurrentAttention().double()
    x, y = torch.randn(6, 5, 3, dtype=torch.float64), torch.randn(6, 5, 2, dtype=torch.float64)
    loader = [(x[:3], y[:3]), (x[3:], y[3:])]
    kfac = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(), structure="kfac", noise_scale=1.0,
                          fisher="exact", progress=False)
    diag = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(), structure="diag", fisher="exact",
                          progress=False)
    assert kfac.num_params == sum(p.numel() for p in model.parameters())
    kron = [b for b in kfac.blocks if isinstance(b, KroneckerBlock)]
    lstm = [f"lstm.weight_{k}_l{layer}{sfx}" for layer in (0, 1) for sfx in ("", "_reverse") for k in ("ih", "hh")]
    assert sorted(b.weight for b in kron) == sorted(lstm + ["attn.in_proj_weight", "attn.out_proj.weight",
                                                            "head.weight"])
    (d,) = [b for b in kfac.blocks if isinstance(b, DiagonalBlock)]
    assert set(d.names) == {"norm.weight", "norm.bias"}
    for n in d.names:  # the non-Linear parameters carry exactly the diagonal Fisher
        torch.testing.assert_close(d.fisher[n], diag.fisher_diagonal()[n])
    assert kfac.predict(x, n_samples=4, method="mc").mean.shape == (6, 5, 2)


def test_changing_n_and_tau_is_closed_form_without_eigendecomposition(monkeypatch):
    model, loader = _linear_problem()
    post = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(), structure="kfac", noise_scale=1.0,
                          fisher="mc", progress=False)
    blk = post.blocks[0]
    calls = []
    real = torch.linalg.eigh
    monkeypatch.setattr(torch.linalg, "eigh", lambda *a, **k: calls.append(1) or real(*a, **k))
    for N, tau in [(1.0, 1.0), (1e4, 1e-3), (0.01, 50.0)]:
        post.scale, post.prior_precision = N, tau
        D = N * blk.lam_G[:, None] * blk.lam_A[None, :] + tau
        expect = (blk.Q_G ** 2) @ (1.0 / D) @ (blk.Q_A ** 2).T
        v = post.variance()
        torch.testing.assert_close(v["weight"], expect[:, :3])
        torch.testing.assert_close(v["bias"], expect[:, 3])
        list(post.sample(2))
        post.predict(loader[0][0], n_samples=3)
    assert calls == []


def test_conv_kfac_factors_use_unfolded_patches():
    torch.manual_seed(0)
    conv = nn.Conv2d(2, 3, 3, padding=1).double()
    model = nn.Sequential(conv, nn.Flatten())
    x = torch.randn(4, 2, 4, 4, dtype=torch.float64)
    y = torch.randn(4, 48, dtype=torch.float64)
    post = lt.fit_laplace(model, [(x, y)], likelihood=lt.GaussianLikelihood(), structure="kfac", noise_scale=1.0,
                          fisher="exact", progress=False)
    (blk,) = post.blocks
    patches = torch.nn.functional.unfold(x, 3, padding=1).transpose(1, 2)  # [B, 16, 18]
    a = torch.cat([patches, torch.ones(4, 16, 1, dtype=torch.float64)], -1).reshape(-1, 19)
    torch.testing.assert_close(blk.A, a.T @ a / 16 / 4)
    # every output element is one unit vector; per channel 16 positions of unit gradient
    torch.testing.assert_close(blk.G, 16 * torch.eye(3, dtype=torch.float64))


def test_failed_eigendecomposition_names_the_layer():
    bad = torch.full((3, 3), float("nan"), dtype=torch.float64)
    with pytest.raises(lt.EigendecompositionError, match="'enc.fc'"):
        KroneckerBlock("enc.fc", "enc.fc.weight", None, torch.Size([3, 3]), bad, torch.eye(3))


@pytest.mark.parametrize("fisher", ["empirical", "mc"])
def test_kfac_with_weights_shared_over_positions_matches_the_expand_convention_by_hand(fisher):
    """A Linear applied at every position of a sequence: A averages ã ãᵀ over positions, G sums g gᵀ over
    them (Eschenhagen et al., 2023), for the backward vectors the likelihood draws (mc: the fit's stream)."""
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.Linear(4, 2)).double()
    g = torch.Generator().manual_seed(3)
    x = torch.randn(6, 5, 3, generator=g, dtype=torch.float64)  # 6 sequences of 5 positions
    y = torch.randn(6, 5, 2, generator=g, dtype=torch.float64)
    likelihood = lt.GaussianLikelihood(torch.tensor([1.5, 3.0], dtype=torch.float64))
    post = lt.fit_laplace(model, [(x, y)], likelihood=likelihood, structure="kfac", fisher=fisher, seed=7,
                          noise_scale=1.0, progress=False)
    blocks = {b.weight: b for b in post.blocks}
    h_pre = x @ model[0].weight.T + model[0].bias
    h_pre.retain_grad()
    h = torch.tanh(h_pre)
    h.retain_grad()
    out = h @ model[2].weight.T + model[2].bias
    vectors, weights = likelihood.backward_vectors(out.detach(), y, fisher, 1, torch.Generator().manual_seed(7))
    G0, G2 = torch.zeros(4, 4, dtype=torch.float64), torch.zeros(2, 2, dtype=torch.float64)
    for v, w in zip(vectors, weights):
        g0, g2 = torch.autograd.grad((v * out).sum(), (h_pre, out), retain_graph=True)
        G0 += w * g0.reshape(-1, 4).T @ g0.reshape(-1, 4)
        G2 += w * g2.reshape(-1, 2).T @ g2.reshape(-1, 2)
    ones = torch.ones(6, 5, 1, dtype=torch.float64)
    a0 = torch.cat([x, ones], -1).reshape(-1, 4)
    a2 = torch.cat([h.detach(), ones], -1).reshape(-1, 5)
    torch.testing.assert_close(blocks["0.weight"].A, a0.T @ a0 / (6 * 5))
    torch.testing.assert_close(blocks["2.weight"].A, a2.T @ a2 / (6 * 5))
    torch.testing.assert_close(blocks["0.weight"].G, G0 / 6)
    torch.testing.assert_close(blocks["2.weight"].G, G2 / 6)
