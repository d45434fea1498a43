"""``batches.loader_items`` against the ``DataLoader`` it reads: the same items, and the same posterior."""

import pytest
import torch
from torch import nn
from torch.utils.data import DataLoader, Subset, TensorDataset

import laplace_toolkit as lt
from laplace_toolkit.batches import loader_items


def _data(n: int = 23):
    g = torch.Generator().manual_seed(0)
    return torch.randn(n, 3, generator=g), torch.randn(n, 2, generator=g), torch.randn(n, generator=g)


def _same_items(a: list, b: list) -> bool:
    return len(a) == len(b) and all(
        type(p) is type(q) and len(p) == len(q)
        and all(u.shape == v.shape and u.dtype == v.dtype and torch.equal(u, v) for u, v in zip(p, q))
        for p, q in zip(a, b))


LOADERS = {
    "in order": lambda ds: DataLoader(ds, batch_size=5),
    "drop_last": lambda ds: DataLoader(ds, batch_size=5, drop_last=True),
    "one batch": lambda ds: DataLoader(ds, batch_size=100),
    "subset": lambda ds: DataLoader(Subset(ds, [4, 0, 17, 3, 3, 9, 22]), batch_size=3),
    "nested subset": lambda ds: DataLoader(Subset(Subset(ds, list(range(22, 0, -2))), [5, 1, 0, 7]), batch_size=3),
    "shuffled": lambda ds: DataLoader(ds, batch_size=5, shuffle=True),
    "shuffled subset, drop_last": lambda ds: DataLoader(Subset(ds, list(range(3, 20))), batch_size=4, shuffle=True,
                                                        drop_last=True),
    "shuffled, own generator": lambda ds: DataLoader(ds, batch_size=5, shuffle=True,
                                                     generator=torch.Generator().manual_seed(7)),
    "two workers": lambda ds: DataLoader(ds, batch_size=5, num_workers=2),
    "with replacement": lambda ds: DataLoader(ds, batch_size=6, sampler=torch.utils.data.RandomSampler(
        ds, replacement=True, num_samples=17)),
}


def _iterate_from(seed: int, loader) -> tuple[list, torch.Tensor]:
    """The items of one pass from global seed ``seed``, and the global generator's state after it."""
    torch.manual_seed(seed)
    items = list(loader)
    return items, torch.get_rng_state()


@pytest.mark.parametrize("kind", list(LOADERS))
def test_items_equal_the_loaders_own(kind):
    """The same items in the same order, and the same global random state after the pass (two passes each: a
    shuffle draws anew every pass, a loader's own generator moves on)."""
    X, Y, w = _data()
    loader, twin = LOADERS[kind](TensorDataset(X, Y, w)), LOADERS[kind](TensorDataset(X, Y, w))
    fast = loader_items(twin)
    assert fast is not twin, "this loader should be read by slicing"
    assert len(fast) == len(loader)
    for seed in (0, 1):
        (a, state_a), (b, state_b) = _iterate_from(seed, loader), _iterate_from(seed, fast)
        assert _same_items(a, b)
        assert torch.equal(state_a, state_b)


def test_items_are_copies():
    X, Y, _ = _data()
    x, _ = next(iter(loader_items(DataLoader(TensorDataset(X, Y), batch_size=4))))
    x.zero_()
    assert X[:4].abs().sum() > 0


def test_other_loaders_are_returned_unchanged():
    X, Y, _ = _data()
    ds = TensorDataset(X, Y)

    class Rows(TensorDataset):
        def __getitem__(self, i):
            return self.tensors[0][i] * 2, self.tensors[1][i]

    others = [DataLoader(ds, batch_size=4, collate_fn=lambda b: b), DataLoader(Rows(X, Y), batch_size=4),
              DataLoader(ds, batch_size=4, num_workers=1, persistent_workers=True),
              DataLoader(ds, batch_sampler=[[0, 1], [5, 2]]), [(X, Y)]]
    for loader in others:
        assert loader_items(loader) is loader


def test_fit_is_the_same_through_the_slices():
    """A fit and a validation predict from a TensorDataset loader equal the same from a list of the loader's
    own (collated) batches, which no fast path reads."""
    X, Y, _ = _data(40)
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 2))
    loader = DataLoader(TensorDataset(X, Y), batch_size=7)
    as_list = list(loader)
    for structure in ("diag", "kfac"):
        a = lt.fit_laplace(model, loader, structure=structure, fisher="mc", progress=False)
        b = lt.fit_laplace(model, as_list, structure=structure, fisher="mc", progress=False)
        assert torch.equal(a.residual_variance, b.residual_variance)
        sa, sb = a.sample_stacked(3), b.sample_stacked(3)
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
        (pa, ya), (pb, yb) = a.predict_loader(loader, method="mc"), b.predict_loader(as_list, method="mc")
        assert torch.equal(ya, yb) and torch.equal(pa.mean, pb.mean) and torch.equal(pa.variance, pb.variance)
