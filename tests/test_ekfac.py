"""EKFAC (``structure="ekfac"``) against a dense brute force, float64: the corrected eigenvalues are the diagonal of
``(Q_G⊗Q_A)ᵀ F_layer (Q_G⊗Q_A)`` with ``F_layer`` the layer's block of the Fisher from per-sample Jacobians (weights
shared over positions included: Conv2d, LSTM, attention); the Frobenius error to that block is never above KFAC's;
variance, log det, samples and the GLM against ``(N·c·F_ekfac + τI)⁻¹``; save / load; tuning."""

import pytest
import torch
from dense import dense_fisher, flat, jacobians_at_map, kron_index
from models import ConvBN, RecurrentAttention, mlp

import laplace_toolkit as lt
from laplace_toolkit.curvature.blocks import DiagonalBlock, KroneckerBlock
from laplace_toolkit.curvature.eigencorrected import EigenCorrectedBlock

PREC = torch.tensor([2.0, 0.5], dtype=torch.float64)
RTOL, ATOL = 1e-7, 1e-10


def _problem(kind: str):
    """A float64 model and a two-batch loader: an MLP ``[B, 2]``, a Conv2d net (weights shared over positions,
    BatchNorm diagonal) ``[B, 2]``, or LSTM → attention → LayerNorm → Linear per step ``[B, 4, 2]``."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    if kind == "mlp":
        model, x, y = mlp(3, 2, 6), r(12, 3), r(12, 2)
    elif kind == "conv":
        model, x, y = ConvBN().double(), r(6, 2, 8, 8), r(6, 2)
    else:
        model, x, y = RecurrentAttention().double(), r(4, 4, 3), r(4, 4, 2)
    half = len(x) // 2
    return model, [(x[:half], y[:half]), (x[half:], y[half:])], x


def _fit(kind: str, structure: str = "ekfac", fisher: str = "exact"):
    model, loader, x = _problem(kind)
    post = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(PREC), structure=structure, fisher=fisher,
                          mc_samples=2, seed=3, noise_scale=1.0, progress=False)
    F = dense_fisher(model, post.names, loader, PREC, fisher, mc_samples=2, seed=3)
    return post, F, x


def _sizes(post) -> dict[str, int]:
    return {n: post.map_params[n].numel() for n in post.names}


def _layer(post, block, F):
    """The layer's dense Fisher block (row-major ``[W, b]``) and the Kronecker eigenbasis ``Q_G ⊗ Q_A``."""
    idx = kron_index(block, post.names, _sizes(post))
    return F[idx[:, None], idx[None, :]], torch.kron(block.Q_G, block.Q_A), idx


def _dense_ekfac(post, F) -> torch.Tensor:
    """The EKFAC Fisher by brute force: per layer ``Q diag(diag(Qᵀ F_layer Q)) Qᵀ``, the dense diagonal elsewhere."""
    out = torch.diag(torch.diagonal(F))
    for b in post.blocks:
        if isinstance(b, KroneckerBlock):
            F_layer, Q, idx = _layer(post, b, F)
            out[idx[:, None], idx[None, :]] = Q @ torch.diag(torch.diagonal(Q.T @ F_layer @ Q)) @ Q.T
    return out


def _check_eigenvalues(post, F) -> None:
    for b in post.blocks:
        if isinstance(b, EigenCorrectedBlock):
            F_layer, Q, _ = _layer(post, b, F)
            expected = torch.diagonal(Q.T @ F_layer @ Q).reshape(b.eigenvalues.shape)
            torch.testing.assert_close(b.eigenvalues, expected, rtol=RTOL, atol=ATOL)


def _check_posterior(post, F, x) -> None:
    """Variance, Fisher diagonal, log det, GLM variance and joint covariance against the dense EKFAC posterior."""
    F_ekfac = _dense_ekfac(post, F)
    P = F.shape[0]
    precision = post.curvature_scale() * F_ekfac + post.prior_precision * torch.eye(P, dtype=F.dtype)
    Sigma = torch.linalg.inv(precision)
    torch.testing.assert_close(flat(post.variance(), post.names), torch.diagonal(Sigma), rtol=RTOL, atol=ATOL)
    torch.testing.assert_close(flat(post.fisher_diagonal(), post.names), torch.diagonal(F_ekfac), rtol=RTOL, atol=ATOL)
    torch.testing.assert_close(post.log_det_precision(), torch.logdet(precision), rtol=RTOL, atol=ATOL)
    J = jacobians_at_map(post, x)  # [B, K, P]
    pred = post.predict(x, method="glm", covariance=True)
    cov = torch.einsum("bkp,pq,blq->bkl", J, Sigma, J)
    torch.testing.assert_close(pred.variance.reshape(len(x), -1), torch.diagonal(cov, dim1=1, dim2=2),
                               rtol=RTOL, atol=ATOL)
    torch.testing.assert_close(pred.covariance, cov, rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("kind", ["mlp", "conv", pytest.param("lstm_mha", marks=pytest.mark.slow)])
def test_eigenvalues_are_the_fisher_in_the_kronecker_basis(kind):
    post, F, _ = _fit(kind)
    kfac, _, _ = _fit(kind, "kfac")
    corrected = [b for b in post.blocks if isinstance(b, EigenCorrectedBlock)]
    assert len(corrected) == len([b for b in kfac.blocks if isinstance(b, KroneckerBlock)]) >= 2
    first = {b.weight: b for b in kfac.blocks if isinstance(b, KroneckerBlock)}
    for b in corrected:  # the first pass is KFAC's: the same factors, hence the same eigenbasis
        torch.testing.assert_close(b.A, first[b.weight].A)
        torch.testing.assert_close(b.G, first[b.weight].G)
    _check_eigenvalues(post, F)
    diag = [b for b in post.blocks if isinstance(b, DiagonalBlock)]
    if kind != "mlp":  # BatchNorm / LayerNorm: KFAC's diagonal, the exact diagonal of F
        names = diag[0].names
        idx = torch.cat([torch.arange(sum(_sizes(post)[m] for m in post.names[:post.names.index(n)]),
                                      sum(_sizes(post)[m] for m in post.names[:post.names.index(n) + 1]))
                         for n in names])
        torch.testing.assert_close(flat(diag[0].fisher, names), torch.diagonal(F)[idx])


def test_the_second_pass_draws_the_first_passs_mc_targets():
    """``fisher="mc"``: the corrected eigenvalues are those of the same MC Fisher the factors came from."""
    post, F, _ = _fit("mlp", fisher="mc")
    _check_eigenvalues(post, F)


@pytest.mark.parametrize("kind", ["mlp", "conv", pytest.param("lstm_mha", marks=pytest.mark.slow)])
def test_frobenius_error_is_at_most_kfacs(kind):
    """George et al. (2018): Λ is the best diagonal in the Kronecker eigenbasis, so never farther than G ⊗ A."""
    post, F, _ = _fit(kind)
    strict = 0
    for b in post.blocks:
        if isinstance(b, EigenCorrectedBlock):
            F_layer, Q, _ = _layer(post, b, F)
            ekfac = torch.linalg.norm(Q @ torch.diag(b.eigenvalues.reshape(-1)) @ Q.T - F_layer)
            kfac = torch.linalg.norm(torch.kron(b.G, b.A) - F_layer)
            assert ekfac <= kfac + 1e-10 * torch.linalg.norm(F_layer)  # equal (round-off) where KFAC is exact
            strict += int(ekfac < 0.99 * kfac)
    assert strict >= 1  # KFAC is inexact somewhere, and EKFAC closer there


@pytest.mark.parametrize("kind", ["mlp", "conv", pytest.param("lstm_mha", marks=pytest.mark.slow)])
def test_posterior_against_the_dense_ekfac_posterior(kind):
    post, F, x = _fit(kind)
    post.scale, post.prior_precision, post.noise_scale = 7.0, 0.3, 0.8
    _check_posterior(post, F, x)


def test_samples_have_the_dense_covariance():
    post, F, _ = _fit("mlp")
    post.scale, post.prior_precision = 7.0, 0.3
    P = F.shape[0]
    Sigma = torch.linalg.inv(post.curvature_scale() * _dense_ekfac(post, F) + 0.3 * torch.eye(P, dtype=F.dtype))
    n = 60000
    s = post.sample_stacked(n, seed=0)
    dev = torch.cat([(s[k] - post.map_params[k]).reshape(n, -1) for k in post.names], 1)
    assert ((dev.T @ dev / n) - Sigma).abs().max() < 0.03 * Sigma.abs().max()


def test_a_one_percent_change_to_the_eigenvalues_fails_the_oracles():
    post, F, x = _fit("conv")
    block = next(b for b in post.blocks if isinstance(b, EigenCorrectedBlock))
    block.eigenvalues = block.eigenvalues * 1.01
    with pytest.raises(AssertionError):
        _check_eigenvalues(post, F)
    post.scale = 3.0  # the curvature dominates the prior: the posterior moves with Λ
    with pytest.raises(AssertionError):
        _check_posterior(post, F, x)


def test_save_and_load_round_trip(tmp_path):
    post, F, x = _fit("conv")
    post.scale, post.prior_precision = 5.0, 0.4
    post.save(tmp_path / "post.pt")
    back = lt.load_posterior(tmp_path / "post.pt", post.model)
    assert back.structure == "ekfac"
    assert [type(b) for b in back.blocks] == [type(b) for b in post.blocks]
    for b, c in zip(post.blocks, back.blocks):
        if isinstance(b, EigenCorrectedBlock):
            assert isinstance(c, EigenCorrectedBlock)
            torch.testing.assert_close(c.eigenvalues, b.eigenvalues, rtol=0, atol=0)
    _check_posterior(back, F, x)
    torch.testing.assert_close(back.log_evidence(), post.log_evidence())


def test_tune_maximises_the_evidence_through_the_blocks():
    post, _, _ = _fit("mlp")
    lt.tune(post)
    best = post.log_evidence()
    tau, sigma2 = post.prior_precision, post.noise_scale
    for ft in (0.7, 1.0, 1.4):
        for fs in (0.7, 1.0, 1.4):
            if (ft, fs) != (1.0, 1.0):
                assert post.log_evidence(prior_precision=tau * ft, noise_scale=sigma2 * fs) < best


def test_the_data_are_read_twice():
    model, loader, _ = _problem("mlp")
    with pytest.raises(ValueError, match="one-shot iterator"):
        lt.fit_laplace(model, iter(loader), likelihood=lt.GaussianLikelihood(), structure="ekfac", progress=False)

    class Shrinking:
        """Yields both batches once, then only the first."""

        def __init__(self):
            self.passes = 0

        def __iter__(self):
            return self._batches()

        def _batches(self):  # counted when read, not when iter() is called
            self.passes += 1
            yield from (loader if self.passes == 1 else loader[:1])

    with pytest.raises(ValueError, match="12 samples on the first pass and 6 on the second"):
        lt.fit_laplace(model, Shrinking(), likelihood=lt.GaussianLikelihood(), structure="ekfac", progress=False)
