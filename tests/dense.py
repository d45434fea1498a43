"""Brute-force dense references for the tests: per-sample Jacobians with plain autograd, float64."""

from __future__ import annotations

import torch
from torch import nn
from torch.func import functional_call, jacrev

from laplace_toolkit.batches import batch_size, call, map_inputs
from laplace_toolkit.curvature.blocks import FullBlock, KroneckerBlock
from laplace_toolkit.curvature.eigencorrected import EigenCorrectedBlock
from laplace_toolkit.curvature.lowrank import LowRankBlock


def per_sample_jacobians(model: nn.Module, names: list[str], inputs) -> torch.Tensor:
    """``[B, K, P]``: Jacobian of each sample's flattened output w.r.t. the flattened parameters."""
    params = dict(model.named_parameters())
    plist = [params[n] for n in names]
    B = next(t for t in (inputs if isinstance(inputs, (tuple, list)) else
                         (inputs.values() if isinstance(inputs, dict) else [inputs]))).shape[0]
    rows = []
    was = model.training
    model.eval()
    for i in range(B):
        xi = map_inputs(lambda t: t[i:i + 1], inputs)
        out = call(model, xi).reshape(-1)
        jac = []
        for k in range(out.numel()):
            gs = torch.autograd.grad(out[k], plist, retain_graph=True, allow_unused=True)
            jac.append(torch.cat([(g if g is not None else torch.zeros_like(p)).reshape(-1)
                                  for g, p in zip(gs, plist)]))
        rows.append(torch.stack(jac))
    model.train(was)
    return torch.stack(rows).detach()


def dense_fisher(model, names, loader, precision, fisher: str, mc_samples: int = 1,
                 seed: int = 0) -> torch.Tensor:
    """Dense ``F = mean_n Σ_k w_k (J_nᵀ v_nk)(J_nᵀ v_nk)ᵀ`` with the estimator's vectors, by brute force."""
    gen = torch.Generator().manual_seed(seed)
    total, count = None, 0
    model.eval()
    for inputs, targets in loader:
        J = per_sample_jacobians(model, names, inputs)  # [B, K, P]
        with torch.no_grad():
            out = call(model, inputs)
        B = out.shape[0]
        lam = torch.as_tensor(precision, dtype=out.dtype).expand(out.shape).reshape(B, -1)
        if fisher == "exact":
            F = torch.einsum("bkp,bk,bkq->pq", J, lam, J)
        elif fisher == "empirical":
            r = (lam * (out - targets).reshape(B, -1))
            g = torch.einsum("bkp,bk->bp", J, r)
            F = g.T @ g
        else:
            eps = torch.randn((mc_samples, *out.shape), generator=gen, dtype=out.dtype)
            F = 0
            for s in range(mc_samples):
                v = eps[s].reshape(B, -1) * lam.sqrt()
                g = torch.einsum("bkp,bk->bp", J, v)
                F = F + g.T @ g / mc_samples
        total = F if total is None else total + F
        count += B
    return total / count


def flat(d: dict, names) -> torch.Tensor:
    return torch.cat([d[n].reshape(-1) for n in names])


def backward_vectors(out: torch.Tensor, targets: torch.Tensor, precision, fisher: str, mc_samples: int,
                     gen: torch.Generator) -> tuple[list[torch.Tensor], list[float]]:
    """The estimator's backward vectors of a Gaussian likelihood ``Λ`` (each ``out``'s shape) and their weights,
    drawn for "mc" from ``gen`` as :func:`dense_fisher` draws them."""
    sqrt = torch.as_tensor(precision, dtype=out.dtype).sqrt().expand(out.shape)
    if fisher == "exact":  # sqrt(λ_k) e_k for every output element k of a sample
        K = out[0].numel()
        eye = torch.eye(K, dtype=out.dtype).reshape(K, 1, *out.shape[1:])
        return [eye[k].expand(out.shape) * sqrt for k in range(K)], [1.0] * K
    if fisher == "empirical":
        return [(out - targets) * sqrt ** 2], [1.0]
    eps = torch.randn((mc_samples, *out.shape), generator=gen, dtype=out.dtype)
    return [eps[s] * sqrt for s in range(mc_samples)], [1.0 / mc_samples] * mc_samples


def jacobians_at_map(post, inputs) -> torch.Tensor:
    """``[B, K, P]``: each sample's flattened output differentiated by ``torch.func.jacrev`` at the posterior's
    θ_MAP (``functional_call``, row by row, the model in eval mode), over ``post.names`` flattened in order."""
    params = {n: post.map_params[n] for n in post.names}
    was = post.model.training
    post.model.eval()
    rows = []
    for i in range(batch_size(inputs)):
        xi = map_inputs(lambda t: t[i:i + 1], inputs)

        def f(p):
            return call(lambda *a, **k: functional_call(post.model, p, a, k), xi).reshape(-1)
        jac = jacrev(f, chunk_size=1)(params)  # {name: [K, *shape]}
        rows.append(torch.cat([jac[n].reshape(jac[n].shape[0], -1) for n in post.names], 1))
    post.model.train(was)
    return torch.stack(rows).detach()


def kron_index(block: KroneckerBlock, names: list[str], sizes: dict[str, int]) -> torch.Tensor:
    """``[out·in(+1)]``: the position in the flattening of ``names`` of each entry of the row-major ``[W, b]``."""
    out, cols = block.G.shape[0], block.A.shape[0]
    n_in = sizes[block.weight] // out
    offset = {n: sum(sizes[m] for m in names[:i]) for i, n in enumerate(names)}
    return torch.tensor([offset[block.weight] + i * n_in + j if j < n_in else offset[block.bias] + i
                         for i in range(out) for j in range(cols)])


def kron_as_dense(block: KroneckerBlock, names: list[str], sizes: dict[str, int]) -> torch.Tensor:
    """The block's layer Fisher (row-major ``[W, b]``) permuted into the flattening of ``names`` (weight, then
    bias): ``G ⊗ A``, or ``(Q_G⊗Q_A) diag(Λ) (Q_G⊗Q_A)ᵀ`` for an eigenvalue-corrected block."""
    if isinstance(block, EigenCorrectedBlock):
        Q = torch.kron(block.Q_G, block.Q_A)
        layer = Q @ torch.diag(block.eigenvalues.reshape(-1)) @ Q.T
    else:
        layer = torch.kron(block.G, block.A)
    P = sum(sizes.values())
    dense = torch.zeros(P, P, dtype=block.A.dtype)
    idx = kron_index(block, names, sizes)
    dense[idx[:, None], idx[None, :]] = layer
    return dense


def dense_curvature(post) -> torch.Tensor:
    """The dense ``F`` ``[P, P]`` (float64) over ``post.names`` flattened in order, assembled from each block's stored
    curvature (a diagonal, ``G ⊗ A`` or its eigenvalue-corrected form, the full matrix, or its rows ``Uᵀ U``)."""
    sizes = {n: post.map_params[n].numel() for n in post.names}
    P = sum(sizes.values())
    offset = dict(zip(post.names, torch.tensor([0] + list(sizes.values())).cumsum(0).tolist()))
    F = torch.zeros(P, P, dtype=torch.float64)
    for b in post.base_blocks:
        if isinstance(b, KroneckerBlock):
            F = F + kron_as_dense(b, post.names, sizes).double()
            continue
        idx = torch.cat([torch.arange(offset[n], offset[n] + sizes[n]) for n in b.names])
        if isinstance(b, FullBlock):
            F[idx[:, None], idx[None, :]] += b.F.double()
        elif isinstance(b, LowRankBlock):
            F[idx[:, None], idx[None, :]] += b.U.double().T @ b.U.double()
        else:
            F[idx, idx] += torch.cat([b.fisher[n].reshape(-1) for n in b.names]).double()
    return F


def dense_prior(post) -> torch.Tensor:
    """``[P]`` float64: each parameter's prior precision, ``τ_l`` of its layer (``post.layer_prior_precision``,
    the layer being the owning module's path)."""
    taus = post.layer_prior_precision
    return torch.cat([torch.full((post.map_params[n].numel(),), taus[n.rpartition(".")[0]], dtype=torch.float64)
                      for n in post.names])


def dense_posterior_covariance(post) -> torch.Tensor:
    """``Σ = (N·c·F + diag(τ))⁻¹`` ``[P, P]`` over ``post.names`` flattened in order (:func:`dense_curvature`,
    :func:`dense_prior`)."""
    return torch.linalg.inv(post.curvature_scale() * dense_curvature(post) + torch.diag(dense_prior(post)))
