"""One rule per layer type, picked from a ``{module type: rule}`` map (:data:`RULES`).

A module whose exact type has a rule that :meth:`~.base.LayerRule.accepts` it gets the closed-form
kernels (diagonal, Kronecker factors, GLM piece); every other parameter keeps the ``torch.func`` fallback.
:func:`register_layer` adds a user's layer to the map (docs/extending.md works one through).
"""

from __future__ import annotations

from torch import nn

from .attention import AttentionRule
from .base import (
    JacobianCovariancePiece,
    JacobianPiece,
    LayerRule,
    LinearOp,
    ToPositions,
    UnrolledRule,
    weighted_gram,
)
from .embedding import EmbeddingRule
from .linear import Conv2dRule, LinearRule
from .norm import NormRule
from .recurrent import RecurrentRule

_norm = NormRule()
_recurrent = RecurrentRule()

#: the rule of every module type with closed-form curvature (looked up by exact type: a subclass may
#: change the forward, so it needs its own entry)
RULES: dict[type[nn.Module], LayerRule] = {
    nn.Linear: LinearRule(),
    nn.Conv2d: Conv2dRule(),
    nn.BatchNorm1d: _norm,
    nn.BatchNorm2d: _norm,
    nn.BatchNorm3d: _norm,
    nn.LayerNorm: _norm,
    nn.Embedding: EmbeddingRule(),
    nn.LSTM: _recurrent,
    nn.GRU: _recurrent,
    nn.MultiheadAttention: AttentionRule(),
}


def register_layer(module_type: type[nn.Module], rule: LayerRule) -> None:
    """Give every module of exactly ``module_type`` closed-form curvature through ``rule``.

    ``rule`` answers the questions of :class:`LayerRule` (at least ``record`` and ``per_sample_gradients``;
    set ``kronecker = True`` when the layer is a linear map of what it records, so that it takes Kronecker
    factors under ``structure="kfac"``). Registering a type again replaces its rule, built-in ones included.
    Modules of an unregistered type keep the ``torch.func`` fallback (diagonal and full structures only).

    Example::

        class ScaledLinearRule(lt.LinearRule):      # y = s·(x Wᵀ) + b is linear in a = s·x
            def record(self, module, args, output):
                a, to_positions = super().record(module, args, output)
                return module.scale * a, to_positions

        lt.register_layer(ScaledLinear, ScaledLinearRule())
    """
    if not (isinstance(module_type, type) and issubclass(module_type, nn.Module)):
        raise TypeError(f"module_type must be a subclass of torch.nn.Module, got {module_type!r}")
    if not isinstance(rule, LayerRule):
        raise TypeError(f"rule must be a laplace_toolkit.LayerRule instance (a subclass overriding record and "
                        f"per_sample_gradients), got {type(rule).__name__}")
    RULES[module_type] = rule


def rule_for(module: nn.Module) -> LayerRule | None:
    """The rule that covers ``module``, or None (the fallback)."""
    rule = RULES.get(type(module))
    return rule if rule is not None and rule.accepts(module) else None


__all__ = ["AttentionRule", "Conv2dRule", "EmbeddingRule", "JacobianCovariancePiece", "JacobianPiece", "LayerRule",
           "LinearOp", "LinearRule", "NormRule", "RULES", "RecurrentRule", "ToPositions", "UnrolledRule",
           "register_layer", "rule_for", "weighted_gram"]
