"""The diagonal Fisher of every type equals a brute-force dense computation."""

import functools

import pytest
import torch
from dense import dense_fisher, flat
from models import ConvBN, Custom, DictTupleModel, GRUHead, RecurrentAttention, mlp

import laplace_toolkit as lt

# unit noise ratios, as the dense references assume (the default takes them from the residuals)
fit_diag = functools.partial(lt.fit_laplace, structure="diag", likelihood=lt.GaussianLikelihood())


def _data(kind, B=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    if kind == "mlp":
        return mlp(), r(B, 3), r(B, 2)
    if kind == "conv":
        return ConvBN().double(), r(B, 2, 8, 8), r(B, 2)
    if kind == "lstm_mha":
        return RecurrentAttention().double(), r(B, 5, 3), r(B, 5, 2)
    if kind == "gru":
        return GRUHead().double(), r(B, 4, 3), r(B, 2)
    if kind == "custom":
        return Custom().double(), r(B, 3), r(B, 2)
    raise KeyError(kind)


def _loader(x, y, bs=3):
    return [(x[i:i + bs], y[i:i + bs]) for i in range(0, len(y), bs)]


@pytest.mark.parametrize("kind", ["mlp", "conv", "lstm_mha", "gru", "custom"])
@pytest.mark.parametrize("fisher", ["exact", "empirical", "mc"])
def test_diagonal_matches_dense(kind, fisher):
    torch.manual_seed(1)
    model, x, y = _data(kind)
    prec = torch.tensor([2.0, 0.5], dtype=torch.float64)
    loader = _loader(x, y)
    post = fit_diag(model, loader, likelihood=lt.GaussianLikelihood(prec), fisher=fisher,
                          mc_samples=2, seed=3, progress=False)
    names = post.names
    assert names == [n for n, _ in model.named_parameters()]
    ref = torch.diagonal(dense_fisher(model, names, loader, prec, fisher, mc_samples=2, seed=3))
    got = flat(post.fisher_diagonal(), names)
    torch.testing.assert_close(got, ref, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("as_dict", [False, True])
def test_dict_and_tuple_inputs(as_dict):
    torch.manual_seed(2)
    model = DictTupleModel().double()
    x = torch.randn(6, 4, dtype=torch.float64)
    idx = torch.tensor([[1, 2], [0, 3], [4, 4], [2, 0], [1, 1], [3, 2]])
    y = torch.randn(6, 2, dtype=torch.float64)
    batches = []
    for i in (0, 3):
        inp = {"x": x[i:i + 3], "idx": idx[i:i + 3]} if as_dict else (x[i:i + 3], idx[i:i + 3])
        batches.append((inp, y[i:i + 3]))
    post = fit_diag(model, batches, fisher="exact", progress=False)
    ref = torch.diagonal(dense_fisher(model, post.names, batches, 1.0, "exact"))
    torch.testing.assert_close(flat(post.fisher_diagonal(), post.names), ref)
    # the padding row of the embedding never gets a gradient
    assert post.fisher_diagonal()["emb.weight"][0].abs().max() == 0


def test_mc_fisher_converges_to_exact():
    model, x, y = _data("mlp", B=8)
    loader = _loader(x, y, 4)
    exact = flat(fit_diag(model, loader, fisher="exact", progress=False).fisher_diagonal(),
                 [n for n, _ in model.named_parameters()])
    mc = fit_diag(model, loader, fisher="mc", mc_samples=4000, seed=0, progress=False)
    got = flat(mc.fisher_diagonal(), mc.names)
    # relative error of an average of 4000 squared Gaussians: a few percent at most
    assert ((got - exact).abs() / exact.clamp_min(1e-3)).max() < 0.1


def test_subset_last_layer_only():
    model, x, y = _data("mlp")
    post = fit_diag(model, _loader(x, y), fisher="exact", subset="2", progress=False)
    assert post.names == ["2.weight", "2.bias"]
    assert post.num_params == 6 * 2 + 2
    ref = torch.diagonal(dense_fisher(model, post.names, _loader(x, y), 1.0, "exact"))
    torch.testing.assert_close(flat(post.fisher_diagonal(), post.names), ref)
    post2 = fit_diag(model, _loader(x, y), subset=lambda n, p: n.endswith("bias"),
                           progress=False)
    assert post2.names == ["0.bias", "2.bias"]


def test_residual_variance_is_training_mse_and_the_noise_its_fixed_ratio_mle():
    model, x, y = _data("lstm_mha")
    post = lt.fit_laplace(model, _loader(x, y), structure="diag", progress=False)
    with torch.no_grad():
        model.eval()
        ref = ((model(x) - y) ** 2).reshape(-1, 2).mean(0)
    torch.testing.assert_close(post.residual_variance, ref)
    # the default likelihood: one noise per output, the ratios from the residuals, so the noise is the MSE
    torch.testing.assert_close(post.likelihood.precision_like(ref), 1.0 / ref)
    assert post.noise_scale == pytest.approx(1.0, rel=1e-12)
    torch.testing.assert_close(post.noise_variance, ref)
    # unit ratios: the maximum-likelihood common variance is the mean of the per-output MSEs
    unit = fit_diag(model, _loader(x, y), progress=False)
    torch.testing.assert_close(unit.noise_variance, ref.mean().expand(2))
    weighted = fit_diag(model, _loader(x, y), likelihood=lt.GaussianLikelihood([1.0, 4.0]), progress=False)
    s2 = float((torch.tensor([1.0, 4.0], dtype=ref.dtype) * ref).mean())
    assert weighted.noise_scale == pytest.approx(s2, rel=1e-12)
    torch.testing.assert_close(weighted.noise_variance, s2 / torch.tensor([1.0, 4.0], dtype=ref.dtype))


class _SharedDilatedConv(torch.nn.Module):
    """One Conv2d applied to two images (its per-sample gradient sums the two calls), then a dilated,
    strided Conv2d with a 2×3 kernel and asymmetric padding, then a Linear: [B, 2, 9, 10] × 2 → [B, 2]."""

    def __init__(self):
        super().__init__()
        self.shared = torch.nn.Conv2d(2, 3, 3, padding=1)
        self.dilated = torch.nn.Conv2d(3, 2, (2, 3), stride=(2, 1), padding=(1, 2), dilation=(2, 3), bias=False)
        self.head = torch.nn.LazyLinear(2)

    def forward(self, x):
        left, right = x[:, :2], x[:, 2:]
        h = torch.tanh(self.shared(left)) * torch.tanh(self.shared(right))
        return self.head(self.dilated(h).flatten(1))


@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
@pytest.mark.parametrize("fisher", ["exact", "empirical", "mc"])
def test_conv_diagonal_without_patches_matches_dense(layout, fisher):
    """The Conv2d diagonal from a grouped convolution (one call, one backward vector: the empirical and
    one-sample MC Fishers) and from unfolded patches (two calls of one module; several vectors: the exact
    Fisher), strides, dilations and a rectangular kernel included, equals the dense per-sample oracle."""
    g = torch.Generator().manual_seed(4)
    x = torch.randn(6, 4, 9, 10, generator=g, dtype=torch.float64)
    if layout == "channels_last":
        x = x.contiguous(memory_format=torch.channels_last)
    y = torch.randn(6, 2, generator=g, dtype=torch.float64)
    model = _SharedDilatedConv().double()
    model(x)  # materialise the lazy head
    loader = _loader(x, y)
    post = fit_diag(model, loader, fisher=fisher, mc_samples=1, seed=5, progress=False)
    ref = torch.diagonal(dense_fisher(model, post.names, loader, 1.0, fisher, mc_samples=1, seed=5))
    torch.testing.assert_close(flat(post.fisher_diagonal(), post.names), ref, rtol=1e-8, atol=1e-10)
    assert post.fisher_diagonal()["dilated.weight"].abs().min() > 0  # every weight reached, none dropped
