"""The one chunk-size policy of the curvature code: how many samples' per-sample work is held at once.

Every step that materialises a per-sample tensor (per-sample weight gradients of a layer whose weight is
shared over positions, the ``torch.func`` fallback's gradients, the GLM predictive's batches) cuts the batch
into chunks whose largest per-sample tensor holds at most :data:`CHUNK_ELEMENTS` elements (128 MiB in
float32), and never fewer than one sample. Callers state the size of that tensor per sample.
"""

from __future__ import annotations

from typing import Iterator

#: the most elements of per-sample tensors one chunk materialises (a chunk always holds one sample or more)
CHUNK_ELEMENTS = 1 << 25


def samples_per_chunk(elements_per_sample: int) -> int:
    """How many samples fit in one chunk when each materialises ``elements_per_sample`` elements (≥ 1)."""
    return max(1, CHUNK_ELEMENTS // max(int(elements_per_sample), 1))


def sample_chunks(batch: int, elements_per_sample: int) -> Iterator[slice]:
    """Slices ``[start, stop)`` covering ``range(batch)`` in chunks of :func:`samples_per_chunk` samples."""
    step = samples_per_chunk(elements_per_sample)
    for start in range(0, batch, step):
        yield slice(start, min(batch, start + step))
