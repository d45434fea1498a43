"""The model and global batches shared by the DDP test and its worker."""

import torch

from examples.vio_mha.models import TINY, build_model


def model():
    torch.manual_seed(0)
    return build_model("mha", TINY)


def batches():
    g = torch.Generator().manual_seed(1)
    out = []
    for b in (5, 4):  # an odd global batch: the two ranks take 3 and 2 windows
        out.append((torch.rand(b, 4, 3, *TINY.image_size, generator=g) - 0.5, torch.randn(b, 3, 10, 6, generator=g),
                    torch.randn(b, 3, 6, generator=g) * 0.1))
    return out
