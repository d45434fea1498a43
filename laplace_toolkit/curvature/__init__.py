"""Curvature estimation (diagonal, Kronecker-factored, eigenvalue-corrected Kronecker and dense Fisher) and the
blocks that hold it."""

from .blocks import DiagonalBlock, KroneckerBlock
from .eigencorrected import EigenCorrectedBlock
from .estimate import FISHER_TYPES, STRUCTURES, estimate

__all__ = ["DiagonalBlock", "EigenCorrectedBlock", "KroneckerBlock", "FISHER_TYPES", "STRUCTURES", "estimate"]
