"""Parameter samples from a posterior: standard-normal draws per block, scaled to ``N(0, (N·c·F + τI)⁻¹)``.

The draws (:func:`block_noise`) do not depend on (N, τ, σ²); :func:`deviations` scales them for any
hyperparameters, so tuning reuses one set of draws (common random numbers).
"""

from __future__ import annotations

from typing import Iterable, Iterator

import torch
from torch import Tensor

from .curvature.blocks import Block


def generator(seed: int | torch.Generator) -> torch.Generator:
    """``seed`` itself if it is a generator, else a CPU generator seeded with it."""
    return seed if isinstance(seed, torch.Generator) else torch.Generator().manual_seed(int(seed))


def merge(parts: Iterable[dict[str, Tensor]], names: list[str]) -> dict[str, Tensor]:
    """The blocks' ``{name: tensor}`` pieces as one dict in the order of ``names``."""
    merged: dict[str, Tensor] = {}
    for p in parts:
        merged.update(p)
    return {n: merged[n] for n in names}


def sample_count(n: object, what: str = "the number of samples") -> int:
    """``n`` as an int; ``ValueError`` unless it is a whole number ≥ 1 (``2.5``, ``0``, ``True`` are refused)."""
    try:
        count = int(n)  # type: ignore[call-overload]
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a whole number at least 1, got {n!r}") from None
    if isinstance(n, bool) or count != n or count < 1:
        raise ValueError(f"{what} must be a whole number at least 1, got {n!r}")
    return count


def block_noise(blocks: list[Block], n: int, seed: int | torch.Generator = 0) -> list[dict[str, Tensor]]:
    """Standard-normal draws, one dict per block, for ``n`` parameter sets."""
    count = sample_count(n)
    g = generator(seed)
    return [b.noise(count, g) for b in blocks]


def deviations(blocks: list[Block], names: list[str], noise: list[dict[str, Tensor]], curvature_scale: float,
               prior_precision: float) -> dict[str, Tensor]:
    """``{name: [n, *shape]}`` deviations from θ_MAP: the draws ``noise`` scaled by ``(N·c·F + τI)^{-1/2}``."""
    return merge((b.scale_noise(z, curvature_scale, prior_precision) for b, z in zip(blocks, noise)), names)


def around(map_params: dict[str, Tensor], deviation: dict[str, Tensor]) -> dict[str, Tensor]:
    """``θ_MAP + Δθ`` per name (new tensors, on the MAP's device and dtype)."""
    return {k: d.to(map_params[k]).add_(map_params[k]) for k, d in deviation.items()}


def sample_chunks(blocks: list[Block], names: list[str], map_params: dict[str, Tensor], n: int, chunk_size: int,
                  curvature_scale: float, prior_precision: float,
                  seed: int | torch.Generator = 0) -> Iterator[dict[str, Tensor]]:
    """``n`` parameter sets drawn ``chunk_size`` at a time from one generator: ``{name: [k, *shape]}``. Each
    chunk draws its k sets block by block (:func:`block_noise`), so the sets depend on ``chunk_size`` (their
    distribution does not)."""
    total, size = sample_count(n), sample_count(chunk_size, "chunk_size")
    g = generator(seed)

    def chunks() -> Iterator[dict[str, Tensor]]:
        done = 0
        while done < total:
            k = min(size, total - done)
            yield around(map_params, deviations(blocks, names, block_noise(blocks, k, g), curvature_scale,
                                                prior_precision))
            done += k
    return chunks()
