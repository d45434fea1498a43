"""Monte-Carlo predictive: closed form for a linear model, reproducibility, the model untouched."""

import pytest
import torch
from models import RecurrentAttention
from torch import nn

import laplace_toolkit as lt


def test_linear_model_mc_variance_matches_closed_form():
    torch.manual_seed(0)
    model = nn.Linear(3, 2).double()
    x = torch.randn(32, 3, dtype=torch.float64)
    y = model(x).detach() + 0.1 * torch.randn(32, 2, dtype=torch.float64)
    post = lt.fit_laplace(model, [(x, y)], structure="diag", fisher="exact", progress=False)
    post.scale = 3.0
    var = post.variance()
    xt = torch.randn(5, 3, dtype=torch.float64)
    # f_j(x) = Σ_i W_ji x_i + b_j with independent Gaussian weights: Var f_j = Σ_i x_i² σ²_ji + σ²_bj
    closed = (xt ** 2) @ var["weight"].T + var["bias"]
    pred = post.predict(xt, n_samples=40000, seed=0, method="mc")
    torch.testing.assert_close(pred.variance, closed, rtol=0.04, atol=0)
    torch.testing.assert_close(pred.mean, model(xt).detach(), atol=4 * closed.max().sqrt().item() / 150, rtol=0)
    torch.testing.assert_close(pred.total_variance, pred.variance + post.noise_variance)


def test_predictions_reproducible_and_model_untouched():
    model = RecurrentAttention().double()
    x, y = torch.randn(6, 5, 3, dtype=torch.float64), torch.randn(6, 5, 2, dtype=torch.float64)
    post = lt.fit_laplace(model, [(x, y)], progress=False)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    a = post.predict(x, n_samples=5, seed=1, method="mc")
    b = post.predict(x, n_samples=5, seed=1, method="mc")
    c = post.predict(x, n_samples=5, seed=2, method="mc")
    assert torch.equal(a.mean, b.mean) and torch.equal(a.variance, b.variance)
    assert not torch.equal(a.mean, c.mean)
    assert a.mean.shape == (6, 5, 2)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    post.predict(x)  # the default (linearised) predictive leaves the model untouched too
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


class Fragile(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(3, 2)

    def forward(self, x):
        out = self.lin(x)
        if x.abs().max() > 100:
            raise RuntimeError("boom inside forward")
        return out


def test_model_bit_identical_after_exception_in_forward():
    model = Fragile().double()
    x = torch.randn(4, 3, dtype=torch.float64)
    post = lt.fit_laplace(model, [(x, torch.randn(4, 2, dtype=torch.float64))], progress=False)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    model.train()
    with pytest.raises(RuntimeError, match="boom"):
        post.predict(1000 * x, n_samples=4, method="mc")
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert model.training


def test_vmap_and_loop_paths_agree():
    model = nn.Sequential(nn.Linear(3, 5), nn.Tanh(), nn.Linear(5, 2)).double()
    x = torch.randn(7, 3, dtype=torch.float64)
    post = lt.fit_laplace(model, [(x, torch.randn(7, 2, dtype=torch.float64))], progress=False)
    params = post.sample_stacked(6, seed=0)
    vm = post.predict_with(x, params)
    loop = torch.stack([torch.func.functional_call(model, {k: v[t] for k, v in params.items()}, (x,))
                        for t in range(6)]).detach()
    torch.testing.assert_close(vm.mean, loop.mean(0))
    torch.testing.assert_close(vm.variance, loop.var(0))


def test_predict_loader_concatenates():
    model = nn.Linear(3, 2).double()
    x, y = torch.randn(10, 3, dtype=torch.float64), torch.randn(10, 2, dtype=torch.float64)
    loader = [(x[:4], y[:4]), (x[4:], y[4:])]
    post = lt.fit_laplace(model, loader, progress=False)
    pred, targets = post.predict_loader(loader, n_samples=8, seed=0, method="mc")
    whole = post.predict(x, n_samples=8, seed=0, method="mc")
    torch.testing.assert_close(pred.mean, whole.mean)
    assert torch.equal(targets, y)


def test_streamed_prediction_equals_the_stacked_one():
    """chunk_size draws and averages parameter sets a chunk at a time; the moments equal those of the
    same sets stacked at once (the pairwise update is exact)."""
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 2))
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(20, 3, generator=g), torch.randn(20, 2, generator=g)
    post = lt.fit_laplace(model, [(x, y)], progress=False)
    post.prior_precision = 0.5
    stream = post.predict(x, n_samples=11, seed=3, chunk_size=4, method="mc")
    chunks = list(post.sample_chunks(11, 4, seed=3))
    assert [next(iter(c.values())).shape[0] for c in chunks] == [4, 4, 3]
    stacked = {k: torch.cat([c[k] for c in chunks]) for k in chunks[0]}
    full = post.predict_with(x, stacked)
    torch.testing.assert_close(stream.mean, full.mean)
    torch.testing.assert_close(stream.variance, full.variance)
    loader = [(x[:10], y[:10]), (x[10:], y[10:])]
    pred, _ = post.predict_loader(loader, n_samples=11, seed=3, chunk_size=4, method="mc")
    torch.testing.assert_close(pred.variance, full.variance)


@pytest.mark.parametrize("structure", ["diag", "kfac", "lowrank", "full"])
@pytest.mark.parametrize("likelihood", ["gaussian", "heteroscedastic"])
def test_a_batch_of_no_sample_gives_every_moment_with_no_row(structure, likelihood):
    """Every predictive of an empty batch has the shapes and dtypes of the same call's first 0 rows on a batch."""
    torch.manual_seed(0)
    x, y = torch.randn(12, 3, dtype=torch.float64), torch.randn(12, 2, dtype=torch.float64)
    if likelihood == "gaussian":
        model, lik = nn.Sequential(nn.Linear(3, 5), nn.Tanh(), nn.Linear(5, 2)).double(), None
    else:
        model, lik = nn.Sequential(nn.Linear(3, 5), nn.Tanh(), nn.Linear(5, 4)).double(), \
            lt.HeteroscedasticGaussianLikelihood()
    post = lt.fit_laplace(model, [(x, y)], structure=structure, likelihood=lik, progress=False)
    calls = [dict(method="glm"), dict(method="glm", glm_variance="sampled", n_samples=4),
             dict(method="mc", n_samples=4)]
    for kwargs in calls:
        for covariance in (False, True):
            full = post.predict(x[:3], covariance=covariance, **kwargs)
            empty = post.predict(x[:0], covariance=covariance, **kwargs)
            for field in ("mean", "variance", "total_variance", "covariance", "total_covariance"):
                a, b = getattr(full, field), getattr(empty, field)
                assert (a is None) == (b is None), (kwargs, covariance, field)
                if a is not None:
                    assert b.shape == a[:0].shape and b.dtype == a.dtype, (kwargs, covariance, field, b.shape)
    assert post.sample_outputs(x[:0], 3).mean.shape == post.sample_outputs(x[:3], 3).mean[:, :0].shape
