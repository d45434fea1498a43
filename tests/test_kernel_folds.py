"""The folds of the leave-cluster-out likelihood (:mod:`laplace_toolkit.kernel_folds`): k-means against clusters
known by construction and against Lloyd's fixed point, and the kernel coordinates against the Gram matrix."""

import pytest
import torch

from laplace_toolkit.kernel_folds import balance, kernel_folds, kmeans


def test_kmeans_recovers_well_separated_clusters():
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]], dtype=torch.float64)
    truth = torch.arange(4).repeat_interleave(25)
    points = centres[truth] + 0.3 * torch.randn(100, 2, generator=g, dtype=torch.float64)
    labels = kmeans(points, 4)
    # the same partition up to the names of the clusters
    pairs = {(int(a), int(b)) for a, b in zip(truth, labels)}
    assert len(pairs) == 4 and len({a for a, _ in pairs}) == 4 and len({b for _, b in pairs}) == 4


def test_kmeans_ends_at_lloyds_fixed_point():
    g = torch.Generator().manual_seed(1)
    points = torch.randn(200, 3, generator=g, dtype=torch.float64)
    labels = kmeans(points, 6, seed=2)
    assert sorted(labels.unique().tolist()) == list(range(6))
    means = torch.stack([points[labels == j].mean(0) for j in range(6)])
    # every point is nearest to its own cluster's mean, computed here independently
    assert torch.equal(torch.cdist(points, means).argmin(1), labels)


def test_kmeans_rejects_more_clusters_than_points():
    with pytest.raises(ValueError, match="clusters must be between 1"):
        kmeans(torch.zeros(3, 2), 4)


def test_kernel_coordinates_cluster_samples_by_their_kernel():
    # two groups of samples whose Jacobian rows point in two orthogonal directions: the kernel puts each group
    # together, so two folds are the two groups
    g = torch.Generator().manual_seed(3)
    rows = torch.zeros(20, 2, 6, dtype=torch.float64)
    rows[:10, :, :3] = 1.0 + 0.05 * torch.randn(10, 2, 3, generator=g, dtype=torch.float64)
    rows[10:, :, 3:] = 1.0 + 0.05 * torch.randn(10, 2, 3, generator=g, dtype=torch.float64)
    U = rows.reshape(40, 6)
    lam, V = torch.linalg.eigh(U @ U.T)
    keep = lam > 1e-10 * lam.max()
    folds = kernel_folds(V[:, keep].reshape(20, 2, -1), lam[keep], 2)
    assert sorted(sorted(f.tolist()) for f in folds) == [list(range(10)), list(range(10, 20))]


def test_kernel_folds_of_one_sample_each_past_the_sample_count():
    V = torch.eye(5, dtype=torch.float64).reshape(5, 1, 5)
    assert [f.tolist() for f in kernel_folds(V, torch.ones(5, dtype=torch.float64), 8)] == [[i] for i in range(5)]
    with pytest.raises(ValueError, match="at least 2"):
        kernel_folds(V, torch.ones(5, dtype=torch.float64), 1)


def test_balance_caps_every_cluster_and_keeps_a_separated_group_together():
    # 30 points round (0, 0) and 10 round (10, 0), two clusters of at most 20: the 10 far points stay together
    # and 10 of the big group join them
    g = torch.Generator().manual_seed(4)
    points = torch.cat([torch.randn(30, 2, generator=g, dtype=torch.float64),
                        torch.tensor([10.0, 0.0], dtype=torch.float64) + torch.randn(10, 2, generator=g,
                                                                                   dtype=torch.float64)])
    labels = balance(points, kmeans(points, 2), 2)
    assert sorted(torch.bincount(labels).tolist()) == [20, 20]
    far = labels[30:]
    assert bool((far == far[0]).all())
    # the ten of the big group that joined them lie, on average, nearer to them than the twenty that stayed
    to_far = torch.cdist(points[:30], points[30:].mean(0, keepdim=True))[:, 0]
    joined = labels[:30] == far[0]
    assert int(joined.sum()) == 10 and float(to_far[joined].mean()) < float(to_far[~joined].mean())


def test_kernel_folds_are_balanced():
    g = torch.Generator().manual_seed(5)
    U = torch.randn(103, 40, generator=g, dtype=torch.float64) * torch.linspace(3, 0.1, 40, dtype=torch.float64)
    lam, V = torch.linalg.eigh(U @ U.T)
    keep = lam > 1e-10 * lam.max()
    folds = kernel_folds(V[:, keep].reshape(103, 1, -1), lam[keep], 5)
    assert max(len(f) for f in folds) <= 21 and sorted(torch.cat(folds).tolist()) == list(range(103))


def test_balance_drops_a_cluster_it_empties():
    # 34 points in tight groups, 10 clusters of at most 4 (room for 40): a round leaves a cluster without points
    # (found by a search over random cases); it is dropped, and every fold kernel_folds returns holds a sample
    g = torch.Generator().manual_seed(254)
    n = int(torch.randint(6, 60, (1,), generator=g))
    clusters = int(torch.randint(2, n // 2, (1,), generator=g))
    groups = int(torch.randint(1, 4, (1,), generator=g))
    centres = torch.randn(groups, 3, dtype=torch.float64, generator=g) * 10
    points = centres[torch.randint(groups, (n,), generator=g)] + 0.01 * torch.randn(n, 3, dtype=torch.float64,
                                                                                    generator=g)
    assert (n, clusters) == (34, 10)
    labels = balance(points, kmeans(points, clusters, seed=254), clusters)
    sizes = torch.bincount(labels)
    assert int(sizes.min()) > 0 and int(sizes.max()) <= 4 and len(sizes) < clusters
    folds = kernel_folds(points[:, None, :], torch.ones(3, dtype=torch.float64), clusters, seed=254)
    assert min(len(f) for f in folds) > 0 and sorted(torch.cat(folds).tolist()) == list(range(n))
