"""The tensors a posterior reads from the model (parameters outside its subset, buffers): a prediction after one of
them changed fails, naming it; the same values written again, or the state restored, predict exactly as before."""

import pytest
import torch
from torch import nn

import laplace_toolkit as lt


def _data(seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(48, 3, generator=g, dtype=torch.float64)
    y = x.sum(1, keepdim=True) + 0.1 * torch.randn(48, 1, generator=g, dtype=torch.float64)
    return x, [(x[i:i + 16], y[i:i + 16]) for i in range(0, 48, 16)]


def _mlp(batchnorm=False):
    torch.manual_seed(0)
    layers = [nn.Linear(3, 8)] + ([nn.BatchNorm1d(8)] if batchnorm else []) + [nn.Tanh(), nn.Linear(8, 1)]
    return nn.Sequential(*layers).double().eval()


def _predictions(post, x):
    return [post.predict(x[:5]).variance, post.predict(x[:5], method="mc", n_samples=4).mean,
            post.sample_outputs(x[:5], n_samples=3).mean]


@pytest.mark.parametrize("structure", ["lowrank", "kfac", "diag"])
def test_a_parameter_outside_the_subset_changed_fails_and_restored_predicts_as_before(structure):
    x, loader = _data()
    model = _mlp()
    post = lt.fit_laplace(model, loader, subset="2", structure=structure, progress=False)
    before = _predictions(post, x)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    with torch.no_grad():
        model[0].weight[0, 0] += 1e-3  # one weight of the layer the posterior does not hold
    calls = [lambda: post.predict(x[:5]), lambda: post.predict(x[:5], method="mc", n_samples=4),
             lambda: post.sample_outputs(x[:5], n_samples=3), lambda: lt.tune(post, loader[:1]),
             lambda: post.predict_with(x[:5], post.sample_stacked(2))]
    for call in calls:
        with pytest.raises(ValueError, match=r"'0\.weight' \(parameter outside the posterior's subset"):
            call()
    model.load_state_dict(state)
    for a, b in zip(before, _predictions(post, x)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert lt.tune(post, loader[:1]).objective in ("evidence+nll", "predictive")


def test_a_buffer_changed_fails_and_the_same_values_written_again_pass():
    x, loader = _data()
    model = _mlp(batchnorm=True)
    post = lt.fit_laplace(model, loader, progress=False)
    before = post.predict(x[:5]).variance
    state = {k: v.clone() for k, v in model.state_dict().items()}
    model.train()
    model(x)  # BatchNorm updates its running statistics in training mode
    model.eval()
    with pytest.raises(ValueError, match=r"'1\.(running_mean|running_var|num_batches_tracked)' \(buffer"):
        post.predict(x[:5])
    model.load_state_dict(state)  # an in-place write of the recorded values
    torch.testing.assert_close(post.predict(x[:5]).variance, before, rtol=0, atol=0)
    model[1].running_mean = model[1].running_mean.clone()  # another tensor with the same values
    torch.testing.assert_close(post.predict(x[:5]).variance, before, rtol=0, atol=0)


def test_the_posterior_s_own_parameters_may_change_and_predictions_stay_at_the_map():
    """Changing the Bayesian parameters themselves is allowed: every prediction is at the stored θ_MAP."""
    x, loader = _data()
    model = _mlp()
    post = lt.fit_laplace(model, loader, progress=False)
    before = post.predict(x[:5])
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.5)
    after = post.predict(x[:5])
    torch.testing.assert_close(after.mean, before.mean, rtol=0, atol=0)
    torch.testing.assert_close(after.variance, before.variance, rtol=0, atol=0)


def test_a_loaded_posterior_checks_the_model_it_was_loaded_into(tmp_path):
    x, loader = _data()
    model = _mlp()
    post = lt.fit_laplace(model, loader, subset="2", progress=False)
    post.save(tmp_path / "p.pt")
    loaded = lt.load_posterior(tmp_path / "p.pt", model)
    torch.testing.assert_close(loaded.predict(x[:5]).variance, post.predict(x[:5]).variance)
    with torch.no_grad():
        model[0].bias.mul_(2.0)
    with pytest.raises(ValueError, match=r"'0\.bias'"):
        loaded.predict(x[:5])
