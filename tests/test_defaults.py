"""The defaults (``structure="auto"``, ``fisher="auto"``, the GLM predictive, ``tune`` by the evidence) on an
LSTM + attention model with sequence outputs, small (dense posterior) and large (KFAC)."""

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


@pytest.mark.parametrize("h,structure,fisher", [(4, "full", "exact"), (24, "kfac", "mc")])
def test_defaults_on_a_recurrent_attention_sequence_model(h, structure, fisher):
    model, train, val = _problem(h)
    P = sum(p.numel() for p in model.parameters())
    assert (P <= AUTO_FULL_MAX_PARAMS) == (structure == "full")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    post = lt.fit_laplace(model, train, progress=False)
    assert (post.structure, post.fisher, post.num_params) == (structure, fisher, P)
    for loader in (None, val):
        r = lt.tune(post, loader)
        assert (post.prior_precision, post.noise_scale) == (r.prior_precision, r.noise_scale)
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
