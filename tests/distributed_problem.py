"""The small model and data shared by the distributed test and its worker."""

import torch
from torch import nn


def problem():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.LayerNorm(8), nn.Linear(8, 2)).double()
    g = torch.Generator().manual_seed(1)
    x = torch.randn(48, 3, generator=g, dtype=torch.float64)
    y = torch.randn(48, 2, generator=g, dtype=torch.float64)
    return model, x, y
