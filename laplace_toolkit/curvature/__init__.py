"""Curvature estimation (diagonal and Kronecker-factored Fisher) and the blocks that hold it."""

from .blocks import DiagonalBlock, KroneckerBlock
from .estimate import FISHER_TYPES, STRUCTURES, estimate

__all__ = ["DiagonalBlock", "KroneckerBlock", "FISHER_TYPES", "STRUCTURES", "estimate"]
