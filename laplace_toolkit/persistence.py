"""Saving and loading a :class:`~laplace_toolkit.posterior.Posterior`: plain tensors and lists, loaded with
``torch.load(weights_only=True)`` beside the same model.

Format 2 stores the learned noise level (``noise_scale``) and the MAP residual variance; format 1 files (which
stored the residual variance as ``noise_variance``) load with the noise level set from those residuals.
"""

from __future__ import annotations

import os
import pickle
import tempfile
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


def save_posterior(post: Posterior, path: str | Path) -> None:
    """Write ``post`` to ``path`` atomically: into a temporary file in the same folder, flushed to disk, then
    renamed over ``path`` (``os.replace``), so a failed or interrupted save leaves the previous file intact."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(posterior_state(post), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _read(path: str | Path) -> dict:
    """The saved state, or one ``ValueError`` naming ``path`` for anything that is not a readable posterior."""
    expected = f"a laplace_toolkit posterior (format {', '.join(map(str, READABLE_VERSIONS))})"
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except (RuntimeError, EOFError, pickle.UnpicklingError, OSError, ValueError, KeyError) as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ValueError(f"{path} is not readable as {expected}: {reason}") from err
    if not isinstance(state, dict) or "format_version" not in state:
        raise ValueError(f"{path} holds no laplace_toolkit posterior (expected {expected})")
    version = state["format_version"]
    if version not in READABLE_VERSIONS:
        newer = isinstance(version, int) and version > FORMAT_VERSION
        raise ValueError(f"{path} is posterior format {version!r}; this laplace_toolkit reads "
                         f"{READABLE_VERSIONS}" + ("; it was written by a newer release" if newer else ""))
    missing = [k for k in ("names", "shapes", "map_params", "blocks", "likelihood", "num_train", "structure",
                           "fisher", "scale", "prior_precision") if k not in state]
    if missing:
        raise ValueError(f"{path} is an incomplete posterior (missing {missing}); expected {expected}")
    return state


def _block(b: dict, mv) -> Block:
    moved = {k: mv(v) if isinstance(v, Tensor) else v for k, v in b.items()}
    if b["kind"] == "diag":
        return DiagonalBlock({n: mv(f) for n, f in b["fisher"].items()})
    if b["kind"] == "full":
        return FullBlock.from_state(moved)
    return KroneckerBlock.from_state(moved)


def load_posterior(path: str | Path, model: nn.Module) -> Posterior:
    """Load a posterior saved by :meth:`Posterior.save` for ``model``.

    Uses ``torch.load(weights_only=True)``. Any file that is not a readable posterior (truncated, something
    else, a newer format) raises one ``ValueError`` that names the path and what was expected; a file whose
    parameter names or shapes differ from the model's is refused, naming the first mismatch.
    """
    state = _read(path)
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
