"""Training of the four networks with the paper's loss ``Σ_t ‖ẑ_t − z_t‖² + β‖ψ̂_t − ψ_t‖²`` (β = 1000).

The loss is the library's ``GaussianLikelihood(precision=[1, 1, 1, β, β, β])`` (``2 · likelihood.loss``), so
training and the Laplace fit weigh translation and rotation the same way. Windows of random length are cut
from the training sequences every epoch; the model with the lowest validation loss is checkpointed; a run
resumes from its checkpoint.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

import laplace_toolkit as lt

from .data.kitti import load_sequence
from .data.windows import SequenceTensors, WindowLoader, contiguous_windows, random_windows, sequence_tensors
from .distributed import barrier, rank_world, share, stop_all, wrap
from .models import OdometryNet, build_model, get_preset

BETA = 1000.0


def pose_likelihood(beta: float = BETA) -> lt.GaussianLikelihood:
    """The paper's weighting as a likelihood: precision 1 for translation, β for rotation."""
    return lt.GaussianLikelihood(precision=torch.tensor([1.0, 1.0, 1.0, beta, beta, beta]))


@dataclass
class TrainConfig:
    """Optimiser and data settings. ``paper``: Adam 5e-5, 80 epochs, batch 8 (the supplementary)."""

    epochs: int = 80
    batch_size: int = 8
    lr: float = 5e-5
    window_lengths: tuple[int, int] = (5, 7)
    val_window: int = 10
    beta: float = BETA
    seed: int = 0
    time_budget: float | None = None  # seconds; stop after the epoch that passes it
    grad_clip: float = 10.0
    cosine: bool = False  # anneal the learning rate to 5 % of lr over the epochs


TRAIN_PRESETS = {
    "paper": TrainConfig(),
    "tiny": TrainConfig(epochs=15, batch_size=8, lr=1e-3, window_lengths=(5, 7), cosine=True),
}


def get_train_config(preset: str, **overrides) -> TrainConfig:
    """The training settings of a model preset, with fields replaced by ``overrides`` (None ignored)."""
    base = TRAIN_PRESETS.get(preset, TRAIN_PRESETS["paper"])
    return TrainConfig(**{**asdict(base), **{k: v for k, v in overrides.items() if v is not None}})


def load_split(root: str | Path, sequences, image_size: tuple[int, int], imu: str = "oxts",
               progress: bool = True) -> dict[str, SequenceTensors]:
    """Read ``sequences`` of a KITTI-format tree into memory at ``image_size``."""
    out = {}
    for name in tqdm(list(sequences), desc="loading sequences", disable=not progress, leave=False):
        out[name] = sequence_tensors(load_sequence(root, name, imu=imu), image_size)
    return out


def split_validation(data: dict[str, SequenceTensors], fraction: float = 0.2
                     ) -> tuple[dict[str, SequenceTensors], dict[str, SequenceTensors]]:
    """Hold out the last ``fraction`` of every sequence's frames as validation (names get ``-val``)."""
    train, val = {}, {}
    for name, s in data.items():
        cut = int(round(s.frames * (1 - fraction)))
        train[name] = SequenceTensors(name, s.images[:cut], s.imu[:cut - 1], s.targets[:cut - 1], s.poses[:cut],
                                      s.imu_gaps[:cut - 1])
        val[name + "-val"] = SequenceTensors(name + "-val", s.images[cut - 1:], s.imu[cut - 1:], s.targets[cut - 1:],
                                             s.poses[cut - 1:], s.imu_gaps[cut - 1:])
    return train, val


def eval_loader(data: dict[str, SequenceTensors], window: int, batch_size: int = 8, degrade=None,
                seed: int = 0) -> WindowLoader:
    """Contiguous windows covering every sequence once (for validation, evaluation and the Laplace fit)."""
    windows = [(n, s, ln) for n, d in data.items() for s, ln in contiguous_windows(d.frames, window)]
    return WindowLoader(data, windows, batch_size, degrade=degrade, seed=seed)


def train_loader(data: dict[str, SequenceTensors], config: TrainConfig, epoch: int) -> WindowLoader:
    """Random-length windows (about one pass over the frames) for one epoch, shuffled."""
    rng = np.random.default_rng([config.seed, epoch])
    windows = [(n, s, ln) for n, d in data.items() for s, ln in random_windows(d.frames, config.window_lengths, rng)]
    loader = WindowLoader(data, windows, config.batch_size, shuffle=True, seed=config.seed)
    loader.set_epoch(epoch)
    return loader


@torch.no_grad()
def validation_loss(model: OdometryNet, loader, likelihood: lt.GaussianLikelihood, device="cpu") -> float:
    """Mean paper loss per window over ``loader``."""
    model.eval()
    total, count = 0.0, 0
    for (images, imu), y in loader:
        out = model(images.to(device), imu.to(device))
        total += 2 * likelihood.loss(out, y.to(device)).item() * len(y)
        count += len(y)
    return total / max(count, 1)


def _init_head(model: OdometryNet, data: dict[str, SequenceTensors]) -> None:
    """Start the pose head at the mean training motion (the network then learns deviations from it)."""
    mean = torch.cat([d.targets for d in data.values()]).mean(0)
    with torch.no_grad():
        model.head.bias.copy_((mean / model.output_scale.cpu()).to(model.head.bias))


def train_step(net: torch.nn.Module, optimiser: torch.optim.Optimizer, likelihood: lt.GaussianLikelihood,
               images: torch.Tensor, imu: torch.Tensor, y: torch.Tensor, grad_clip: float = 10.0,
               device: str = "cpu") -> float:
    """One optimiser step on a global batch; under a process group this rank takes its share of it.

    The local loss is weighted by ``world · b_r / B`` so that DDP's gradient average is the gradient of the
    global batch's mean loss. Returns this rank's (unweighted) mean loss.
    """
    rank, world = rank_world()
    weight = 1.0
    if world > 1:
        sl = share(len(y), rank, world)
        n = sl.stop - sl.start
        if n == 0:  # fewer windows than ranks: join the collective with weight 0
            sl, weight = slice(0, 1), 0.0
        else:
            weight = world * n / len(y)
        images, imu, y = images[sl], imu[sl], y[sl]
    out = net(images.to(device), imu.to(device))
    loss = 2 * likelihood.loss(out, y.to(device))
    optimiser.zero_grad(set_to_none=True)
    (loss * weight).backward()
    torch.nn.utils.clip_grad_norm_(net.parameters(), grad_clip)
    optimiser.step()
    return loss.item()


def train_model(kind: str, train: dict[str, SequenceTensors], val: dict[str, SequenceTensors], preset: str = "tiny",
                config: TrainConfig | None = None, checkpoint: str | Path | None = None, resume: bool = True,
                device: str = "cpu", progress: bool = True) -> tuple[OdometryNet, dict]:
    """Train network ``kind`` and return (the best model by validation loss, history).

    ``checkpoint``: where the best model and the run's state are written after every epoch; with
    ``resume`` an existing checkpoint continues (a finished run returns at once).
    """
    config = config or get_train_config(preset)
    rank, world = rank_world()
    progress = progress and rank == 0
    torch.manual_seed(config.seed)
    model = build_model(kind, get_preset(preset)).to(device)
    _init_head(model, train)
    net = wrap(model, device) if world > 1 else model  # DDP over every rank's share of each batch
    likelihood = pose_likelihood(config.beta)
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr)
    history = {"train": [], "val": [], "best_epoch": -1, "best_val": math.inf, "seconds": 0.0}
    best_state, start = None, 0
    checkpoint = Path(checkpoint) if checkpoint else None
    if checkpoint and resume and checkpoint.is_file():
        state = torch.load(checkpoint, map_location=device, weights_only=False)
        model.load_state_dict(state["last"])
        optimiser.load_state_dict(state["optimiser"])
        history, best_state, start = state["history"], state["best"], state["epoch"] + 1
    val_data = eval_loader(val, config.val_window, config.batch_size)
    t0 = time.perf_counter() - history["seconds"]
    for epoch in range(start, config.epochs):
        if config.cosine:
            for group in optimiser.param_groups:
                group["lr"] = config.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * epoch / config.epochs)))
        model.train()
        loader = train_loader(train, config, epoch)
        running = []
        bar = tqdm(loader, desc=f"{kind} epoch {epoch + 1}/{config.epochs}", disable=not progress, leave=False)
        for (images, imu), y in bar:
            running.append(train_step(net, optimiser, likelihood, images, imu, y, config.grad_clip, device))
            bar.set_postfix(loss=f"{np.mean(running[-20:]):.4f}")
        val_loss = validation_loss(model, val_data, likelihood, device)
        history["train"].append(float(np.mean(running)))
        history["val"].append(val_loss)
        if val_loss < history["best_val"]:
            history["best_val"], history["best_epoch"] = val_loss, epoch
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        history["seconds"] = time.perf_counter() - t0
        if checkpoint and rank == 0:
            checkpoint.parent.mkdir(parents=True, exist_ok=True)
            torch.save({"kind": kind, "preset": preset, "epoch": epoch, "last": model.state_dict(),
                        "best": best_state, "optimiser": optimiser.state_dict(), "history": history,
                        "config": asdict(config)}, checkpoint)
        barrier()
        if stop_all(config.time_budget is not None and history["seconds"] > config.time_budget):
            break
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    return model, history


def load_model(checkpoint: str | Path, device: str = "cpu") -> OdometryNet:
    """The best model of a training checkpoint."""
    state = torch.load(checkpoint, map_location=device, weights_only=False)
    model = build_model(state["kind"], get_preset(state["preset"])).to(device)
    model.load_state_dict(state["best"] or state["last"])
    return model.eval()
