"""The benchmark workloads: models, data and the autograd floors every timing is compared with.

Each workload is built from a seed alone, so two processes build identical data and weights;
:func:`checksum` lets the driver verify that they did.
"""

from __future__ import annotations

import os

import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, TensorDataset, default_collate

#: with this variable set (``bench_speed.py --collated``) every workload's loader collates its items one sample at a
#: time, as any loader whose data are not a ``TensorDataset`` does, so no system reads the tensors by slicing
COLLATED = "LAPLACE_BENCH_COLLATED"


def collate_each(batch: list) -> object:
    """``default_collate`` under another name: a loader with it is not read by slicing (``batches.loader_items``)."""
    return default_collate(batch)


def _loader(dataset: TensorDataset, batch_size: int) -> DataLoader:
    return DataLoader(dataset, batch_size=batch_size, collate_fn=collate_each if os.environ.get(COLLATED) else None)


def mlp_workload(seed: int = 0) -> tuple[nn.Module, DataLoader, Tensor]:
    """MLP 16→256→256→6 (tanh), 8,192 samples of ``sin(X·W) + 0.1·noise`` in batches of 256, 2,048 test inputs."""
    g = torch.Generator().manual_seed(seed)
    W = torch.randn(16, 6, generator=g)
    X = torch.randn(8192, 16, generator=g)
    Y = torch.sin(X @ W) + 0.1 * torch.randn(8192, 6, generator=g)
    Xt = torch.randn(2048, 16, generator=g)
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(16, 256), nn.Tanh(), nn.Linear(256, 256), nn.Tanh(), nn.Linear(256, 6))
    return model, _loader(TensorDataset(X, Y), batch_size=256), Xt


def validation_batches(model: nn.Module, Xt: Tensor, seed: int = 0) -> list[tuple[Tensor, Tensor]]:
    """The tuning workload's validation set: the 2,048 test inputs, targets ``f(x) + 0.1·noise``, 8 batches."""
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        Yt = model(Xt) + 0.1 * torch.randn(Xt.shape[0], 6, generator=g)
    return [(Xt[i:i + 256], Yt[i:i + 256]) for i in range(0, Xt.shape[0], 256)]


class SeqRegressor(nn.Module):
    """Linear(6→32) → bidirectional LSTM(32) → MultiheadAttention(64, 4 heads) → Linear(64→6) per step."""

    def __init__(self, d_in: int = 6, h: int = 32, d_out: int = 6):
        super().__init__()
        self.enc = nn.Linear(d_in, h)
        self.lstm = nn.LSTM(h, h, batch_first=True, bidirectional=True)
        self.attn = nn.MultiheadAttention(2 * h, 4, batch_first=True)
        self.head = nn.Linear(2 * h, d_out)

    def forward(self, x: Tensor) -> Tensor:  # [B, T, 6] -> [B, T, 6]
        h, _ = self.lstm(torch.relu(self.enc(x)))
        a, _ = self.attn(h, h, h, need_weights=False)
        return self.head(a + h)


def seq_workload(seed: int = 0) -> tuple[nn.Module, DataLoader]:
    """The sequence regressor and 512 windows of 10 steps (targets a scaled running sum), batch 32."""
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(512, 10, 6, generator=g)
    Y = torch.cumsum(X, 1)[..., :6] * 0.1
    torch.manual_seed(seed)
    return SeqRegressor(), _loader(TensorDataset(X, Y), batch_size=32)


def cnn_workload(seed: int = 0) -> tuple[nn.Module, DataLoader]:
    """A CNN regressor, Conv2d(3→16, 5, stride 2) → ReLU → Conv2d(16→32, 3, stride 2) → ReLU →
    Conv2d(32→32, 3, stride 2) → ReLU → Linear(512→2) (16,130 parameters), on 1,024 images 3×32×32 whose
    targets are two smooth functions of their mean colours, batch 64."""
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(1024, 3, 32, 32, generator=g)
    means = X.mean((2, 3))
    Y = torch.stack([torch.sin(means.sum(1) * 8), torch.tanh(means[:, 0] - means[:, 2]) * 4], 1)
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Conv2d(3, 16, 5, stride=2, padding=2), nn.ReLU(),
                          nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
                          nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ReLU(), nn.Flatten(), nn.Linear(512, 2))
    return model, _loader(TensorDataset(X, Y), batch_size=64)


def vio_workload(seed: int = 0) -> tuple[nn.Module, list]:
    """The VIO example's tiny MHA network (``examples/vio_mha``, 395,750 parameters: a FlowNet encoder of nine
    Conv2d on image pairs 6×64×192, an IMU LSTM, attention fusion, a core LSTM) on 10 batches of 8 random
    windows of 10 frames: ``((images [8, 11, 3, 64, 192], imu [8, 10, 10, 6]), poses [8, 10, 6])``."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from examples.vio_mha.models import build_model

    g = torch.Generator().manual_seed(seed)
    batches = [((torch.rand(8, 11, 3, 64, 192, generator=g), torch.randn(8, 10, 10, 6, generator=g)),
                0.1 * torch.randn(8, 10, 6, generator=g)) for _ in range(10)]
    torch.manual_seed(seed)
    return build_model("mha", "tiny"), batches


def checksum(model: nn.Module, loader) -> float:
    """A number that differs when the weights or the data differ (sum of |θ| plus the first batch's sums)."""
    x, y = next(iter(loader))
    inputs = x if isinstance(x, tuple) else (x,)
    return float(sum(p.detach().double().abs().sum() for p in model.parameters())
                 + sum(t.double().sum() for t in inputs) + y.double().sum())


def fwd_bwd(model: nn.Module, loader) -> None:
    """The fit's floor: one forward and one backward pass of the squared error over the training data (a tuple
    input is the model's positional arguments)."""
    for x, y in loader:
        model.zero_grad()
        out = model(*x) if isinstance(x, tuple) else model(x)
        (0.5 * ((out - y) ** 2).sum(-1).mean()).backward()


def forwards(model: nn.Module, x: Tensor, n: int) -> None:
    """The MC predictive's floor: ``n`` plain forward passes without gradients."""
    with torch.no_grad():
        for _ in range(n):
            model(x)


def output_jacobian(model: nn.Module, x: Tensor) -> None:
    """The GLM predictive's floor: one forward and one batched backward over the output's unit vectors."""
    out = model(x)
    K = out[0].numel()
    eye = torch.eye(K).reshape(K, 1, *out.shape[1:]).expand(K, *out.shape)
    torch.autograd.grad(out, list(model.parameters()), eye, is_grads_batched=True)
