"""The saved form of a posterior: plain tensors, numbers, strings and lists, written atomically and read with
``torch.load(weights_only=True)`` beside the same model.

Format 4 names the likelihood (a registered name and its state, :func:`~laplace_toolkit.register_likelihood`),
stores the training residuals' summary (:class:`~laplace_toolkit.likelihood.TrainingResiduals`) and the prior
ratios of a prior precision per layer (``prior_ratios``: None or ``[[layer, ρ_l], ...]``) and, for a posterior
fitted with ``output_noise=True``, each output's Fisher (``output_curvature``). Older files are read
too: format 3 (one prior precision for all layers), format 2 (the heteroscedastic log likelihood as
``data_log_likelihood``) and format 1 (the residual variance as ``noise_variance``, the noise level set from it
on load).
"""

from __future__ import annotations

import os
import pickle
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from . import gaussian, student_t  # noqa: F401 (registers the built-in likelihoods)
from .curvature.blocks import DiagonalBlock, FullBlock, KroneckerBlock
from .curvature.eigencorrected import EigenCorrectedBlock
from .curvature.lowrank import LowRankBlock
from .likelihood import REGISTRY, Likelihood, TrainingResiduals, check_likelihood, likelihood_from_state
from .output_noise import OutputCurvature

FORMAT_VERSION = 4
READABLE_VERSIONS = (1, 2, 3, 4)
BLOCKS: dict[str, Any] = {"diag": DiagonalBlock, "kfac": KroneckerBlock, "ekfac": EigenCorrectedBlock,
                          "full": FullBlock, "lowrank": LowRankBlock}
EXPECTED = f"a laplace_toolkit posterior (format {', '.join(map(str, READABLE_VERSIONS))})"
REQUIRED = ("names", "shapes", "map_params", "blocks", "likelihood", "num_train", "structure", "fisher", "scale",
            "prior_precision")


def posterior_state(post: Any) -> dict:
    """The saved form of a :class:`~laplace_toolkit.Posterior`; its likelihood must be registered."""
    name = getattr(post.likelihood, "name", None)
    if REGISTRY.get(str(name)) is not type(post.likelihood):
        raise ValueError(f"the posterior's likelihood {type(post.likelihood).__name__} is not registered, so a "
                         "saved posterior could not be loaded; give the class a `name` and call "
                         "laplace_toolkit.register_likelihood on it")
    res = post.residuals
    return {
        "format_version": FORMAT_VERSION,
        "names": list(post.names),
        "shapes": [list(post.map_params[n].shape) for n in post.names],
        "map_params": {n: post.map_params[n] for n in post.names},
        "blocks": [b.state_dict() for b in post.blocks],
        "likelihood": {**post.likelihood.state_dict(), "name": name},
        "num_train": post.num_train,
        "residual_variance": res.residual_variance,
        "num_rows": res.rows,
        "evidence_statistics": res.statistics,
        "structure": str(post.structure),
        "fisher": str(post.fisher),
        "scale": post.scale,
        "prior_precision": post.prior_precision,
        "noise_scale": post.noise_scale,
        "prior_ratios": None if (r := post.hyperparameters.prior_ratios) is None else [[k, v] for k, v in r],
        "output_curvature": None if post.output_curvature is None else post.output_curvature.state_dict(),
    }


def save_state(state: dict, path: str | Path) -> None:
    """``torch.save(state)`` to ``path`` atomically: into a temporary file in the same folder, flushed to disk,
    then renamed over ``path`` (``os.replace``), so a failed or interrupted save leaves the previous file intact."""
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"cannot save {path}: the folder {path.parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_file(path: str | Path, expected: str) -> Any:
    """``torch.load(path, weights_only=True)`` onto the CPU, or one ``ValueError`` naming ``path`` and ``expected``
    for a file that is not readable that way (a missing file raises ``FileNotFoundError``)."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except (RuntimeError, EOFError, pickle.UnpicklingError, OSError, ValueError, KeyError) as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ValueError(f"{path} is not readable as {expected}: {reason}") from err


def read_state(path: str | Path) -> dict:
    """The saved state in format 4 (older formats converted), or one ``ValueError`` naming ``path`` for anything
    that is not a readable posterior."""
    return check_state(load_file(path, EXPECTED), path)


def check_state(state: Any, where: str | Path) -> dict:
    """``state`` in format 4 (older formats converted), or one ``ValueError`` naming ``where`` (a path, or a
    member of a file) for anything that is not a readable posterior."""
    if not isinstance(state, dict) or "format_version" not in state:
        raise ValueError(f"{where} holds no laplace_toolkit posterior (expected {EXPECTED})")
    version = state["format_version"]
    if version not in READABLE_VERSIONS:
        newer = isinstance(version, int) and version > FORMAT_VERSION
        raise ValueError(f"{where} is posterior format {version!r}; this laplace_toolkit reads "
                         f"{READABLE_VERSIONS}" + ("; it was written by a newer release" if newer else ""))
    missing = [k for k in REQUIRED if k not in state]
    if missing:
        raise ValueError(f"{where} is an incomplete posterior (missing {missing}); expected {EXPECTED}")
    if version < 3:
        state = dict(state)
        if version == 1:
            state["residual_variance"] = state.pop("noise_variance")
        logp = state.pop("data_log_likelihood", None)
        dtype = state["residual_variance"].dtype
        state["evidence_statistics"] = torch.zeros(0, dtype=dtype) if logp is None else torch.tensor([logp])
    return state


def check_map(path: str | Path, model: nn.Module, state: dict, load_map: bool) -> None:
    """Refuse a model whose parameters differ from the stored θ_MAP in name, shape or value, naming the largest
    difference; with ``load_map`` copy the stored θ_MAP into the model instead of refusing a value difference."""
    params = dict(model.named_parameters())
    for name, shape in zip(state["names"], state["shapes"]):
        if name not in params:
            raise ValueError(f"the posterior in {path} has parameter '{name}', which the model lacks")
        if list(params[name].shape) != list(shape):
            raise ValueError(
                f"parameter '{name}' has shape {tuple(params[name].shape)} in the model but "
                f"{tuple(shape)} in the posterior saved in {path}"
            )
    with torch.no_grad():
        if load_map:
            for name, value in state["map_params"].items():
                params[name].copy_(value)
            return
        diffs = {n: float((params[n].detach().double().cpu() - v.double()).abs().max())
                 for n, v in state["map_params"].items()}
    worst = max(diffs, key=lambda n: diffs[n])
    if diffs[worst] > 0:
        raise ValueError(f"the model's weights are not the MAP of the posterior in {path}: parameter '{worst}' "
                         f"differs by up to {diffs[worst]:.3g} (load the trained weights first, or pass "
                         "load_map=True to load the posterior's MAP into the model)")


def posterior_arguments(path: str | Path, model: nn.Module, load_map: bool = False,
                        likelihood: Likelihood | None = None) -> dict:
    """The keyword arguments of :class:`~laplace_toolkit.Posterior` for the posterior saved in ``path`` beside
    ``model`` (checked by :func:`check_map`); ``likelihood`` replaces the saved one (e.g. one not registered)."""
    return arguments_from_state(read_state(path), path, model, load_map, likelihood)


def arguments_from_state(state: dict, where: str | Path, model: nn.Module, load_map: bool = False,
                         likelihood: Likelihood | None = None) -> dict:
    """:func:`posterior_arguments` for a state already read (by :func:`check_state`; ``where`` names it in errors)."""
    check_map(where, model, state, load_map)
    device = dict(model.named_parameters())[state["names"][0]].device
    mv = lambda t: t.to(device)  # noqa: E731
    def rebuild(b: dict) -> Any:
        return BLOCKS[b["kind"]].from_state({k: mv(v) if isinstance(v, Tensor) else v for k, v in b.items()})

    blocks = [rebuild(b) for b in state["blocks"]]
    oc = state.get("output_curvature")
    output_curvature = None if oc is None else OutputCurvature(
        [[rebuild(b) for b in piece] for piece in oc["pieces"]], oc["precision"])
    residuals = TrainingResiduals(mv(state["residual_variance"]), int(state.get("num_rows") or state["num_train"]),
                                  mv(state["evidence_statistics"]))
    given = likelihood is not None
    return dict(model=model, blocks=blocks,
                likelihood=check_likelihood(likelihood) if given else likelihood_from_state(state["likelihood"]),
                num_train=state["num_train"], residuals=residuals, structure=state["structure"],
                fisher=state["fisher"], scale=state["scale"], prior_precision=state["prior_precision"],
                map_params={n: mv(t) for n, t in state["map_params"].items()},
                noise_scale=state.get("noise_scale"),
                prior_ratios=None if state.get("prior_ratios") is None else {k: v for k, v in state["prior_ratios"]},
                output_curvature=output_curvature)
