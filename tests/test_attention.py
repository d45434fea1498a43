"""The unrolled ``nn.MultiheadAttention`` forward computes PyTorch's function, and its projections get
closed-form curvature equal to the dense reference."""

import pytest
import torch
from torch import nn

import laplace_toolkit as lt
from laplace_toolkit.curvature.taps import attach
from tests.dense import dense_fisher, flat


def _masks(kind, B, T):
    g = torch.Generator().manual_seed(3)
    if kind == "none":
        return {}
    if kind == "padding":
        pad = torch.zeros(B, T, dtype=torch.bool)
        pad[0, -2:] = True
        return {"key_padding_mask": pad}
    if kind == "bool":
        return {"attn_mask": torch.rand(T, T, generator=g) > 0.7}
    if kind == "float":
        return {"attn_mask": torch.randn(T, T, generator=g, dtype=torch.float64)}
    return {"is_causal": True, "attn_mask": torch.ones(T, T, dtype=torch.bool).triu(1)}


@pytest.mark.parametrize("batch_first", [True, False])
@pytest.mark.parametrize("masks", ["none", "padding", "bool", "float", "causal"])
@pytest.mark.parametrize("need_weights,average", [(False, True), (True, True), (True, False)])
def test_unrolled_attention_equals_pytorch(batch_first, masks, need_weights, average):
    torch.manual_seed(0)
    m = nn.MultiheadAttention(8, 2, batch_first=batch_first).double().eval()
    B, T = 3, 5
    x = torch.randn(B, T, 8, dtype=torch.float64)
    x = x if batch_first else x.transpose(0, 1)
    kw = dict(_masks(masks, B, T), need_weights=need_weights, average_attn_weights=average)
    ref_out, ref_w = m(x, x, x, **kw)
    with attach(m, {n for n, _ in m.named_parameters()}) as taps:
        taps.recording = True
        out, w = m(x, x, x, **kw)
        assert len(taps.taps) == 2 and all(t.inputs for t in taps.taps)
    torch.testing.assert_close(out, ref_out)
    if need_weights:
        torch.testing.assert_close(w, ref_w)
    else:
        assert w is None and ref_w is None
    assert "forward" not in m.__dict__  # PyTorch's forward is back


class SelfAttention(nn.Module):
    def __init__(self):
        super().__init__()
        self.attn = nn.MultiheadAttention(4, 2, batch_first=True)
        self.head = nn.Linear(4, 2)

    def forward(self, x):
        a, _ = self.attn(x, x, x, need_weights=False)
        return self.head(a)


@pytest.mark.parametrize("fisher", ["exact", "mc"])
def test_attention_diagonal_fisher_equals_dense(fisher):
    torch.manual_seed(0)
    model = SelfAttention().double()
    x, y = torch.randn(6, 3, 4, dtype=torch.float64), torch.randn(6, 3, 2, dtype=torch.float64)
    loader = [(x[:3], y[:3]), (x[3:], y[3:])]
    post = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(), structure="diag", fisher=fisher, seed=2,
                          noise_scale=1.0, progress=False)
    ref = torch.diagonal(dense_fisher(model, post.names, loader, 1.0, fisher, seed=2))
    torch.testing.assert_close(flat(post.fisher_diagonal(), post.names), ref)


def test_cross_attention_keeps_pytorch_forward_and_is_still_covered():
    class Cross(nn.Module):
        def __init__(self):
            super().__init__()
            self.attn = nn.MultiheadAttention(4, 2, batch_first=True)

        def forward(self, x):
            return self.attn(x, x.flip(1), x, need_weights=False)[0]

    torch.manual_seed(0)
    model = Cross().double()
    x, y = torch.randn(4, 3, 4, dtype=torch.float64), torch.randn(4, 3, 4, dtype=torch.float64)
    post = lt.fit_laplace(model, [(x, y)], likelihood=lt.GaussianLikelihood(), structure="diag", fisher="exact",
                          noise_scale=1.0, progress=False)
    ref = torch.diagonal(dense_fisher(model, post.names, [(x, y)], 1.0, "exact"))
    torch.testing.assert_close(flat(post.fisher_diagonal(), post.names), ref)
