"""The differentiable predictive ``predict(..., differentiable=True)``: the gradients of ``mean``, ``variance`` and
``total_variance`` with respect to the inputs against central finite differences of the predictive itself
(float64), for the GLM and MC predictives, diag / KFAC / full, a sequence model and the heteroscedastic
likelihood; the values against ``predict`` without the keyword (bit for bit); the model's parameters untouched."""

import pytest
import torch
from torch import nn

import laplace_toolkit as lt
from tests.models import ConvBN, Custom, RecurrentAttention, mlp

MOMENTS = ("mean", "variance", "total_variance")
N_SAMPLES = 8  # MC: the seed fixes the parameter sets, so a few suffice for a smooth function of x


class InplaceTanh(nn.Module):
    """``tanh`` in place: the layer output it overwrites sends the taps' backward one vector at a time."""

    def forward(self, x):
        return x.tanh_()


def _problem(kind: str, structure: str, subset=None):
    """A fitted float64 posterior and its inputs: ``[B, 3]`` → ``[B, 2]``, a sequence ``[B, 4, 3]`` → ``[B, 4, 2]``
    (weights shared over steps), heteroscedastic ``[B, 3]`` → ``[B, 4]`` (μ, s), or ``inplace`` (the MLP with
    an in-place activation)."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    het = kind == "heteroscedastic"
    model = mlp(d_out=4 if het else 2)
    if kind == "inplace":
        model[1] = InplaceTanh()
    x = r(6, 4, 3) if kind == "sequence" else r(6, 3)
    y = r(*x.shape[:-1], 2)
    likelihood = lt.HeteroscedasticGaussianLikelihood() if het else lt.GaussianLikelihood(torch.tensor([2.0, 0.5]))
    post = lt.fit_laplace(model, [(x[:3], y[:3]), (x[3:], y[3:])], likelihood=likelihood, structure=structure,
                          fisher="exact", subset=subset, progress=False)
    post.prior_precision = 0.7
    return post, x


def _projected(post, method, x, weights, differentiable=True, **kw):
    """``Σ w ⊙ moment`` per moment: a random projection of each predictive moment (differentiable in ``x``, or
    today's predictive without the keyword, whose finite differences are the oracle)."""
    pred = post.predict(x, method=method, n_samples=N_SAMPLES, differentiable=differentiable, **kw)
    return [(w * getattr(pred, m)).sum() for m, w in zip(MOMENTS, weights)]


def _check_against_finite_differences(post, method, x, **kw):
    g = torch.Generator().manual_seed(2)
    out = post.predict(x, method=method, n_samples=N_SAMPLES)
    weights = [torch.randn(out.mean.shape, generator=g, dtype=torch.float64) for _ in MOMENTS]
    xr = x.clone().requires_grad_(True)
    values = _projected(post, method, xr, weights, **kw)
    grads = [torch.autograd.grad(v, xr, retain_graph=True)[0] for v in values]
    eps = 1e-5
    for _ in range(2):  # two random directions: autograd's directional derivative against central differences
        d = torch.randn(x.shape, generator=g, dtype=torch.float64)
        plus = _projected(post, method, x + eps * d, weights, False, **kw)
        minus = _projected(post, method, x - eps * d, weights, False, **kw)
        for m, grad, p, q in zip(MOMENTS, grads, plus, minus):
            fd = float((p - q) / (2 * eps))
            ad = float((grad * d).sum())
            assert abs(ad - fd) <= 1e-6 * max(1.0, abs(fd)), f"{m}: autograd {ad} vs finite differences {fd}"
            assert abs(fd) > 1e-6, f"{m}: the finite difference is ~0 ({fd}), the check would be empty"


CASES = [(k, s) for k in ("mlp", "sequence", "heteroscedastic", "inplace") for s in ("diag", "kfac", "full", "lowrank")]


@pytest.mark.parametrize("method", ["glm", "mc"])
@pytest.mark.parametrize("kind, structure", CASES)
def test_gradients_to_the_inputs_equal_finite_differences(kind, structure, method):
    post, x = _problem(kind, structure)
    _check_against_finite_differences(post, method, x)


@pytest.mark.parametrize("kind, structure", [pytest.param("lstm_mha", "kfac", marks=pytest.mark.slow),  # ~8 s
                                             ("conv", "kfac"), ("fallback", "diag")])
def test_glm_gradients_through_other_layer_rules_equal_finite_differences(kind, structure):
    """The unrolled LSTM and attention, a convolution shared over positions with BatchNorm, and a parameter
    outside any module (the ``torch.func`` fallback): each rule's GLM piece differentiable as it stands."""
    g = torch.Generator().manual_seed(1)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    torch.manual_seed(0)
    model, x = {"lstm_mha": (RecurrentAttention, (5, 4, 3)), "conv": (ConvBN, (6, 2, 8, 8)),
                "fallback": (Custom, (6, 3))}[kind]
    model, x = model().double(), r(*x)
    with torch.no_grad():
        y = r(*model(x).shape)
    post = lt.fit_laplace(model, [(x[:3], y[:3]), (x[3:], y[3:])], likelihood=lt.GaussianLikelihood(),
                          structure=structure, fisher="exact", progress=False)
    _check_against_finite_differences(post, "glm", x)


@pytest.mark.parametrize("method", ["glm", "mc"])
def test_gradients_with_chunks_and_a_subset_equal_finite_differences(method):
    post, x = _problem("mlp", "kfac", subset=["2"])  # only the last layer Bayesian
    _check_against_finite_differences(post, method, x, chunk_size=4)


@pytest.mark.parametrize("method", ["glm", "mc"])
@pytest.mark.parametrize("kind, structure", [("mlp", "kfac"), ("sequence", "full"), ("heteroscedastic", "diag")])
def test_values_equal_predict_and_the_model_is_untouched(kind, structure, method):
    post, x = _problem(kind, structure, subset=["2"] if structure == "kfac" else None)
    before = {n: p.detach().clone() for n, p in post.model.named_parameters()}
    plain = post.predict(x, method=method, n_samples=N_SAMPLES)
    xr = x.clone().requires_grad_(True)
    pred = post.predict(xr, method=method, n_samples=N_SAMPLES, differentiable=True)
    for m in MOMENTS:  # to rounding: with gradients on, a batched matmul may take another kernel (~1e-16)
        torch.testing.assert_close(getattr(pred, m), getattr(plain, m), rtol=0, atol=1e-12, msg=m)
        assert getattr(pred, m).requires_grad, m
    sum(getattr(pred, m).sum() for m in MOMENTS).backward()
    assert xr.grad is not None and xr.grad.abs().sum() > 0
    assert all(p.grad is None for p in post.model.parameters())  # nothing leaked into the model
    assert all(torch.equal(p, before[n]) for n, p in post.model.named_parameters())
    # inputs without requires_grad, and the caller's no_grad: the same values
    for m in MOMENTS:
        torch.testing.assert_close(getattr(post.predict(x, method=method, n_samples=N_SAMPLES, differentiable=True),
                                           m), getattr(plain, m), rtol=0, atol=1e-12, msg=m)
    with torch.no_grad():
        again = post.predict(xr, method=method, n_samples=N_SAMPLES, differentiable=True)
    assert all(getattr(again, m).requires_grad for m in MOMENTS)


@pytest.mark.parametrize("method", ["glm", "mc"])
def test_inference_mode_is_refused_by_name(method):
    post, x = _problem("mlp", "diag")
    with torch.inference_mode(), pytest.raises(RuntimeError, match="differentiable=True.*inference_mode"):
        post.predict(x, method=method, differentiable=True)


def test_glm_covariance_gradient_equals_finite_differences():
    post, x = _problem("sequence", "kfac")
    w = torch.randn(x.shape[0], 8, 8, generator=torch.Generator().manual_seed(3), dtype=torch.float64)

    def f(z):
        return (w * post.predict(z, covariance=True, differentiable=True).total_covariance).sum()

    xr = x.clone().requires_grad_(True)
    grad = torch.autograd.grad(f(xr), xr)[0]
    d = torch.randn(x.shape, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    eps = 1e-5
    with torch.no_grad():
        fd = float((f(x + eps * d) - f(x - eps * d)).detach() / (2 * eps))
    assert abs(float((grad * d).sum()) - fd) <= 1e-6 * max(1.0, abs(fd))


@pytest.mark.parametrize("method", ["glm", "mc"])
def test_ucb_gradient_ascent_raises_the_acquisition(method):
    """The acquisition-function use: maximise UCB(x) = mean + 2·std over x by gradient ascent (docs/api.md)."""
    post, _ = _problem("mlp", "kfac")
    x = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([x], lr=0.1)

    def ucb(z):
        pred = post.predict(z, method=method, n_samples=N_SAMPLES, differentiable=True)
        return (pred.mean + 2 * pred.std)[:, 0].sum()

    values = []
    for _ in range(10):
        opt.zero_grad()
        value = ucb(x)
        (-value).backward()
        opt.step()
        values.append(float(value.detach()))
    assert values[-1] > values[0] + 1e-3, values  # a detached predictive leaves x (and the UCB) where it was
    assert all(p.grad is None for p in post.model.parameters())
