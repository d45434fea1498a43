"""A user's layer registered through the public API only (``lt.register_layer``) gets closed-form curvature:
its diagonal, Kronecker and full Fisher equal the dense brute force for every Fisher type, and its GLM
variance the dense-Jacobian one. Nothing in laplace_toolkit/ knows these layers."""

import pytest
import torch
from dense import backward_vectors, dense_fisher, dense_posterior_covariance, flat, kron_as_dense, per_sample_jacobians
from torch import nn

import laplace_toolkit as lt
from laplace_toolkit.curvature.blocks import DiagonalBlock, FullBlock, KroneckerBlock


class ScaledLinear(nn.Module):
    """``y = s·(x Wᵀ) + b`` with a fixed scale ``s``: its own forward, no ``nn.Linear`` inside."""

    def __init__(self, d_in: int, d_out: int, scale: float):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(d_out, d_in, dtype=torch.float64) / d_in ** 0.5)
        self.bias = nn.Parameter(0.3 * torch.randn(d_out, dtype=torch.float64))
        self.scale = scale

    def forward(self, x):
        return self.scale * (x @ self.weight.T) + self.bias


class FastScaledLinear(ScaledLinear):
    """The same layer, registered by reusing the built-in linear kernels (only ``record`` is new)."""


class ScaledLinearRule(lt.LayerRule):
    """Written from scratch: what to record and the per-sample gradients; the rest are the defaults."""

    kronecker = True  # y = W a + b in the recorded a = s·x: Kronecker factors from a and the output gradients

    def __init__(self):
        self.calls = {"record": 0, "per_sample_gradients": 0}

    def record(self, module, args, output):
        self.calls["record"] += 1
        x = args[0]
        return module.scale * x.reshape(x.shape[0], -1, x.shape[-1]), lambda g: g.reshape(g.shape[0], -1, g.shape[-1])

    def per_sample_gradients(self, module, a, g):
        self.calls["per_sample_gradients"] += 1
        return {"weight": torch.einsum("kbso,bsi->kboi", g, a), "bias": g.sum(2)}


class FastScaledLinearRule(lt.LinearRule):
    def __init__(self):
        self.calls = {"record": 0}

    def record(self, module, args, output):
        self.calls["record"] += 1
        a, to_positions = super().record(module, args, output)
        return module.scale * a, to_positions


RULES = {ScaledLinear: ScaledLinearRule(), FastScaledLinear: FastScaledLinearRule()}
for layer_type, rule in RULES.items():
    lt.register_layer(layer_type, rule)


def _problem(layer, n=9, positions=0, seed=0):
    """Two custom layers around a tanh; inputs ``[n, 3]`` or ``[n, positions, 3]`` (weights shared over positions)."""
    torch.manual_seed(seed)
    model = nn.Sequential(layer(3, 4, 0.7), nn.Tanh(), layer(4, 2, -1.3))
    g = torch.Generator().manual_seed(seed + 1)
    shape = (n, positions) if positions else (n,)
    x = torch.randn(*shape, 3, generator=g, dtype=torch.float64)
    y = torch.randn(*shape, 2, generator=g, dtype=torch.float64)
    return model, [(x[i:i + 4], y[i:i + 4]) for i in range(0, n, 4)], x


PREC = torch.tensor([2.0, 0.5], dtype=torch.float64)


def _fit(model, loader, structure, fisher):
    return lt.fit_laplace(model, loader, likelihood=lt.GaussianLikelihood(PREC), structure=structure, fisher=fisher,
                          mc_samples=2, seed=3, noise_scale=1.0, progress=False)


@pytest.mark.parametrize("layer", [ScaledLinear, FastScaledLinear])
@pytest.mark.parametrize("positions", [0, 3])
@pytest.mark.parametrize("fisher", ["exact", "mc", "empirical"])
def test_custom_layer_diagonal_equals_dense(layer, positions, fisher):
    model, loader, _ = _problem(layer, positions=positions)
    before = dict(RULES[layer].calls)
    post = _fit(model, loader, "diag", fisher)
    assert all(RULES[layer].calls[k] > before[k] for k in before)  # the rule answered, not the fallback
    ref = torch.diagonal(dense_fisher(model, post.names, loader, PREC, fisher, mc_samples=2, seed=3))
    torch.testing.assert_close(flat(post.fisher_diagonal(), post.names), ref, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("layer", [ScaledLinear, FastScaledLinear])
@pytest.mark.parametrize("fisher", ["exact", "mc", "empirical"])
def test_custom_layer_kfac_equals_the_dense_fisher_for_one_sample(layer, fisher):
    """With one sample (and one position) each layer's gradient is ``g ãᵀ``, so ``G ⊗ A`` is the dense block."""
    model, _, _ = _problem(layer)
    g = torch.Generator().manual_seed(5)
    x, y = (torch.randn(1, d, generator=g, dtype=torch.float64) for d in (3, 2))
    loader = [(x, y)]
    post = _fit(model, loader, "kfac", fisher)
    kron = [b for b in post.blocks if isinstance(b, KroneckerBlock)]
    assert len(kron) == 2 and not any(isinstance(b, DiagonalBlock) for b in post.blocks)
    F = dense_fisher(model, post.names, loader, PREC, fisher, mc_samples=2, seed=3)
    sizes = {n: p.numel() for n, p in model.named_parameters()}
    for b in kron:
        own = [i for i, n in enumerate(post.names) if n in b.names]
        cols = torch.cat([torch.arange(sum(sizes[m] for m in post.names[:i]),
                                       sum(sizes[m] for m in post.names[:i + 1])) for i in own])
        got = kron_as_dense(b, post.names, sizes)[cols[:, None], cols[None, :]]
        torch.testing.assert_close(got, F[cols[:, None], cols[None, :]], rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("layer", [ScaledLinear, FastScaledLinear])
@pytest.mark.parametrize("fisher", ["exact", "mc", "empirical"])
def test_custom_layer_kronecker_factors_over_samples_and_positions_equal_brute_force(layer, fisher):
    """Many samples, weights shared over 3 positions: ``A = Σ ã ãᵀ / S / N`` from the layer's scaled inputs and
    ``G = Σ_k w_k Σ g gᵀ / N`` from output gradients by plain autograd with the estimator's vectors."""
    model, loader, _ = _problem(layer, positions=3)
    post = _fit(model, loader, "kfac", fisher)
    blocks = {b.weight: b for b in post.blocks if isinstance(b, KroneckerBlock)}
    gen = torch.Generator().manual_seed(3)
    A = {i: 0.0 for i in (0, 2)}
    G = {i: 0.0 for i in (0, 2)}
    N = 0
    for x, y in loader:
        acts = {0: x}
        h = model[0](x)
        acts[2] = model[1](h)
        outs = {0: h, 2: model[2](acts[2])}
        f = outs[2]
        vs, ws = backward_vectors(f.detach(), y, PREC, fisher, 2, gen)
        for i in (0, 2):
            layer_mod = model[i]
            a = torch.cat([layer_mod.scale * acts[i], torch.ones(*acts[i].shape[:-1], 1, dtype=f.dtype)], -1)
            A[i] = A[i] + torch.einsum("bsi,bsj->ij", a, a) / 3
            for v, w in zip(vs, ws):
                g, = torch.autograd.grad(f, outs[i], v, retain_graph=True)
                G[i] = G[i] + w * torch.einsum("bso,bsp->op", g, g)
        N += x.shape[0]
    for i in (0, 2):
        b = blocks[f"{i}.weight"]
        torch.testing.assert_close(b.A, A[i] / N)
        torch.testing.assert_close(b.G, G[i] / N)


@pytest.mark.parametrize("layer", [ScaledLinear, FastScaledLinear])
@pytest.mark.parametrize("fisher", ["exact", "mc", "empirical"])
def test_custom_layer_full_fisher_equals_dense(layer, fisher):
    model, loader, _ = _problem(layer)
    post = _fit(model, loader, "full", fisher)
    (block,) = post.blocks
    assert isinstance(block, FullBlock)
    torch.testing.assert_close(block.F, dense_fisher(model, post.names, loader, PREC, fisher, mc_samples=2, seed=3))


@pytest.mark.parametrize("layer", [ScaledLinear, FastScaledLinear])
@pytest.mark.parametrize("structure", ["diag", "kfac", "full"])
@pytest.mark.parametrize("positions", [0, 3])
def test_custom_layer_glm_variance_equals_dense_jacobians(layer, structure, positions):
    """``diag(J Σ Jᵀ)`` with J from plain autograd per sample and Σ = (N·F + τ)⁻¹ from the blocks."""
    model, loader, x = _problem(layer, positions=positions)
    post = _fit(model, loader, structure, "exact")
    post.prior_precision = 0.7
    before = dict(RULES[layer].calls)
    got = post.predict(x, method="glm", chunk_size=4).variance
    if structure != "full":
        assert RULES[layer].calls["record"] > before["record"]
    J = per_sample_jacobians(model, post.names, x)  # [B, K, P]
    Sigma = dense_posterior_covariance(post)
    dense = torch.einsum("bkp,pq,bkq->bk", J, Sigma, J).reshape(got.shape)
    torch.testing.assert_close(got, dense)


@pytest.mark.parametrize("layer", [ScaledLinear, FastScaledLinear])
@pytest.mark.parametrize("structure", ["diag", "kfac", "full"])
@pytest.mark.parametrize("positions", [0, 3])
def test_custom_layer_glm_covariance_equals_dense_jacobians(layer, structure, positions):
    """The whole ``J Σ Jᵀ`` per sample (cross terms from the rule's default ``jacobian_covariance_piece``, or the
    linear one) against plain-autograd Jacobians and the dense Σ."""
    model, loader, x = _problem(layer, positions=positions)
    post = _fit(model, loader, structure, "exact")
    post.prior_precision = 0.7
    got = post.predict(x, method="glm", chunk_size=4, covariance=True)
    J = per_sample_jacobians(model, post.names, x)  # [B, K, P]
    dense = torch.einsum("bkp,pq,blq->bkl", J, dense_posterior_covariance(post), J)
    torch.testing.assert_close(got.covariance, dense)
    torch.testing.assert_close(torch.diagonal(got.covariance, dim1=1, dim2=2), got.variance.reshape(len(x), -1))


class OpaqueScaledLinear(ScaledLinear):
    """The same layer under a rule with closed forms for the diagonal and its GLM piece but no per-sample gradients."""


class OpaqueScaledLinearRule(lt.LayerRule):
    def record(self, module, args, output):
        a, to_positions = lt.LinearRule().record(module, args, output)
        return module.scale * a, to_positions

    def add_squared_gradients(self, module, a, gs, ws, sums):
        lt.LinearRule().add_squared_gradients(module, a, gs, ws, sums)

    def jacobian_piece(self, module, a, g, roles):
        return lt.LinearRule().jacobian_piece(module, a, g, roles)


lt.register_layer(OpaqueScaledLinear, OpaqueScaledLinearRule())


def test_a_rule_without_per_sample_gradients_refuses_the_covariance_by_name():
    model, loader, x = _problem(OpaqueScaledLinear)
    post = _fit(model, loader, "diag", "exact")
    ref = _fit(_problem(ScaledLinear)[0], loader, "diag", "exact")  # same weights (same seed), the full rule
    torch.testing.assert_close(post.predict(x).variance, ref.predict(x).variance)
    with pytest.raises(NotImplementedError, match="OpaqueScaledLinearRule of OpaqueScaledLinear.*per_sample_gradients"):
        post.predict(x, covariance=True)


def test_register_layer_refuses_what_is_not_a_module_type_or_a_rule():
    with pytest.raises(TypeError, match="module_type"):
        lt.register_layer(ScaledLinear(3, 2, 1.0), ScaledLinearRule())
    with pytest.raises(TypeError, match="LayerRule"):
        lt.register_layer(ScaledLinear, object())
