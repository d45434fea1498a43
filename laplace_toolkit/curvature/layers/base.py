"""The questions a layer rule answers, so that one module type gets closed-form curvature.

A rule is picked by the exact type of a module (:func:`~laplace_toolkit.curvature.layers.register_layer`).
Every fast path of the library asks it the same four questions, in this notation:

- ``a`` ``[B, S, in]``: what the layer records from its forward pass per sample, over the ``S`` positions
  that share its parameters (time steps, image locations, repeated calls); any dtype (an index for an
  embedding);
- ``g`` ``[K, B, S, out]``: the gradient of ``v_kᵀ f(x_n)`` with respect to the layer's output, for the
  ``K`` backward vectors ``v_k`` (the library catches it with a tensor hook and lays it out with the map
  :meth:`LayerRule.record` returns);
- ``ws``: ``K`` weights of the vectors (``F = mean_n Σ_k w_k ĝ_nk ĝ_nkᵀ`` with ``ĝ_nk`` the per-sample
  parameter gradient of ``v_kᵀ f(x_n)``).

1. **What to record**: :meth:`LayerRule.record` (and :meth:`LayerRule.rows`, if the record is not already
   ``[B, S, in]``).
2. **The diagonal's per-sample squared gradients**: :meth:`LayerRule.add_squared_gradients`
   (``Σ_k w_k Σ_n ĝ²``), by default from 4.
3. **The Kronecker factors (A, G)**, where the layer is a linear map ``y_s = W a_s + b`` of what it
   records: set :attr:`LayerRule.kronecker`; ``A = Σ_{n,s} ã ãᵀ / S`` (``ã = [a, 1]`` with a bias) and
   ``G = Σ_k w_k Σ_{n,s} g gᵀ`` (the expand convention) follow from ``a`` and ``g``.
4. **The GLM Jacobian piece**: :meth:`LayerRule.jacobian_piece` (``Σ_p σ²_p ĝ_p²`` per vector and
   sample), by default from :meth:`LayerRule.per_sample_gradients`.
5. **The GLM covariance piece**: :meth:`LayerRule.jacobian_covariance_piece` (``Σ_p σ²_p ĝ_kp ĝ_lp`` per pair
   of vectors and sample, the cross terms of 4), by default from :meth:`LayerRule.per_sample_gradients`.

Only :meth:`~LayerRule.record` and :meth:`~LayerRule.per_sample_gradients` must be written; the others
have correct defaults that materialise per-sample gradients in memory-bounded chunks and may be overridden
by a faster closed form.
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch
from torch import Tensor, nn

from ..chunks import sample_chunks

#: maps the gradient of a layer's output to ``[B, S, out]`` (the layout of :meth:`LayerRule.record`)
ToPositions = Callable[[Tensor], Tensor]
#: ``{role: variance}`` (each of the parameter's shape) → ``[K, B]``: ``Σ_p σ²_p ĝ_p²`` per vector and sample
JacobianPiece = Callable[[dict[str, Tensor]], Tensor]
#: ``{role: variance}`` → ``[B, K, K]``: ``Σ_p σ²_p ĝ_kp ĝ_lp`` per sample and pair of vectors
JacobianCovariancePiece = Callable[[dict[str, Tensor]], Tensor]
#: ``linear(key, x, weight, bias)``: ``F.linear`` that records into the tap named ``key`` (unrolled layers)
LinearOp = Callable[[str, Tensor, Tensor, "Tensor | None"], Tensor]


def weighted_gram(U: Tensor, w: Tensor) -> Tensor:
    """``Σ_p w_p U_kp U_lp`` ``[B, K, K]`` for rows ``U`` ``[K, B, P]`` and weights ``w`` ``[P]`` (or ``[B, P]``, one
    set per sample): the share of ``J Σ Jᵀ`` of parameters with (rotated) Jacobian rows ``U`` and variances ``w``."""
    rows = U.transpose(0, 1)  # [B, K, P]
    return (rows * w.to(rows).unsqueeze(-2)) @ rows.transpose(1, 2)


class LayerRule:
    """How the curvature code treats one module type (the questions of :mod:`.base`).

    ``roles``: the module's own parameters (``module.<role>``, not those of submodules) the rule's
    gradients cover; a module parameter outside ``roles`` is left to the ``torch.func`` fallback.
    ``kronecker``: the layer is the linear map ``y_s = W a_s + b`` of what it records, with ``W`` the
    role ``"weight"`` (of shape ``[out, in]`` or any shape with ``out`` rows, e.g. a convolution's
    ``[out, c, kh, kw]``) and ``b`` the role ``"bias"`` ``[out]``; it may then take Kronecker factors.
    """

    roles: tuple[str, ...] = ("weight", "bias")
    kronecker: bool = False

    def accepts(self, module: nn.Module) -> bool:
        """Whether this module's configuration is covered (a module refused gets the fallback)."""
        return True

    def record(self, module: nn.Module, args: tuple, output: Tensor) -> tuple[Tensor, ToPositions]:
        """From one forward call (``args``: the positional inputs, ``output`` the module's output): what to
        keep, ``a`` ``[B, S, in]``, and the map of ``∂/∂output`` (shape of ``output``) to ``[B, S, out]``."""
        raise NotImplementedError(f"{type(self).__name__}.record")

    def rows(self, module: nn.Module, recorded: Tensor) -> Tensor:
        """``[B, S, in]`` from what :meth:`record` kept: the identity, unless a rule keeps something cheaper
        (:class:`~.linear.Conv2dRule` keeps the input image and unfolds it here, when a consumer needs it)."""
        return recorded

    def per_sample_gradients(self, module: nn.Module, a: Tensor, g: Tensor) -> dict[str, Tensor]:
        """``{role: ĝ}``, ``ĝ`` ``[K, B, *shape of the role's parameter]``: the gradient of ``v_kᵀ f(x_n)``
        with respect to the parameter, from ``a`` ``[B, S, in]`` and ``g`` ``[K, B, S, out]``."""
        raise NotImplementedError(f"{type(self).__name__}.per_sample_gradients")

    def add_squared_gradients(self, module: nn.Module, a: Tensor, gs: Tensor, ws: Sequence[float],
                              sums: dict[str, Tensor]) -> None:
        """Add ``Σ_k w_k Σ_n ĝ²`` of each role in ``sums`` to ``sums[role]`` (in place, the parameter's shape).
        ``a``: the record of the op's one call as :meth:`record` made it, or the rows ``[B, S, in]`` of several."""
        a = self.rows(module, a)
        K, B = gs.shape[:2]
        w = gs.new_tensor(list(ws))
        per_sample = K * sum(t.numel() for t in sums.values())
        for c in sample_chunks(B, per_sample):
            grads = self.per_sample_gradients(module, a[c], gs[:, c])
            for role, acc in sums.items():
                g2 = grads[role].reshape(K, -1, acc.numel()) ** 2
                acc += torch.tensordot(w, g2.sum(1), dims=1).reshape(acc.shape)

    def jacobian_piece(self, module: nn.Module, a: Tensor, g: Tensor, roles: Sequence[str]) -> JacobianPiece:
        """The layer's share of ``diag(J Σ Jᵀ)`` for a diagonal ``Σ``: a function of ``{role: σ²}`` (each of
        its parameter's shape) returning ``Σ_p σ²_p ĝ_p²`` ``[K, B]``; ``g`` holds one vector per output
        element. Everything that does not depend on ``σ²`` is computed here, once."""
        K, B = g.shape[:2]
        grads = self.per_sample_gradients(module, a, g)
        squares = {r: grads[r].reshape(K, B, -1) ** 2 for r in roles}

        def piece(variances: dict[str, Tensor]) -> Tensor:
            out = g.new_zeros(K, B)
            for r, sq in squares.items():
                out = out + sq @ variances[r].reshape(-1).to(sq)
            return out
        return piece

    def jacobian_covariance_piece(self, module: nn.Module, a: Tensor, g: Tensor,
                                  roles: Sequence[str]) -> JacobianCovariancePiece:
        """The layer's share of the whole ``J Σ Jᵀ`` for a diagonal ``Σ``: a function of ``{role: σ²}`` returning
        ``Σ_p σ²_p ĝ_kp ĝ_lp`` ``[B, K, K]`` (its diagonal is :meth:`jacobian_piece`); ``g`` holds one vector per
        output element. The default holds the per-sample gradients ``[K, B, P]``."""
        K, B = g.shape[:2]
        try:
            grads = self.per_sample_gradients(module, a, g)
        except NotImplementedError:
            raise NotImplementedError(
                f"the layer rule {type(self).__name__} of {type(module).__name__} gives no cross terms of the GLM "
                "covariance: implement its per_sample_gradients or jacobian_covariance_piece") from None
        rows = {r: grads[r].reshape(K, B, -1) for r in roles}

        def piece(variances: dict[str, Tensor]) -> Tensor:
            out = g.new_zeros(B, K, K)
            for r, u in rows.items():
                out = out + weighted_gram(u, variances[r].reshape(-1))
            return out
        return piece


class UnrolledRule(LayerRule):
    """A layer whose forward PyTorch fuses out of reach of hooks (``nn.LSTM``, ``nn.MultiheadAttention``):
    while curvature is computed its forward is replaced by an equivalent one built from linear maps, each
    recorded as a Kronecker-capable linear layer.

    ``replace_unselected``: replace the forward even when none of the layer's parameters is Bayesian (for a
    layer ``torch.func`` cannot batch otherwise, so that the fallback of the parameters upstream can).
    """

    replace_unselected: bool = False

    def linear_maps(self, module: nn.Module) -> dict[str, tuple[str, str | None]]:
        """``{key: (weight path, bias path or None)}``: the linear maps of the unrolled forward, parameter
        paths relative to ``module`` (``"in_proj_weight"``, ``"out_proj.weight"``)."""
        raise NotImplementedError(f"{type(self).__name__}.linear_maps")

    def unrolled_forward(self, module: nn.Module, linear: LinearOp, bypass: Callable[[], None]) -> Callable:
        """A function with the signature of ``module.forward`` computing the same output, whose linear maps
        go through ``linear(key, x, weight, bias)``; it calls ``bypass()`` when it runs a forward that
        records nothing (its parameters then go to the fallback for that pass)."""
        raise NotImplementedError(f"{type(self).__name__}.unrolled_forward")
