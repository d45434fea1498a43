"""Folds of training samples that the linearised network's kernel puts close together.

Leaving one sample out of an interpolating network's training data asks how well the others predict a point
that has near-twins among them. Leaving out a *cluster* of samples asks how well the rest predict a region
that none of them covers, which is closer to what a new input is. The clusters are found from the posterior's
own gradient rows, so no inputs are needed: each sample's coordinates in the kernel's leading eigenvectors,

    φ_i = [V_i1 √λ_1, …, V_im √λ_m]    (the m largest eigenpairs of the rows' Gram matrix ``U Uᵀ = V λ Vᵀ``),

with ``φ_i · φ_j`` the kernel ``J̃_i J̃_jᵀ`` truncated to m components, are grouped by k-means (k-means++ seeding,
Lloyd's iterations until no sample moves). A sample with several rows (outputs) is one point, its rows'
coordinates concatenated. The clusters are then balanced (:func:`balance`): k-means alone made folds of 17 to 191
of 411 samples on a UCI network, and a fold that holds half the data scores the rest from too little.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["KERNEL_COMPONENTS", "balance", "kernel_folds", "kmeans"]

#: the folds are clusters of the samples' coordinates in this many leading eigenvectors of the kernel
KERNEL_COMPONENTS = 50
#: Lloyd's iterations (and the balanced ones) stop here if samples still move
MAX_ITERATIONS = 100
#: the balanced assignment's rounds of centre updates stop here if samples still move
BALANCE_ROUNDS = 20


def kmeans(points: Tensor, clusters: int, seed: int = 0) -> Tensor:
    """The k-means cluster of each point: points ``[n, d]`` → labels ``[n]`` in ``0 … clusters − 1`` (a label
    is never empty), seeded by k-means++ (Arthur & Vassilvitskii 2007) from ``torch.Generator(seed)``, then
    Lloyd's iterations until no point moves (at most :data:`MAX_ITERATIONS`)."""
    n = points.shape[0]
    if not 1 <= clusters <= n:
        raise ValueError(f"clusters must be between 1 and the number of points ({n}), got {clusters}")
    g = torch.Generator().manual_seed(seed)
    centres = [int(torch.randint(n, (1,), generator=g))]
    d2 = (points - points[centres[0]]).square().sum(1)
    for _ in range(1, clusters):
        weights = d2.clamp_min(0).cpu()
        pick = int(torch.multinomial(weights, 1, generator=g)) if float(weights.sum()) > 0 else \
            int(torch.randint(n, (1,), generator=g))
        centres.append(pick)
        d2 = torch.minimum(d2, (points - points[pick]).square().sum(1))
    c = points[centres].clone()
    labels = torch.cdist(points, c).argmin(1)
    for _ in range(MAX_ITERATIONS):
        for j in range(clusters):
            members = labels == j
            if members.any():
                c[j] = points[members].mean(0)
        new = torch.cdist(points, c).argmin(1)
        if torch.equal(new, labels):
            break
        labels = new
    _, labels = torch.unique(labels, return_inverse=True)  # relabel so that no label is empty
    return labels


def balance(points: Tensor, labels: Tensor, clusters: int) -> Tensor:
    """Clusters of at most ``ceil(n / clusters)`` points each, from k-means ``labels`` ``[n]``: each round takes
    the clusters' means as centres and assigns the points, the most decided first (the largest gap between their
    farthest and nearest centre), each to its nearest centre with room left; rounds repeat until no point moves
    (at most :data:`BALANCE_ROUNDS`). A cluster that a round leaves empty (possible when the capacities add up to
    a cluster more than n) is dropped, so the labels are ``0 … m − 1`` with every cluster non-empty, ``m ≤
    clusters``. points ``[n, d]`` → labels ``[n]``."""
    n = points.shape[0]
    capacity = -(-n // clusters)
    _, labels = torch.unique(labels, return_inverse=True)
    for _ in range(BALANCE_ROUNDS):
        m = int(labels.max()) + 1
        centres = torch.stack([points[labels == j].mean(0) for j in range(m)])
        d = torch.cdist(points, centres)  # [n, m]
        preference = d.argsort(1).tolist()
        new = torch.empty(n, dtype=torch.long)
        room = [capacity] * m
        for i in torch.argsort(d.min(1).values - d.max(1).values).tolist():
            j = next(c for c in preference[i] if room[c] > 0)
            new[i], room[j] = j, room[j] - 1
        _, new = torch.unique(new, return_inverse=True)  # drop a cluster no point took
        if torch.equal(new, labels):
            break
        labels = new
    return labels


def kernel_folds(V: Tensor, lam: Tensor, folds: int, components: int = KERNEL_COMPONENTS, seed: int = 0
                 ) -> list[Tensor]:
    """``folds`` groups of samples (index tensors, together every sample once) clustered by :func:`kmeans` on
    their coordinates ``φ`` in the kernel's ``components`` leading eigenpairs and balanced by :func:`balance`
    (module docstring). ``V`` ``[n, k,
    r]``: the Gram matrix's eigenvectors, k rows per sample; ``lam`` ``[r]`` its eigenvalues. With ``folds ≥ n``
    each sample is its own fold (the leave-one-out likelihood)."""
    n, k, r = V.shape
    if folds < 2:
        raise ValueError(f"folds must be at least 2, got {folds}")
    if folds >= n:
        return [torch.tensor([i], device=V.device) for i in range(n)]
    top = lam.argsort(descending=True)[:min(components, r)]
    phi = (V[..., top] * lam[top].clamp_min(0).sqrt()).reshape(n, -1)
    points = phi.double().cpu()
    labels = kmeans(points, folds, seed)
    labels = balance(points, labels, int(labels.max()) + 1)
    return [torch.nonzero(labels == j)[:, 0].to(V.device) for j in range(int(labels.max()) + 1)]
