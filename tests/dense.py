"""Brute-force dense references for the tests: per-sample Jacobians with plain autograd, float64."""

from __future__ import annotations

import torch
from torch import nn

from laplace_toolkit.batches import call, map_inputs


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
