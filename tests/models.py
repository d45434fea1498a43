"""Small float64 models that cover every kernel and the fallback."""

from __future__ import annotations

import torch
from torch import nn


def mlp(d_in=3, d_out=2, h=6):
    return nn.Sequential(nn.Linear(d_in, h), nn.Tanh(), nn.Linear(h, d_out)).double()


def noisy_mlp_problem(seed: int = 0, n: int = 24, noise=0.3, output_gain: float = 1.0):
    """A 3-4-2 tanh MLP (its output layer's weight times ``output_gain``) and two batches of ``n`` samples whose
    targets are its outputs plus Gaussian noise of standard deviation ``noise`` (a scalar or one per output)."""
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    model = mlp(3, 2, 4)
    x = torch.randn(n, 3, generator=g, dtype=torch.float64)
    with torch.no_grad():
        model[2].weight.mul_(output_gain)
        y = model(x) + torch.randn(n, 2, generator=g, dtype=torch.float64) * torch.as_tensor(noise).double()
    return model, [(x[: n // 2], y[: n // 2]), (x[n // 2:], y[n // 2:])]


class ConvBN(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(2, 3, 3, stride=2, padding=1)
        self.bn = nn.BatchNorm2d(3)
        self.act = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(3, 2, 2, bias=False)
        self.head = nn.Linear(2 * 3 * 3, 2)
        with torch.no_grad():
            self.bn.running_mean.uniform_(-0.5, 0.5)
            self.bn.running_var.uniform_(0.5, 2.0)
            self.bn.weight.uniform_(0.5, 1.5)
            self.bn.bias.uniform_(-0.5, 0.5)

    def forward(self, x):
        return self.head(self.conv2(self.act(self.bn(self.conv(x)))).flatten(1))


class RecurrentAttention(nn.Module):
    """LSTM (time-major, bidirectional, 2 layers) → MultiheadAttention → LayerNorm → Linear, per step."""

    def __init__(self, d_in=3, h=4, d_out=2):
        super().__init__()
        self.lstm = nn.LSTM(d_in, h, num_layers=2, bidirectional=True)
        self.attn = nn.MultiheadAttention(2 * h, 2, batch_first=True)
        self.norm = nn.LayerNorm(2 * h)
        self.head = nn.Linear(2 * h, d_out)

    def forward(self, x):  # x [B, T, d_in]
        h, _ = self.lstm(x.transpose(0, 1))
        h = h.transpose(0, 1)
        a, _ = self.attn(h, h, h, need_weights=False)
        return self.head(self.norm(a + h))


class GRUHead(nn.Module):
    def __init__(self):
        super().__init__()
        self.gru = nn.GRU(3, 4, batch_first=True)
        self.head = nn.Linear(4, 2)

    def forward(self, x):
        return self.head(self.gru(x)[0][:, -1])


class DictTupleModel(nn.Module):
    """Takes two inputs (tuple or dict) and an embedding index."""

    def __init__(self):
        super().__init__()
        self.emb = nn.Embedding(5, 3, padding_idx=0)
        self.lin = nn.Linear(4, 3)
        self.head = nn.Linear(3, 2)

    def forward(self, x, idx):
        return self.head(torch.tanh(self.lin(x) + self.emb(idx).sum(1)))


class Custom(nn.Module):
    """A parameter used outside any known module: only the torch.func fallback can see it."""

    def __init__(self):
        super().__init__()
        self.scale = nn.Parameter(torch.tensor([0.7, -1.2, 0.4]))
        self.lin = nn.Linear(3, 2)

    def forward(self, x):
        return self.lin(torch.sin(x * self.scale))
