"""Training of the networks with the paper's loss ``Σ_t ‖ẑ_t − z_t‖² + β‖ψ̂_t − ψ_t‖²`` (β = 1000).

The loss is the library's ``GaussianLikelihood(precision=[1, 1, 1, β, β, β])`` (``2 · likelihood.loss``), so
training and the Laplace fit weigh translation and rotation the same way; ``mha_nll`` is trained with the
Gaussian NLL of ``HeteroscedasticGaussianLikelihood``. As in Selective Sensor Fusion (whose degraded data
the paper follows), training and model selection see corrupted data: every sequence exists once per
degradation preset (``mix_degradations``), and each window of an epoch is cut from one of them, drawn at
random. Windows are as long as the evaluation's; the model with the lowest validation loss (over all
presets) is checkpointed; a run resumes from its checkpoint.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

import laplace_toolkit as lt

from .data.degrade import DEGRADATIONS, degradation_seed, degrade_sequence
from .data.kitti import load_sequence
from .data.windows import MIX_SEP, SequenceTensors, WindowLoader, contiguous_windows, random_windows, sequence_tensors
from .distributed import barrier, rank_world, share, stop_all, wrap
from .models import OdometryNet, build_model, get_preset
from .noise_head import NOISE_INPUTS, fit_noise_head

BETA = 1000.0


def pose_likelihood(beta: float = BETA) -> lt.GaussianLikelihood:
    """The paper's weighting as a likelihood: precision 1 for translation, β for rotation."""
    return lt.GaussianLikelihood(precision=torch.tensor([1.0, 1.0, 1.0, beta, beta, beta]))


def training_likelihood(model: OdometryNet, beta: float = BETA) -> lt.Likelihood:
    """The likelihood of ``model`` (its validation loss selects the checkpoint): the Gaussian NLL for a network
    that predicts its variance, else the paper's weighted squared error."""
    return lt.HeteroscedasticGaussianLikelihood() if model.predicts_variance else pose_likelihood(beta)


@dataclass
class TrainConfig:
    """Optimiser and data settings. ``paper``: Adam 5e-5, 80 epochs, batch 8 (the supplementary)."""

    epochs: int = 80
    batch_size: int = 8
    lr: float = 5e-5
    window_lengths: tuple[int, int] = (10, 10)
    val_window: int = 10
    degradations: tuple[str, ...] = tuple(DEGRADATIONS)  # presets mixed into training and validation
    beta: float = BETA
    seed: int = 0
    time_budget: float | None = None  # seconds; stop after the epoch that passes it
    finetune_epochs: int = 8  # a network predicting its variance, started from its mean network: NLL epochs
    grad_clip: float = 10.0
    cosine: bool = False  # anneal the learning rate to 5 % of lr over the epochs


TRAIN_PRESETS = {
    "paper": TrainConfig(),
    "tiny": TrainConfig(epochs=10, batch_size=8, lr=1e-3, cosine=True),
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


def mix_degradations(data: dict[str, SequenceTensors], presets=tuple(DEGRADATIONS), seed: int = 0
                     ) -> dict[str, SequenceTensors]:
    """Every sequence once per preset, keyed ``name|preset`` (``nominal`` is the data itself)."""
    out = {}
    for preset in presets:
        for name, seq in data.items():
            out[f"{name}{MIX_SEP}{preset}"] = (seq if preset == "nominal" else
                                               degrade_sequence(seq, DEGRADATIONS[preset],
                                                                degradation_seed(preset, name, seed))[0])
    return out


def spans_gap(seq: SequenceTensors, start: int, length: int) -> bool:
    """Whether window (start, length) has an interval whose IMU was interpolated across an OXTS gap."""
    return bool(np.asarray(seq.imu_gaps[start:start + length]).any())


def eval_loader(data: dict[str, SequenceTensors], window: int, batch_size: int = 8) -> WindowLoader:
    """Contiguous windows covering every sequence once (validation and tuning), without those that span an
    IMU gap."""
    windows = [(n, s, ln) for n, d in data.items() for s, ln in contiguous_windows(d.frames, window)
               if not spans_gap(d, s, ln)]
    return WindowLoader(data, windows, batch_size)


def _by_sequence(data: dict[str, SequenceTensors]) -> dict[str, list[str]]:
    base: dict[str, list[str]] = {}
    for key in data:
        base.setdefault(key.split(MIX_SEP)[0], []).append(key)
    return base


def mixed_eval_loader(data: dict[str, SequenceTensors], window: int, batch_size: int = 8, seed: int = 0
                      ) -> WindowLoader:
    """Contiguous windows covering every sequence once, each cut from one preset's copy drawn uniformly
    (mixed data from :func:`mix_degradations`): the training distribution, one pass (the Laplace fit)."""
    rng = np.random.default_rng(seed)
    windows = [(keys[int(rng.integers(len(keys)))], s, ln) for keys in _by_sequence(data).values()
               for s, ln in contiguous_windows(data[keys[0]].frames, window) if not spans_gap(data[keys[0]], s, ln)]
    return WindowLoader(data, windows, batch_size)


def train_loader(data: dict[str, SequenceTensors], config: TrainConfig, epoch: int) -> WindowLoader:
    """Random-length windows (about one pass over the frames) for one epoch, shuffled.

    With mixed data (keys ``name|preset``, :func:`mix_degradations`) the windows are drawn per sequence and
    each is cut from one preset's copy, drawn uniformly. Windows that span an IMU gap are skipped.
    """
    rng = np.random.default_rng([config.seed, epoch])
    windows = []
    for keys in _by_sequence(data).values():
        for s, ln in random_windows(data[keys[0]].frames, config.window_lengths, rng):
            key = keys[int(rng.integers(len(keys)))]
            if not spans_gap(data[key], s, ln):
                windows.append((key, s, ln))
    loader = WindowLoader(data, windows, config.batch_size, shuffle=True, seed=config.seed)
    loader.set_epoch(epoch)
    return loader


@torch.no_grad()
def validation_loss(model: OdometryNet, loader, likelihood: lt.Likelihood, device="cpu") -> float:
    """Mean paper loss per window over ``loader``."""
    model.eval()
    total, count = 0.0, 0
    for (images, imu), y in loader:
        out = model(images.to(device), imu.to(device))
        total += 2 * likelihood.loss(out, y.to(device)).item() * len(y)
        count += len(y)
    return total / max(count, 1)


def _init_head(model: OdometryNet, data: dict[str, SequenceTensors], beta: float = BETA) -> None:
    """Start the pose head at the mean training motion (the network then learns deviations from it), and a
    log-variance head at the targets' variance around it, ``log mean_d λ_d Var(y_d)``."""
    targets = torch.cat([d.targets for d in data.values()])
    mean = targets.mean(0)
    with torch.no_grad():
        model.head.bias[:6].copy_((mean / model.output_scale[:6].cpu()).to(model.head.bias))
        if model.predicts_variance:
            level = (pose_likelihood(beta).precision_like(targets) * targets.var(0)).mean().log()
            model.head.bias[6:].fill_(float(level))


def train_step(net: torch.nn.Module, optimiser: torch.optim.Optimizer, likelihood: lt.Likelihood,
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


@torch.no_grad()
def start_from_mean_network(model: OdometryNet, mean_model: OdometryNet, loader, device: str = "cpu") -> None:
    """Start a network that predicts its variance from a trained network of the same kind that does not: every
    weight copied, the log-variance head at the mean network's residual variance per output over ``loader``."""
    own = model.state_dict()
    for k, v in mean_model.state_dict().items():
        if k.startswith("head."):
            own[k][: v.shape[0]] = v
        else:
            own[k] = v
    model.load_state_dict(own)
    mean_model.eval()
    total, count = 0.0, 0
    for (images, imu), y in loader:
        r = mean_model.poses(mean_model(images.to(device), imu.to(device))) - y.to(device)
        total, count = total + (r ** 2).flatten(0, -2).sum(0), count + r[..., 0].numel()
    variance = (total / max(count, 1)).clamp_min(1e-12)
    model.head.weight[6:].zero_()
    model.head.bias[6:] = variance.log() - model.output_offset[6:]


def train_model(kind: str, train: dict[str, SequenceTensors], val: dict[str, SequenceTensors], preset: str = "tiny",
                config: TrainConfig | None = None, checkpoint: str | Path | None = None, resume: bool = True,
                device: str = "cpu", progress: bool = True, start_from: OdometryNet | None = None
                ) -> tuple[OdometryNet, dict]:
    """Train network ``kind`` and return (the best model by validation loss, history).

    ``train`` / ``val``: sequences, or their degraded copies from :func:`mix_degradations` (keys
    ``name|preset``). ``checkpoint``: where the best model and the run's state are written after every epoch;
    with ``resume`` an existing checkpoint continues (a finished run returns at once). ``start_from``: for a
    network that predicts its variance, the trained mean network it starts from
    (:func:`start_from_mean_network`); it then trains ``config.finetune_epochs`` epochs of the NLL at a
    third of the learning rate. A network that predicts its variance then has its log-variance refitted on
    the validation windows (:func:`noise_head.fit_noise_head`, once; what it chose is in
    ``history["noise_head"]``).
    """
    config = config or get_train_config(preset)
    rank, world = rank_world()
    progress = progress and rank == 0
    torch.manual_seed(config.seed)
    model = build_model(kind, get_preset(preset)).to(device)
    _init_head(model, train, config.beta)
    lr = config.lr
    if start_from is not None:
        if not model.predicts_variance or start_from.kind != model.kind:
            raise ValueError(f"start_from: a {start_from.name} network cannot start a {kind} network")
        start_from_mean_network(model, start_from, mixed_eval_loader(train, config.val_window, config.batch_size,
                                                                     config.seed), device)
        config = replace(config, epochs=min(config.finetune_epochs, config.epochs))
        lr = config.lr / 3
    net = wrap(model, device) if world > 1 else model  # DDP over every rank's share of each batch
    likelihood = training_likelihood(model, config.beta)
    optimiser = torch.optim.Adam(model.parameters(), lr=lr)
    history = {"train": [], "val": [], "best_epoch": -1, "best_val": math.inf, "seconds": 0.0}
    best_state, start = None, 0
    checkpoint = Path(checkpoint) if checkpoint else None
    if checkpoint and resume and checkpoint.is_file():
        state = torch.load(checkpoint, map_location=device, weights_only=False)
        load_weights(model, state["last"])
        optimiser.load_state_dict(state["optimiser"])
        history, best_state, start = state["history"], state["best"], state["epoch"] + 1
    val_data = eval_loader(val, config.val_window, config.batch_size)
    # the per-epoch model selection reads one preset's copy per window (a quarter of mixed data's cost);
    # the noise head is refitted on every copy
    select_data = mixed_eval_loader(val, config.val_window, config.batch_size, config.seed)
    t0 = time.perf_counter() - history["seconds"]
    for epoch in range(start, config.epochs):
        if config.cosine:
            for group in optimiser.param_groups:
                group["lr"] = lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * epoch / config.epochs)))
        model.train()
        loader = train_loader(train, config, epoch)
        running = []
        bar = tqdm(loader, desc=f"{kind} epoch {epoch + 1}/{config.epochs}", disable=not progress, leave=False)
        for (images, imu), y in bar:
            running.append(train_step(net, optimiser, likelihood, images, imu, y, config.grad_clip, device))
            bar.set_postfix(loss=f"{np.mean(running[-20:]):.4f}")
        val_loss = validation_loss(model, select_data, likelihood, device)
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
        load_weights(model, best_state)
    if model.predicts_variance and history.get("noise_head", {}).get("inputs") != NOISE_INPUTS:  # older: refitted
        history["noise_head"] = fit_noise_head(model, val_data, device=device)
        if checkpoint and rank == 0 and checkpoint.is_file():
            state = torch.load(checkpoint, map_location=device, weights_only=False)
            state["best"], state["history"] = model.state_dict(), history
            torch.save(state, checkpoint)
    model.eval()
    return model, history


def load_weights(model: OdometryNet, state: dict) -> None:
    """``model.load_state_dict(state)``, where a checkpoint written before the noise model's buffers existed
    (``noise_gain``, ``noise_floor``, ``sensor_gain``) keeps their defaults — a gain of zero, the outputs it
    was saved with — and a ``sensor_gain`` saved with fewer sensor features gets zero gains on the new ones
    (the same outputs again)."""
    gain = state.get("sensor_gain")
    if gain is not None and hasattr(model, "sensor_gain") and gain.shape != model.sensor_gain.shape:
        if gain.shape[0] != model.sensor_gain.shape[0] or gain.shape[1] > model.sensor_gain.shape[1]:
            raise RuntimeError(f"checkpoint's sensor_gain {tuple(gain.shape)} does not fit "
                               f"{tuple(model.sensor_gain.shape)}")
        padded = torch.zeros_like(model.sensor_gain)
        padded[:, :gain.shape[1]] = gain
        state = {**state, "sensor_gain": padded}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if unexpected or set(missing) - {"noise_gain", "noise_floor", "sensor_gain"}:
        raise RuntimeError(f"checkpoint does not fit {model.name}: missing {missing}, unexpected {unexpected}")


def load_model(checkpoint: str | Path, device: str = "cpu") -> OdometryNet:
    """The best model of a training checkpoint."""
    state = torch.load(checkpoint, map_location=device, weights_only=False)
    model = build_model(state["kind"], get_preset(state["preset"])).to(device)
    load_weights(model, state["best"] or state["last"])
    return model.eval()
