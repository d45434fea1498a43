"""Saving and loading a :class:`~laplace_toolkit.posterior.Posterior`: plain tensors and lists, loaded with
``torch.load(weights_only=True)`` beside the same model.

Format 2 stores the learned noise level (``noise_scale``) and the MAP residual variance; format 1 files (which
stored the residual variance as ``noise_variance``) load with the noise level set from those residuals.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from .curvature.blocks import Block, DiagonalBlock, FullBlock, KroneckerBlock
from .likelihood import likelihood_from_state
from .posterior import Posterior

FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)


def posterior_state(post: Posterior) -> dict:
    """The saved form of ``post``."""
    return {
        "format_version": FORMAT_VERSION,
        "names": list(post.names),
        "shapes": [list(post.map_params[n].shape) for n in post.names],
        "map_params": {n: post.map_params[n] for n in post.names},
        "blocks": [b.state_dict() for b in post.blocks],
        "likelihood": post.likelihood.state_dict(),
        "num_train": post.num_train,
        "num_rows": post.num_rows,
        "residual_variance": post.residual_variance,
        "noise_scale": post.noise_scale,
        "data_log_likelihood": post.data_log_likelihood,
        "structure": post.structure,
        "fisher": post.fisher,
        "scale": post.scale,
        "prior_precision": post.prior_precision,
    }


def _block(b: dict, mv) -> Block:
    moved = {k: mv(v) if isinstance(v, Tensor) else v for k, v in b.items()}
    if b["kind"] == "diag":
        return DiagonalBlock({n: mv(f) for n, f in b["fisher"].items()})
    if b["kind"] == "full":
        return FullBlock.from_state(moved)
    return KroneckerBlock.from_state(moved)


def load_posterior(path: str | Path, model: nn.Module) -> Posterior:
    """Load a posterior saved by :meth:`Posterior.save` for ``model``.

    Uses ``torch.load(weights_only=True)``; refuses a file whose parameter names or shapes differ from
    the model's, naming the first mismatch.
    """
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or state.get("format_version") not in READABLE_VERSIONS:
        raise ValueError(f"{path} is not a laplace_toolkit posterior (formats {READABLE_VERSIONS})")
    params = dict(model.named_parameters())
    for name, shape in zip(state["names"], state["shapes"]):
        if name not in params:
            raise ValueError(f"the posterior in {path} has parameter '{name}', which the model lacks")
        if list(params[name].shape) != list(shape):
            raise ValueError(
                f"parameter '{name}' has shape {tuple(params[name].shape)} in the model but "
                f"{tuple(shape)} in the posterior saved in {path}"
            )
    device = params[state["names"][0]].device
    mv = lambda t: t.to(device)  # noqa: E731
    residual = state["residual_variance"] if "residual_variance" in state else state["noise_variance"]
    return Posterior(
        model, [_block(b, mv) for b in state["blocks"]], likelihood_from_state(state["likelihood"]),
        state["num_train"], mv(residual), state["structure"], state["fisher"], scale=state["scale"],
        prior_precision=state["prior_precision"],
        map_params={n: mv(t) for n, t in state["map_params"].items()}, num_rows=state.get("num_rows"),
        noise_scale=state.get("noise_scale"), data_log_likelihood=state.get("data_log_likelihood"),
    )
