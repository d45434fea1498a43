"""Predictions at the posterior's θ_MAP whatever the model holds; ``load_posterior`` refuses a model without that
MAP (or loads it on request); ``tune`` refuses non-finite validation data and leaves the posterior unchanged."""

import math

import pytest
import torch
from torch import nn

import laplace_toolkit as lt


def _toy(seed=0):
    """A 3→16→2 network fitted to a smooth function (the toy of issue 24)."""
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(3, 16), nn.Tanh(), nn.Linear(16, 2)).double()
    x = torch.randn(64, 3, dtype=torch.float64)
    y = torch.stack([torch.sin(x[:, 0]) + x[:, 1], x[:, 2] ** 2], 1) + 0.1 * torch.randn(64, 2, dtype=torch.float64)
    opt = torch.optim.Adam(model.parameters(), lr=0.02)
    for _ in range(150):
        opt.zero_grad()
        ((model(x) - y) ** 2).mean().backward()
        opt.step()
    return model, [(x[:32], y[:32]), (x[32:], y[32:])], x


def _reinitialise(model):
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn_like(p))


@pytest.mark.parametrize("structure", ["kfac", "full", "diag", "lowrank"])
def test_both_predictives_use_the_stored_map_after_the_model_changed(structure):
    model, train, x = _toy()
    post = lt.fit_laplace(model, train, structure=structure, progress=False)
    glm, mc = post.predict(x), post.predict(x, method="mc", n_samples=200, seed=1)
    _reinitialise(model)
    changed = {k: v.clone() for k, v in model.state_dict().items()}
    glm_after, mc_after = post.predict(x), post.predict(x, method="mc", n_samples=200, seed=1)
    torch.testing.assert_close(glm_after.mean, glm.mean)
    torch.testing.assert_close(glm_after.total_variance, glm.total_variance)
    torch.testing.assert_close(mc_after.mean, mc.mean)
    assert all(torch.equal(changed[k], v) for k, v in model.state_dict().items())  # the model is not written to


def test_load_posterior_refuses_a_model_without_the_map_and_loads_it_on_request(tmp_path):
    model, train, x = _toy()
    post = lt.fit_laplace(model, train, progress=False)
    post.save(tmp_path / "p.pt")
    fresh, _, _ = _toy(seed=1)
    with torch.no_grad():
        fresh[0].weight.add_(10.0)  # the largest difference is in 0.weight
    with pytest.raises(ValueError, match=r"parameter '0\.weight' differs by up to"):
        lt.load_posterior(tmp_path / "p.pt", fresh)
    back = lt.load_posterior(tmp_path / "p.pt", fresh, load_map=True)
    assert all(torch.equal(a, b) for a, b in zip(fresh.parameters(), model.parameters()))
    torch.testing.assert_close(back.predict(x).total_variance, post.predict(x).total_variance, rtol=0, atol=0)
    torch.testing.assert_close(fresh(x), model(x), rtol=0, atol=0)


@pytest.mark.parametrize("objective", ["evidence+nll", "nll"])
@pytest.mark.parametrize("where", ["targets", "inputs"])
def test_tune_refuses_non_finite_validation_data_and_keeps_the_posterior(objective, where):
    model, train, x = _toy()
    post = lt.fit_laplace(model, train, progress=False)
    post.prior_precision = 3.0
    before = (post.scale, post.prior_precision, post.noise_scale)
    xv, yv = x[:8].clone(), model(x[:8]).detach()
    (yv if where == "targets" else xv)[2, 1] = math.nan
    with pytest.raises(ValueError, match=f"validation {where} of batch 1 contain NaN or inf"):
        lt.tune(post, [(x[8:12], torch.zeros(4, 2, dtype=torch.float64)), (xv, yv)], objective=objective,
                n_trials=3, progress=False)
    assert (post.scale, post.prior_precision, post.noise_scale) == before
