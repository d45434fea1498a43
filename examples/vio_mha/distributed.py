"""Data-parallel training of the VIO networks on PyTorch's own engine (``torchrun`` + DistributedDataParallel).

``python -m torch.distributed.run --nproc_per_node=K -m examples.vio_mha train ...`` starts K processes;
each takes its share of every global batch, DDP averages the gradients, and the step equals the step of one
process on the whole global batch: the local loss is weighted by ``K · b_r / B`` (so unequal shares still
average to the global mean) and BatchNorm statistics are computed over the global batch —
``nn.SyncBatchNorm`` on CUDA, :class:`GlobalBatchNorm2d` (an all-reduce with autograd) on the CPU, where
``SyncBatchNorm`` is not available. gloo on CPU, nccl on CUDA.
"""

from __future__ import annotations

import os

import torch
import torch.distributed as dist
from torch import Tensor, nn


def init_from_env(device: str = "cpu") -> tuple[int, int]:
    """Initialise the default process group when started by torchrun (``WORLD_SIZE`` > 1); (rank, world)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if str(device).startswith("cuda") else "gloo")
    return rank_world()


def rank_world() -> tuple[int, int]:
    """``(rank, world size)`` of the initialised process group, ``(0, 1)`` without one."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d whose training-mode statistics are taken over every rank's batch (CPU, gloo).

    ``mean = Σ_r Σ x / Σ_r n``, ``var = Σ_r Σ x² / Σ_r n − mean²`` via ``torch.distributed.nn.all_reduce``,
    which carries the gradient back to every rank. Outside training or without a process group it is a
    plain BatchNorm2d.
    """

    def forward(self, x: Tensor) -> Tensor:
        """Batch normalisation of ``x`` ``[B, C, H, W]`` with the statistics of the global batch over the ranks when
        training distributed, else ``BatchNorm2d``'s."""
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        import warnings

        from torch.distributed.nn.functional import all_reduce

        n = torch.tensor([x.numel() / x.shape[1]], dtype=x.dtype)
        stats = torch.cat([x.sum((0, 2, 3)), (x * x).sum((0, 2, 3)), n])
        with warnings.catch_warnings():  # deprecated in favour of a private module; still the autograd one
            warnings.simplefilter("ignore", FutureWarning)
            stats = all_reduce(stats)
        c = x.shape[1]
        count = stats[-1]
        mean = stats[:c] / count
        var = stats[c:2 * c] / count - mean * mean
        with torch.no_grad():
            self.num_batches_tracked += 1
            m = self.momentum
            self.running_mean.mul_(1 - m).add_(m * mean.detach())
            self.running_var.mul_(1 - m).add_(m * var.detach() * count / (count - 1))
        y = (x - mean[None, :, None, None]) * torch.rsqrt(var[None, :, None, None] + self.eps)
        return y * self.weight[None, :, None, None] + self.bias[None, :, None, None]


def convert_batchnorm(model: nn.Module, device: str = "cpu") -> nn.Module:
    """Global-batch BatchNorm: ``SyncBatchNorm`` on CUDA, :class:`GlobalBatchNorm2d` on the CPU (in place)."""
    if str(device).startswith("cuda"):
        return nn.SyncBatchNorm.convert_sync_batchnorm(model)
    for name, child in model.named_children():
        if type(child) is nn.BatchNorm2d:
            like = next(iter(child.parameters()), child.running_mean)  # its device and dtype (float64 stays)
            new = GlobalBatchNorm2d(child.num_features, child.eps, child.momentum, child.affine,
                                    child.track_running_stats, device=None if like is None else like.device,
                                    dtype=None if like is None else like.dtype)
            new.load_state_dict(child.state_dict())
            for mine, theirs in zip(new.parameters(), child.parameters()):
                mine.requires_grad_(theirs.requires_grad)
            new.train(child.training)
            setattr(model, name, new)
        else:
            convert_batchnorm(child, device)
    return model


def wrap(model: nn.Module, device: str = "cpu") -> nn.Module:
    """The model for training under a process group: global BatchNorm, then DistributedDataParallel."""
    model = convert_batchnorm(model, device)
    ids = [torch.device(device).index or 0] if str(device).startswith("cuda") else None
    return nn.parallel.DistributedDataParallel(model, device_ids=ids)


def share(batch_size: int, rank: int, world: int) -> slice:
    """This rank's contiguous share of a global batch of ``batch_size`` (sizes differ by at most one)."""
    base, extra = divmod(batch_size, world)
    start = rank * base + min(rank, extra)
    return slice(start, start + base + (1 if rank < extra else 0))


def barrier() -> None:
    """Wait for every rank (nothing without a process group)."""
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def stop_all(stop: bool) -> bool:
    """True on every rank when any rank wants to stop (so no rank waits alone in a collective)."""
    if not (dist.is_available() and dist.is_initialized()):
        return stop
    flag = torch.tensor([float(stop)])
    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    return bool(flag.item())
