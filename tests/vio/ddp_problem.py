"""The model and global batches shared by the DDP test and its worker, in float64.

In float32 two steps of this small model are ill-conditioned: BatchNorm over nearly constant channels divides by
their tiny spread, so the convolution kernel the thread count picks moved conv5's step by 18 % between one and two
threads of the same one-process run. In float64 both agree to the last digit, and a difference is the code's."""

import torch

from examples.vio_mha.models import TINY, build_model


def model():
    torch.manual_seed(0)
    return build_model("mha", TINY).double()


def batches():
    g = torch.Generator().manual_seed(1)
    out = []
    for b in (5, 4):  # an odd global batch: the two ranks take 3 and 2 windows
        out.append(((torch.rand(b, 4, 3, *TINY.image_size, generator=g) - 0.5).double(),
                    torch.randn(b, 3, 10, 6, generator=g).double(), torch.randn(b, 3, 6, generator=g).double() * 0.1))
    return out
