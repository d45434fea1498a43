"""The built-in layer rules against brute force: the Kronecker factors of LSTM, GRU and attention projections
from PyTorch's own (fused) layers and plain autograd, and every rule's closed forms against the interface's
defaults computed from its per-sample gradients."""

import pytest
import torch
from dense import backward_vectors
from models import ConvBN, DictTupleModel, RecurrentAttention
from torch import nn
from torch.func import functional_call

import laplace_toolkit as lt
from laplace_toolkit.curvature.blocks import KroneckerBlock
from laplace_toolkit.curvature.taps import attach

PREC = torch.tensor([2.0, 0.5], dtype=torch.float64)


class RNNHead(nn.Module):
    """One-layer LSTM / GRU (batch first) and a linear head at every step: ``[B, T, 3] → [B, T, 2]``."""

    def __init__(self, cell):
        super().__init__()
        self.rnn = cell(3, 4, batch_first=True)
        self.head = nn.Linear(4, 2)

    def forward(self, x):
        return self.head(self.rnn(x)[0])


class AttentionHead(nn.Module):
    """Self-attention (batch first) and a linear head at every position: ``[B, T, 4] → [B, T, 2]``."""

    def __init__(self):
        super().__init__()
        self.attn = nn.MultiheadAttention(4, 2, batch_first=True)
        self.head = nn.Linear(4, 2)

    def forward(self, x):
        return self.head(self.attn(x, x, x, need_weights=False)[0])


def _with_one(a):
    return torch.cat([a, torch.ones(*a.shape[:-1], 1, dtype=a.dtype)], -1)


def _factors(loader, fisher, per_batch):
    """``A = Σ ã ãᵀ / S / N`` and ``G = Σ_k w_k Σ g gᵀ / N`` per linear map, from ``per_batch(x, y, gen)``, which
    yields ``(key, a [B, S, in], [(w_k, g_k [B, S, out])])`` by brute force."""
    gen = torch.Generator().manual_seed(3)
    A, G, N = {}, {}, 0
    for x, y in loader:
        for key, a, gs in per_batch(x, y, gen):
            a = _with_one(a)
            A[key] = A.get(key, 0) + torch.einsum("bsi,bsj->ij", a, a) / a.shape[1]
            G[key] = G.get(key, 0) + sum(w * torch.einsum("bso,bsp->op", g, g) for w, g in gs)
        N += x.shape[0]
    return {k: (A[k] / N, G[k] / N) for k in A}


def _recurrent_batch(model, fisher):
    """PyTorch's fused layer run one step at a time, each bias shifted by a zero δ_t per sample and step:
    ``∂(vᵀf)/∂δ_ih,t`` is the gradient w.r.t. ``W_ih x_t + b_ih``, ``∂/∂δ_hh,t`` w.r.t. ``W_hh h_{t-1} + b_hh``."""
    rnn = model.rnn
    lstm = isinstance(rnn, nn.LSTM)
    params = {n: p.detach() for n, p in rnn.named_parameters()}

    def per_batch(x, y, gen):
        B, T, _ = x.shape
        d_ih = torch.zeros(B, T, params["bias_ih_l0"].numel(), dtype=x.dtype, requires_grad=True)
        d_hh = torch.zeros_like(d_ih, requires_grad=True)
        outs, prev = [], []
        for n in range(B):
            h = torch.zeros(1, 1, rnn.hidden_size, dtype=x.dtype)
            state = (h, h) if lstm else h
            for t in range(T):
                prev.append(h.reshape(-1))
                p = dict(params, bias_ih_l0=params["bias_ih_l0"] + d_ih[n, t],
                         bias_hh_l0=params["bias_hh_l0"] + d_hh[n, t])
                out, state = functional_call(rnn, p, (x[n:n + 1, t:t + 1], state))
                h = state[0] if lstm else state
                outs.append(out[0, 0])
        f = model.head(torch.stack(outs).reshape(B, T, -1))
        vs, ws = backward_vectors(f.detach(), y, PREC, fisher, 2, gen)
        g_ih, g_hh = [], []
        for v, w in zip(vs, ws):
            gi, gh = torch.autograd.grad(f, (d_ih, d_hh), v, retain_graph=True)
            g_ih.append((w, gi))
            g_hh.append((w, gh))
        h_prev = torch.stack(prev).reshape(B, T, -1)
        return [("rnn.weight_ih_l0", x, g_ih), ("rnn.weight_hh_l0", h_prev, g_hh)]
    return per_batch


def _attention_batch(model, fisher):
    """PyTorch's own attention with query, key and value as three tensors: ``∂/∂x_q = g_q W_q`` per position, so
    ``g_q = (∂/∂x_q) W_q⁻¹`` (likewise k, v); the out-projection's input ``ctx = (y − b_o) W_o⁻ᵀ``."""
    attn = model.attn
    E = attn.embed_dim
    W_q, W_k, W_v = attn.in_proj_weight.detach().split(E)
    W_o, b_o = attn.out_proj.weight.detach(), attn.out_proj.bias.detach()

    def per_batch(x, y, gen):
        q, k, v = (x.clone().requires_grad_() for _ in range(3))
        out = attn(q, k, v, need_weights=False)[0]
        f = model.head(out)
        ctx = (out.detach() - b_o) @ torch.linalg.inv(W_o.T)
        vs, ws = backward_vectors(f.detach(), y, PREC, fisher, 2, gen)
        g_in, g_out = [], []
        for vec, w in zip(vs, ws):
            dq, dk, dv, dy = torch.autograd.grad(f, (q, k, v, out), vec, retain_graph=True)
            g_in.append((w, torch.cat([dq @ torch.linalg.inv(W_q), dk @ torch.linalg.inv(W_k),
                                       dv @ torch.linalg.inv(W_v)], -1)))
            g_out.append((w, dy))
        return [("attn.in_proj", x, g_in), ("attn.out_proj", ctx, g_out)]
    return per_batch


@pytest.mark.parametrize("kind", ["lstm", "gru", "attention"])
@pytest.mark.parametrize("fisher", ["exact", "mc", "empirical"])
def test_kronecker_factors_of_recurrent_and_attention_projections_equal_brute_force(kind, fisher):
    torch.manual_seed(0)
    model = (RNNHead(nn.LSTM) if kind == "lstm" else RNNHead(nn.GRU) if kind == "gru" else AttentionHead()).double()
    model.eval()
    g = torch.Generator().manual_seed(1)
    d_in = 4 if kind == "attention" else 3
    x = torch.randn(7, 3, d_in, generator=g, dtype=torch.float64)
    y = torch.randn(7, 3, 2, generator=g, dtype=torch.float64)
    loader = [(x[:4], y[:4]), (x[4:], y[4:])]
    post = lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(PREC), structure="kfac", fisher=fisher,
                          mc_samples=2, seed=3, noise_scale=1.0, progress=False)
    blocks = {b.label: b for b in post.blocks if isinstance(b, KroneckerBlock)}
    per_batch = _attention_batch(model, fisher) if kind == "attention" else _recurrent_batch(model, fisher)
    expected = _factors(loader, fisher, per_batch)
    assert set(expected) <= set(blocks)
    for key, (A, G) in expected.items():
        torch.testing.assert_close(blocks[key].A, A, msg=f"A of {key}")
        torch.testing.assert_close(blocks[key].G, G, msg=f"G of {key}")


def _recorded(model, x):
    """Every tap of ``model`` after one forward and a batched backward over 3 random vectors."""
    names = {n for n, _ in model.named_parameters()}
    with attach(model, names) as taps:
        out = taps.forward(model, x)
        vectors = torch.randn(3, *out.shape, generator=torch.Generator().manual_seed(4), dtype=out.dtype)
        taps.backward(out, vectors)
        yield from [(t, t.input(), t.output_grads()) for t in taps.taps if t.inputs]


def _models():
    g = torch.Generator().manual_seed(2)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    torch.manual_seed(0)
    yield "conv", ConvBN().double().eval(), r(5, 2, 8, 8)
    yield "lstm_mha", RecurrentAttention().double().eval(), r(5, 4, 3)
    idx = torch.tensor([[1, 2], [0, 3], [4, 4], [2, 0], [1, 1]])  # row 0 is the padding row
    yield "embedding", DictTupleModel().double().eval(), (r(5, 4), idx)


@pytest.mark.parametrize("kind", ["conv", "lstm_mha", "embedding"])
def test_every_built_in_closed_form_equals_the_default_from_its_per_sample_gradients(kind):
    """``add_squared_gradients``, ``jacobian_piece`` and ``jacobian_covariance_piece`` of each built-in rule
    (linear with and without shared positions, conv, norms, embedding with a padding row) against
    :class:`lt.LayerRule`'s defaults."""
    model, x = next((m, x) for k, m, x in _models() if k == kind)
    seen = set()
    ws = [0.5, 1.0, 2.0]
    for tap, a, g in _recorded(model, x):
        seen.add(type(tap.rule).__name__)
        shapes = {r: model.get_parameter(n).shape for r, n in tap.names.items()}
        fast = {r: torch.zeros(s, dtype=torch.float64) for r, s in shapes.items()}
        slow = {r: torch.zeros(s, dtype=torch.float64) for r, s in shapes.items()}
        tap.rule.add_squared_gradients(tap.module, a, g, ws, fast)
        lt.LayerRule.add_squared_gradients(tap.rule, tap.module, a, g, ws, slow)
        for r in shapes:
            torch.testing.assert_close(fast[r], slow[r], msg=f"{tap.label} {r}")
        variances = {r: torch.rand(s, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
                     for r, s in shapes.items()}
        got = tap.rule.jacobian_piece(tap.module, a, g, tuple(shapes))(variances)
        ref = lt.LayerRule.jacobian_piece(tap.rule, tap.module, a, g, tuple(shapes))(variances)
        torch.testing.assert_close(got, ref, msg=tap.label)
        cov = tap.rule.jacobian_covariance_piece(tap.module, a, g, tuple(shapes))(variances)  # [B, K, K]
        cov_ref = lt.LayerRule.jacobian_covariance_piece(tap.rule, tap.module, a, g, tuple(shapes))(variances)
        torch.testing.assert_close(cov, cov_ref, msg=tap.label)
        torch.testing.assert_close(torch.diagonal(cov, dim1=1, dim2=2), got.T, msg=tap.label)
    expected = {"conv": {"Conv2dRule", "NormRule", "LinearRule"}, "lstm_mha": {"LinearRule", "NormRule"},
                "embedding": {"EmbeddingRule", "LinearRule"}}[kind]
    assert seen == expected
