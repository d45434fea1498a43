"""Posterior: marginal variances, sampling, N and τ, persistence and argument checks."""

import pytest
import torch
from models import RecurrentAttention, mlp
from torch import nn

import laplace_toolkit as lt


def _fit(model=None, n=12, **kw):
    torch.manual_seed(0)
    model = model or mlp()
    x = torch.randn(n, 3, dtype=torch.float64)
    y = torch.randn(n, 2, dtype=torch.float64)
    loader = [(x[i:i + 4], y[i:i + 4]) for i in range(0, n, 4)]
    kw.setdefault("progress", False)
    return lt.fit_laplace(model, loader, **kw), loader


def test_diag_variance_formula_and_defaults():
    post, _ = _fit(fisher="exact", structure="diag")
    assert post.scale == 12 and post.prior_precision == 1.0
    f = post.fisher_diagonal()
    post.scale, post.prior_precision = 3.5, 0.25
    c = 1.0 / post.noise_scale  # the stored Fisher is at unit precision; the learned noise rescales it
    for n, v in post.variance().items():
        torch.testing.assert_close(v, 1.0 / (3.5 * c * f[n] + 0.25))
    post.noise_scale = 0.2
    for n, v in post.variance().items():
        torch.testing.assert_close(v, 1.0 / (3.5 * 5.0 * f[n] + 0.25))


def test_diag_samples_have_the_posterior_moments():
    post, _ = _fit(fisher="exact")
    post.scale = 2.0
    s = post.sample_stacked(40000, seed=1)
    for n, v in post.variance().items():
        tol = 4 * v.max().sqrt().item() / 200 + 1e-3  # 4 standard errors of a mean of 40,000 draws
        torch.testing.assert_close(s[n].mean(0), post.map_params[n], atol=tol, rtol=0)
        torch.testing.assert_close(s[n].var(0), v, rtol=0.05, atol=1e-6)


def test_sample_is_reproducible_and_an_iterator():
    post, _ = _fit()
    a = list(post.sample(3, seed=7))
    b = list(post.sample(3, seed=7))
    c = list(post.sample(3, seed=8))
    assert len(a) == 3 and set(a[0]) == set(post.names)
    assert all(torch.equal(a[i][n], b[i][n]) for i in range(3) for n in post.names)
    assert not torch.equal(a[0]["0.weight"], c[0]["0.weight"])


@pytest.mark.parametrize("structure", ["diag", "kfac", "full", "lowrank"])
def test_save_load_round_trip(tmp_path, structure):
    """Everything a posterior answers survives a save and a load beside a fresh model instance: the
    hyperparameters, the likelihood's vector precision, the noise, the evidence, both predictives."""
    post, loader = _fit(structure=structure, likelihood=lt.GaussianLikelihood([2.0, 0.5]))
    post.scale, post.prior_precision, post.noise_scale = 5.0, 2.0, 0.3
    path = tmp_path / "post.pt"
    post.save(path)
    fresh = mlp()
    fresh.load_state_dict(post.model.state_dict())
    back = lt.load_posterior(path, fresh)
    assert (back.scale, back.prior_precision, back.noise_scale, back.structure, back.fisher) == \
        (5.0, 2.0, 0.3, structure, post.fisher)
    x = loader[0][0]
    torch.testing.assert_close(back.likelihood.precision_like(x[:, :2]), post.likelihood.precision_like(x[:, :2]))
    torch.testing.assert_close(back.noise_variance, post.noise_variance, rtol=0, atol=0)
    torch.testing.assert_close(back.residual_variance, post.residual_variance, rtol=0, atol=0)
    assert back.log_evidence() == post.log_evidence()
    for n in post.names:
        torch.testing.assert_close(back.variance()[n], post.variance()[n], rtol=0, atol=0)
    for method in ("mc", "glm"):
        a, b = back.predict(x, seed=3, method=method), post.predict(x, seed=3, method=method)
        torch.testing.assert_close(a.mean, b.mean)
        torch.testing.assert_close(a.total_variance, b.total_variance)


def test_load_refuses_other_model(tmp_path):
    post, _ = _fit()
    path = tmp_path / "post.pt"
    post.save(path)
    with pytest.raises(ValueError, match=r"'0\.weight'.*shape"):
        lt.load_posterior(path, mlp(h=7))
    other = nn.Sequential(nn.Linear(3, 6)).double()
    with pytest.raises(ValueError, match=r"'2\.weight'.*lacks"):
        lt.load_posterior(path, other)


def test_bad_arguments_fail_clearly():
    model = mlp()
    x, y = torch.randn(4, 3, dtype=torch.float64), torch.randn(4, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="structure='banded'"):
        lt.fit_laplace(model, [(x, y)], structure="banded")
    with pytest.raises(ValueError, match="fisher='ggn'"):
        lt.fit_laplace(model, [(x, y)], fisher="ggn")
    with pytest.raises(ValueError, match="no batch"):
        lt.fit_laplace(model, [], progress=False)
    with pytest.raises(ValueError, match=r"shape \(4, 3\).*\(4, 2\)"):
        lt.fit_laplace(model, [(x, torch.randn(4, 3, dtype=torch.float64))], progress=False)

    class PairOutput(nn.Module):  # returns (prediction, extra), as some models do
        def __init__(self):
            super().__init__()
            self.net = mlp()

        def forward(self, inputs):
            return self.net(inputs), None

    for structure in ("auto", "lowrank", "full", "kfac", "diag"):
        with pytest.raises(TypeError, match="must return one tensor, got tuple"):
            lt.fit_laplace(PairOutput(), [(x, y)], structure=structure, progress=False)

    # a count of parameter sets that is not a whole number ≥ 1 fails when the call is made, before any iteration
    post = lt.fit_laplace(model, [(x, y)], progress=False)
    for n in (-1, 0, 2.5, True):
        with pytest.raises(ValueError, match="number of samples must be a whole number at least 1"):
            post.sample(n)
        with pytest.raises(ValueError, match="number of samples must be a whole number at least 1"):
            post.sample_chunks(n, 2)
        with pytest.raises(ValueError, match="chunk_size must be a whole number at least 1"):
            post.sample_chunks(4, n)
        with pytest.raises(ValueError, match="number of samples must be a whole number at least 1"):
            post.predict(x, method="mc", n_samples=n)
        with pytest.raises(ValueError, match="chunk_size must be a whole number at least 1"):
            post.predict(x, method="mc", n_samples=4, chunk_size=n)
    assert len(list(post.sample(3.0))) == 3 and sum(len(s["0.weight"]) for s in post.sample_chunks(5, 2)) == 5
    bad = x.clone()
    bad[1, 1] = float("nan")
    with pytest.raises(ValueError, match="inputs of batch 0 contain NaN"):
        lt.fit_laplace(model, [(bad, y)], progress=False)
    bad_y = y.clone()
    bad_y[0, 0] = float("inf")
    with pytest.raises(ValueError, match="targets of batch 0"):
        lt.fit_laplace(model, [(x, bad_y)], progress=False)
    with pytest.raises(ValueError, match="mc_samples"):
        lt.fit_laplace(model, [(x, y)], mc_samples=0)
    with pytest.raises(ValueError, match="matches no trainable parameter"):
        lt.fit_laplace(model, [(x, y)], subset="encoder")
    post = lt.fit_laplace(model, [(x, y)], progress=False)
    with pytest.raises(ValueError, match="scale"):
        post.scale = -1.0
    with pytest.raises(ValueError, match="prior_precision"):
        post.prior_precision = 0.0
    with pytest.raises(ValueError, match="positive"):
        lt.GaussianLikelihood([1.0, -2.0])
    with pytest.raises(ValueError, match="3 precisions"):
        lt.fit_laplace(model, [(x, y)], likelihood=lt.GaussianLikelihood([1.0, 1.0, 1.0]),
                       progress=False)


def test_fit_leaves_model_bit_identical_and_in_its_mode():
    model = RecurrentAttention().double()
    model.train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    x, y = torch.randn(4, 5, 3, dtype=torch.float64), torch.randn(4, 5, 2, dtype=torch.float64)
    lt.fit_laplace(model, [(x, y)], progress=False)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert all(m.training for m in model.modules())
    assert "forward" not in model.lstm.__dict__
    assert not model.lstm._forward_hooks and not model.head._forward_hooks


def test_a_failed_save_leaves_the_previous_file_intact(tmp_path, monkeypatch):
    post, _ = _fit(structure="diag")
    path = tmp_path / "post.pt"
    post.save(path)
    good = path.read_bytes()
    real_save = torch.save

    def dies_midway(obj, f, *a, **k):
        f.write(b"PK\x03\x04 partial")  # a zip header and then the disk is full
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", dies_midway)
    post.prior_precision = 123.0
    with pytest.raises(OSError, match="No space"):
        post.save(path)
    monkeypatch.setattr(torch, "save", real_save)
    assert path.read_bytes() == good and [p.name for p in tmp_path.iterdir()] == ["post.pt"]
    assert lt.load_posterior(path, post.model).prior_precision == 1.0


def test_a_save_into_a_missing_folder_names_the_folder_and_writes_nothing(tmp_path):
    post, _ = _fit(structure="diag")
    with pytest.raises(FileNotFoundError, match=f"the folder {tmp_path / 'nope'} does not exist"):
        post.save(tmp_path / "nope" / "post.pt")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        x, y = torch.randn(4, 3, dtype=torch.float64), torch.randn(4, 2, dtype=torch.float64)
        lt.fit_ensemble([post.model], [(x, y)], tune=False, progress=False).save(tmp_path / "nope" / "ensemble.pt")
    assert list(tmp_path.iterdir()) == []


def test_unreadable_files_raise_one_value_error_naming_the_path(tmp_path):
    post, _ = _fit(structure="diag")
    path = tmp_path / "post.pt"
    post.save(path)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(ValueError, match=r"truncated\.pt is not readable as a laplace_toolkit posterior"):
        lt.load_posterior(truncated, post.model)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ValueError, match=r"other\.pt holds no laplace_toolkit posterior"):
        lt.load_posterior(other, post.model)
    state = torch.load(path, weights_only=True)
    state["format_version"] = 99
    newer = tmp_path / "newer.pt"
    torch.save(state, newer)
    with pytest.raises(ValueError, match=r"newer\.pt is posterior format 99.*newer release"):
        lt.load_posterior(newer, post.model)
    text = tmp_path / "notes.pt"
    text.write_text("not a torch file at all")
    with pytest.raises(ValueError, match=r"notes\.pt is not readable"):
        lt.load_posterior(text, post.model)
