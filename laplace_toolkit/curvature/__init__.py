"""Curvature estimation (diagonal, Kronecker-factored, eigenvalue-corrected Kronecker, dense and low-rank Fisher)
and the blocks that hold it."""

from .blocks import DiagonalBlock, FullBlock, KroneckerBlock
from .eigencorrected import EigenCorrectedBlock
from .estimate import FISHER_TYPES, STRUCTURES, estimate
from .lowrank import LowRankBlock

__all__ = ["DiagonalBlock", "EigenCorrectedBlock", "FullBlock", "KroneckerBlock", "LowRankBlock", "FISHER_TYPES",
           "STRUCTURES", "estimate"]
