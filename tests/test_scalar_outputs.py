"""A regressor whose output is one number per sample, shaped ``[B]`` (``nn.Flatten(0)`` or ``.squeeze(-1)``
after the last layer) with targets ``[B]``: every structure, both tuning calls and both predictives give what the
same weights give with outputs and targets shaped ``[B, 1]`` (tested against dense oracles elsewhere)."""

import pytest
import torch
from torch import nn

import laplace_toolkit as lt


def _models(seed=0):
    """The same 2-12-1 tanh MLP twice (float64): outputs ``[B, 1]``, and ``[B]`` through ``nn.Flatten(0)``."""
    torch.manual_seed(seed)
    column = nn.Sequential(nn.Linear(2, 12), nn.Tanh(), nn.Linear(12, 1)).double()
    flat = nn.Sequential(*column, nn.Flatten(0))  # shares the modules, so the weights are the same tensors
    return column, flat


def _data(n, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 2, generator=g, dtype=torch.float64)
    y = torch.sin(2 * x[:, :1]) + 0.1 * torch.randn(n, 1, generator=g, dtype=torch.float64)
    return x, y


def _loaders(x, y, batch=8):
    column = [(x[i:i + batch], y[i:i + batch]) for i in range(0, len(x), batch)]
    return column, [(a, b[:, 0]) for a, b in column]


@pytest.mark.parametrize("structure", ["auto", "lowrank", "full", "kfac", "diag", "ekfac"])
def test_a_scalar_output_per_sample_is_a_column_of_one(structure):
    column, flat = _models()
    x, y = _data(40, 1)
    xv, yv = _data(16, 2)
    train_c, train_f = _loaders(x, y)
    val_c, val_f = _loaders(xv, yv)
    kw = dict(structure=structure, seed=3, progress=False)
    post_c = lt.fit_laplace(column, train_c, **kw)
    post_f = lt.fit_laplace(flat, train_f, **kw)
    assert post_f.structure == post_c.structure
    for tune_args in ((), (val_c,)):
        tuned_c = lt.tune(post_c, *tune_args, n_trials=4, seed=0)
        tuned_f = lt.tune(post_f, *((val_f,) if tune_args else ()), n_trials=4, seed=0)
        assert tuned_f.objective == tuned_c.objective
        torch.testing.assert_close(tuned_f.prior_precision, tuned_c.prior_precision)
        torch.testing.assert_close(tuned_f.noise_scale, tuned_c.noise_scale)
    xt, _ = _data(5, 3)
    for method in ("glm", "mc"):
        pc = post_c.predict(xt, method=method, n_samples=8, covariance=True)
        pf = post_f.predict(xt, method=method, n_samples=8, covariance=True)
        assert pf.mean.shape == (5,) and pf.covariance.shape == (5, 1, 1)
        torch.testing.assert_close(pf.mean, pc.mean[:, 0])
        torch.testing.assert_close(pf.variance, pc.variance[:, 0])
        torch.testing.assert_close(pf.total_variance, pc.total_variance[:, 0])
        torch.testing.assert_close(pf.covariance, pc.covariance)


def test_a_scalar_output_saves_and_loads(tmp_path):
    _, flat = _models()
    x, y = _data(40, 1)
    post = lt.fit_laplace(flat, _loaders(x, y)[1], progress=False)
    lt.tune(post)
    post.save(tmp_path / "post.pt")
    loaded = lt.load_posterior(tmp_path / "post.pt", flat)
    xt, _ = _data(5, 3)
    torch.testing.assert_close(loaded.predict(xt).total_variance, post.predict(xt).total_variance)
