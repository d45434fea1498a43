"""Each output's noise σ_d² learned by the evidence (a Gaussian likelihood shared by all inputs, D > 1 outputs).

The Fisher at the precisions λ_d is ``F(λ) = Σ_d λ_d F_d``, ``F_d`` the Fisher of output d alone: the backward
vectors of the exact Fisher are one per output element, those of the MC Fisher have one independent component
per output, so restricting them to output d gives ``λ⁰_d F_d`` (λ⁰ the fit's precisions) at one extra pass over
the data per output (``fit_laplace(..., output_noise=True)``). The curvature of any λ is then a weighted sum of
the stored pieces: a diagonal ``Σ_d w_d f_d``, a Kronecker factor ``G = Σ_d w_d G_d`` (A is shared,
re-eigendecomposed per λ: O(out³ + in³) per layer) or a dense ``F = Σ_d w_d F_d`` (one O(P³) eigendecomposition
per λ), ``w_d = λ_d / λ⁰_d``. The empirical Fisher is no such sum (its cross terms between outputs) and is refused.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, cast

import torch
from torch import Tensor

from .curvature.blocks import Block, DiagonalBlock, FullBlock, KroneckerBlock
from .curvature.lowrank import LowRankBlock
from .options import FisherType


class OutputPart:
    """The likelihood ``base`` with its backward vectors restricted to output ``d`` of ``D`` (last dimension);
    everything else is ``base``'s."""

    def __init__(self, base: Any, d: int, D: int):
        self.base, self.d, self.D = base, d, D

    def __getattr__(self, name: str) -> Any:
        return getattr(self.base, name)

    def backward_vectors(self, output: Tensor, target: Tensor, fisher: FisherType | str, mc_samples: int,
                         generator: torch.Generator) -> tuple[Tensor, list[float]]:
        """``base``'s vectors ``[K, *output.shape]`` with every other output zeroed (for the exact Fisher only the
        vectors of output d's elements are kept)."""
        vectors, weights = self.base.backward_vectors(output, target, fisher, mc_samples, generator)
        mask = torch.zeros(self.D, dtype=vectors.dtype, device=vectors.device)
        mask[self.d] = 1.0
        vectors = vectors * mask
        if FisherType.check(fisher, "fisher") == FisherType.EXACT:
            keep = vectors.reshape(vectors.shape[0], -1).abs().amax(1) > 0
            vectors = vectors[keep]
            weights = [w for w, k in zip(weights, keep.tolist()) if k]
        return vectors, weights


def _weighted(tensors: list[Tensor], weights: list[float]) -> Tensor:
    total = weights[0] * tensors[0]
    for w, t in zip(weights[1:], tensors[1:]):
        total = total + w * t
    return total


def _combine(pieces: list[Any], weights: list[float]) -> Block:
    """One block of ``Σ_d w_d·pieces[d]`` (the same block of every output's curvature)."""
    first = pieces[0]
    if isinstance(first, DiagonalBlock):
        return DiagonalBlock({n: _weighted([p.fisher[n] for p in pieces], weights) for n in first.fisher})
    if isinstance(first, KroneckerBlock):
        return KroneckerBlock(first.label, first.weight, first.bias, first.weight_shape, first.A,
                              _weighted([p.G for p in pieces], weights))
    if isinstance(first, FullBlock):
        return FullBlock(first.names, first.shapes, _weighted([p.F for p in pieces], weights))
    if isinstance(first, LowRankBlock):  # Σ_d w_d U_dᵀ U_d: the rows sqrt(w_d) U_d stacked
        return LowRankBlock(first.names, first.shapes, torch.cat([w ** 0.5 * p.U for p, w in zip(pieces, weights)]))
    raise NotImplementedError(f"{type(first).__name__} does not support a noise per output")


@dataclass
class OutputCurvature:
    """``pieces[d]``: the blocks of output d's Fisher at the fit's precisions ``precision`` λ⁰ ``[D]``."""

    pieces: list[list[Block]]
    precision: Tensor

    def blocks(self, precision: Tensor) -> list[Block]:
        """The blocks of ``F(λ) = Σ_d (λ_d / λ⁰_d)·pieces[d]`` for precisions ``precision`` λ ``[D]``."""
        weights = (precision.double() / self.precision.double()).tolist()
        return [_combine([p[i] for p in self.pieces], weights) for i in range(len(self.pieces[0]))]

    def state_dict(self) -> dict:
        """Every output's curvature pieces and the noise precisions, for saving."""
        return {"pieces": [[b.state_dict() for b in p] for p in self.pieces], "precision": self.precision}


def fit_output_curvature(model: Any, loader: Any, likelihood: Any, names: list[str], structure: str, fisher: str,
                         mc_samples: int, seed: int, progress: bool, outputs: int) -> OutputCurvature:
    """The pieces of :class:`OutputCurvature`: one pass over ``loader`` per output with the backward vectors of
    ``likelihood`` (a :class:`~laplace_toolkit.GaussianLikelihood`) restricted to it."""
    from .curvature.estimate import estimate
    from .gaussian import GaussianLikelihood

    if type(likelihood) is not GaussianLikelihood:
        raise ValueError(f"output_noise=True needs a GaussianLikelihood, got {type(likelihood).__name__}")
    if outputs < 2:
        raise ValueError(f"output_noise=True needs a model with several outputs (last dimension), got {outputs}")
    if FisherType.check(fisher, "fisher") == FisherType.EMPIRICAL:
        raise ValueError("output_noise=True needs fisher='exact' or 'mc': the empirical Fisher is no sum of "
                         "per-output parts")
    parts = [cast(Any, OutputPart(likelihood, d, outputs)) for d in range(outputs)]
    pieces = [estimate(model, loader, part, names, structure, fisher, mc_samples, seed, progress).blocks
              for part in parts]
    like = torch.zeros(outputs, dtype=torch.float64)
    return OutputCurvature(pieces, likelihood.ratios(like).clone())


def set_output_noise(posterior: Any, noise_variance: Tensor | list[float]) -> None:
    """Give each output its own noise ``noise_variance`` σ_d² ``[D]``: the likelihood's precisions become
    ``λ_d = σ²/σ_d²`` with ``σ²`` (``noise_scale``) their geometric mean, and the curvature ``F(λ)`` (a posterior
    fitted with ``output_noise=True``)."""
    oc = posterior.output_curvature
    if oc is None:
        raise ValueError("this posterior holds no per-output curvature: fit it with "
                         "fit_laplace(..., output_noise=True)")
    v = torch.as_tensor(noise_variance, dtype=torch.float64).reshape(-1)
    if v.numel() != oc.precision.numel() or not torch.isfinite(v).all() or (v <= 0).any():
        raise ValueError(f"noise_variance must be {oc.precision.numel()} positive finite values, got {v.tolist()}")
    level = float(v.log().mean().exp())
    precision = level / v
    posterior.likelihood = replace(posterior.likelihood, precision=precision)
    posterior.base_blocks = oc.blocks(precision)
    posterior.noise_scale = level
