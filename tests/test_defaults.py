"""The defaults (``structure="auto"``, ``fisher="auto"``, the GLM predictive, ``tune`` by the leave-one-out
likelihood or the evidence) on an LSTM + attention model with sequence outputs, small and large (low rank; full or
KFAC from a one-shot iterator)."""

import functools
import warnings

import pytest
import torch

import laplace_toolkit as lt
from laplace_toolkit.fit import AUTO_FULL_MAX_PARAMS
from tests.dense import per_sample_jacobians
from tests.models import RecurrentAttention


def _problem(h: int, seed: int = 0):
    torch.manual_seed(seed)
    model = RecurrentAttention(h=h).double()
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(24, 5, 3, generator=g, dtype=torch.float64)
    with torch.no_grad():
        y = model(x) + 0.1 * torch.randn(24, 5, 2, generator=g, dtype=torch.float64)
    return model, [(x[:8], y[:8]), (x[8:16], y[8:16])], [(x[16:], y[16:])]


@pytest.mark.filterwarnings("ignore:the training loader is a one-shot iterator")
@pytest.mark.parametrize("h,structure,fisher,one_shot", [(4, "lowrank", "exact", False), (4, "full", "exact", True),
                                                     (24, "lowrank", "exact", False), (24, "kfac", "mc", True)])
def test_defaults_on_a_recurrent_attention_sequence_model(h, structure, fisher, one_shot):
    model, train, val = _problem(h)
    P = sum(p.numel() for p in model.parameters())
    # "lowrank" from a loader it can read again; from a one-shot iterator "full" up to its limit, "kfac" above
    assert structure == ("lowrank" if not one_shot else "full" if P <= AUTO_FULL_MAX_PARAMS else "kfac")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    post = lt.fit_laplace(model, iter(train) if one_shot else train, progress=False)
    assert (post.structure, post.fisher, post.num_params) == (structure, fisher, P)
    for loader in (None, val):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            r = lt.tune(post, loader)
        assert (post.prior_precision, post.noise_scale) == (r.prior_precision, r.noise_scale)
        if loader is None:  # the leave-one-out likelihood where the posterior holds the rows, else the evidence
            assert r.objective == ("loo" if structure == "lowrank" else "evidence")
        # 29,378 KFAC parameters on 160 training outputs: the evidence takes the held-out error for noise
        interpolating = loader is None and structure == "kfac"
        assert any(issubclass(w.category, lt.InterpolationWarning) for w in caught) == interpolating
        if interpolating:
            assert r.noise_scale / post.residual_noise_scale() >= 10
    x = val[0][0]
    pred = post.predict(x)
    assert pred.mean.shape == pred.variance.shape == (8, 5, 2)
    torch.testing.assert_close(pred.total_variance - pred.variance, post.noise_variance.expand(8, 5, 2))
    # the default predictive is the linearised one: diag(J Σ Jᵀ) with dense Jacobians on a few samples
    J = per_sample_jacobians(model, post.names, x[:2])
    sd = {n: J.reshape(-1, J.shape[-1]).split([post.map_params[k].numel() for k in post.names], 1)[i]
          for i, n in enumerate(post.names)}
    jac = {n: sd[n].reshape(-1, *post.map_params[n].shape) for n in post.names}
    dense = sum(b.jacobian_variance({n: jac[n] for n in b.names}, post.curvature_scale(), post.prior_precision)
                for b in post.blocks).reshape(2, 5, 2)
    torch.testing.assert_close(pred.variance[:2], dense)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


@functools.lru_cache(maxsize=1)
def _interpolating_network(seed: int = 0, n: int = 24, width: int = 50):
    """1→50→50→1 ReLU (2,701 parameters) trained to interpolate 24 noisy points of sin x (noise std 0.1); 40
    validation and 400 test points from the same range."""
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)

    def data(m):
        x = torch.rand(m, 1, generator=g, dtype=torch.float64) * 6 - 3
        return x, torch.sin(x) + 0.1 * torch.randn(x.shape, generator=g, dtype=torch.float64)

    train, val, test = data(n), data(40), data(400)
    model = torch.nn.Sequential(torch.nn.Linear(1, width), torch.nn.ReLU(), torch.nn.Linear(width, width),
                                torch.nn.ReLU(), torch.nn.Linear(width, 1)).double()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(2000):
        opt.zero_grad()
        ((model(train[0]) - train[1]) ** 2).mean().backward()
        opt.step()
    return model, train, val, test


@pytest.mark.slow
@pytest.mark.parametrize("structure", ["kfac", "full"])
def test_tune_with_validation_does_not_collapse_when_the_map_interpolates(structure):
    """On an interpolating MAP, the evidence explains the held-out error as noise or keeps a prior too wide:
    ``tune(post, val, objective="evidence+nll")`` lands ≥ 0.5 nats above the best test NLL of a brute-force
    (τ, σ²) grid of the same posterior, while the default ``tune(post, val)`` comes within 0.1 of it."""
    from laplace_toolkit.tuning import ValidationEvaluator

    model, train, val, test = _interpolating_network()
    post = lt.fit_laplace(model, [train], structure=structure, progress=False)
    assert post.residual_noise_scale() < 0.5 * 0.1 ** 2  # the MAP interpolates: residual ≪ the true noise
    ev = ValidationEvaluator(post, [test])
    nll = lambda tau, s2: -ev.log_likelihood(post.scale, tau, s2) / len(test[0])  # noqa: E731
    grid = min(nll(10.0 ** a, 10.0 ** b) for a in range(-4, 7) for b in range(-6, 2))  # τ 1e-4…1e6, σ² 1e-6…10
    old = lt.tune(post, [val], objective="evidence+nll")
    assert nll(old.prior_precision, old.noise_scale) >= grid + 0.5
    new = lt.tune(post, [val])
    assert new.objective == "predictive"
    assert nll(new.prior_precision, new.noise_scale) <= grid + 0.1


@pytest.mark.parametrize("structure", ["kfac", "diag"])
def test_tune_without_validation_data_warns_when_the_map_interpolates(structure):
    """``tune(post)`` on the interpolating network warns (InterpolationWarning) with the ratio of the evidence's σ²
    to the training residual σ², computed here from the network's own residuals; a MAP that fits its data
    without interpolating (1→50→1 tanh on 120 noisy points) gets no warning. (The full posterior's evidence on
    this network keeps σ² at 4× the residual, γ ≈ 0.76·n, and fails by a prior too wide instead: no warning.)"""
    import re

    from laplace_toolkit.tuning import INTERPOLATION_RATIO

    model, train, _, _ = _interpolating_network()
    post = lt.fit_laplace(model, [train], structure=structure, progress=False)
    with pytest.warns(lt.InterpolationWarning) as record:
        r = lt.tune(post)
    with torch.no_grad():
        residual = float((model(train[0]) - train[1]).pow(2).mean())
    ratio = r.noise_scale / residual
    assert ratio >= INTERPOLATION_RATIO
    shown = float(re.search(r", ([0-9.e+]+)× the level", str(record[0].message)).group(1))
    assert shown == pytest.approx(ratio, rel=1e-2)

    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    x = torch.rand(120, 1, generator=g, dtype=torch.float64) * 8
    y = torch.sin(x) + 0.3 * torch.randn(x.shape, generator=g, dtype=torch.float64)
    smooth = torch.nn.Sequential(torch.nn.Linear(1, 50), torch.nn.Tanh(), torch.nn.Linear(50, 1)).double()
    opt = torch.optim.Adam(smooth.parameters(), lr=1e-2)
    for _ in range(1000):
        opt.zero_grad()
        ((smooth(x) - y) ** 2).mean().backward()
        opt.step()
    post = lt.fit_laplace(smooth, [(x, y)], structure=structure, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", lt.InterpolationWarning)
        r = lt.tune(post)
    assert r.noise_scale / post.residual_noise_scale() < INTERPOLATION_RATIO
