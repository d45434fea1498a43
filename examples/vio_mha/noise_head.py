"""The noise model of ``mha_nll``, refitted on held-out windows after training, the means untouched.

``mha_nll`` predicts a log-variance per output, ``s = W_s h + b_s + G · log(|μ| + ε) + H · c`` (h: the pose
head's input; μ: the six predicted poses; c: ``models.networks.sensor_features`` of the images and the IMU,
what the sensors delivered — a repeated frame, the frames a delivered one catches up, the frame-difference
energy, the number of repeated frames in the window, how far the network's yaw lies from the gyroscope's;
G (6, 6) ``noise_gain``, ε (6,) ``noise_floor`` and H (6, 5) ``sensor_gain`` buffers of the network). The NLL
fine-tuning barely moves ``W_s`` from its start, and what it learns does not carry to unseen frames. So
after training :func:`fit_noise_head` refits the noise on the validation windows (with the corruptions
mixed in) as a power law in the predicted motion and a log-linear map of the sensor features,

    s_d = b_d + Σ_k G_dk log(|μ_k| + ε_k) + Σ_j H_dj c_j,     W_s = 0,

an odometer's error growing with the distance and angle it measures, and with what the sensors failed to
deliver. Per output it minimises the penalised
Gaussian NLL ``mean ½(s + r² e^{−s}) + ½ρ_d ‖w_d^motion‖² + ½ρ'_d ‖w_d^sensors‖²`` over the standardised
features (convex; L-BFGS), with ε = c · mean|μ|, and the pair (ρ_d, ρ'_d) and the motion inputs (all six
motions, or output d's own axis alone) chosen by leave-one-sequence-out validation (a sequence's degraded
copies ``name|preset`` are left out together); the gyroscope agreement's gains get a third penalty ρ''_d (or are
left out), chosen after the pair with the pair kept. Two penalties, because one would be set by the group that
overfits: on the demo's world tz's motion gains do not generalise across sequences while its repeated-frame
gain does; the own-axis choice because tz's cross-axis gains fitted on the validation sequences turned its
error–std rank correlation negative on the test sequences (docs/vio.md). The head's input h was measured as a
feature too (``benchmarks/bench_vio_noise_head.py``, docs/vio.md): it generalised worse.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch

from .data.windows import MIX_SEP, WindowLoader
from .models import OdometryNet
from .models.networks import SENSOR_GROUPS, sensor_features

PENALTIES = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)
#: ε = c · mean|μ| per output; c chosen among these by held-out NLL
FLOOR_FRACTIONS = (1e-3, 1e-2, 1e-1)
#: what the refit reads (``history["noise_head"]["inputs"]``; a checkpoint fitted on less is refitted)
NOISE_INPUTS = ("motion (own axis or all) + camera sensors with the window's repeats + gyroscope yaw agreement, "
                "penalised apart")


@torch.no_grad()
def noise_fit_data(model: OdometryNet, loader, device: str = "cpu") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per frame of ``loader``: the pose head's input h (n, k), the predicted poses μ (n, 6) and the squared
    pose residuals r² (n, 6), float64."""
    model.eval()
    captured: list[torch.Tensor] = []
    hook = model.head.register_forward_hook(lambda _m, inputs, _o: captured.append(inputs[0].flatten(0, -2)))
    features, means, squares = [], [], []
    try:
        for (images, imu), y in loader:
            mu = model.poses(model(images.to(device), imu.to(device)))
            features.append(captured.pop())
            means.append(mu.flatten(0, -2))
            squares.append(((mu - y.to(device)) ** 2).flatten(0, -2))
    finally:
        hook.remove()
    return torch.cat(features).double(), torch.cat(means).double(), torch.cat(squares).double()


def sensor_fit_data(loader, mu: torch.Tensor) -> torch.Tensor:
    """Per frame of ``loader``, in its order: :func:`models.networks.sensor_features` (n, 5), float64, with the
    network's poses ``mu`` (n, 6) of the same frames (:func:`noise_fit_data`)."""
    parts, done = [], 0
    for (images, imu), _ in loader:
        b, t = imu.shape[:2]
        poses = mu[done:done + b * t].view(b, t, -1).to(imu.dtype)
        parts.append(sensor_features(images, imu, poses).flatten(0, -2))
        done += b * t
    if done != len(mu):
        raise ValueError(f"the loader yields {done} frames, mu holds {len(mu)}")
    return torch.cat(parts).double()


Penalty = float | torch.Tensor


def _penalty_tensor(penalty: Penalty, k: int, D: int, dtype: torch.dtype) -> torch.Tensor:
    """``penalty`` (a number, (k,) or (k, D)) as a (k, D) tensor."""
    rho = torch.as_tensor(penalty, dtype=dtype)
    return (rho.expand(k)[:, None] if rho.dim() < 2 else rho).expand(k, D)


def fit_log_variances(x: torch.Tensor, squares: torch.Tensor, penalties: torch.Tensor, max_iter: int = 100,
                      tol: float = 1e-7) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`fit_log_variance` at P penalties at once: damped Newton on the P·D independent convex problems,
    each step halved until its own objective does not rise, to ``max|gradient| < tol``. With β = [w; b] and
    u = r² e^{−s}: gradient ``X̃ᵀ ½(1 − u) / n + ρ w``, Hessian ``X̃ᵀ diag(½u) X̃ / n + diag(ρ)``, X̃ = [x, 1].
    x (n, k), squares (n, D), penalties (P, k, D) → w (P, k, D), b (P, D)."""
    n, k = x.shape
    P, D = penalties.shape[0], squares.shape[1]
    keep = torch.cat([torch.isfinite(penalties), torch.ones(P, 1, D, dtype=torch.bool)], 1).transpose(1, 2)
    rho = torch.cat([torch.where(torch.isfinite(penalties), penalties, torch.zeros_like(penalties)),
                     torch.zeros(P, 1, D, dtype=x.dtype)], 1).transpose(1, 2)  # (P, D, k+1), the intercept free
    X = torch.cat([x, torch.ones(n, 1, dtype=x.dtype)], 1)  # (n, k+1)
    r2 = squares.T[None]  # (1, D, n)
    beta = torch.zeros(P, D, k + 1, dtype=x.dtype)
    beta[..., -1] = squares.mean(0).clamp_min(1e-30).log()
    mask = keep.to(x.dtype)

    def objective(bt: torch.Tensor) -> torch.Tensor:  # (P, D)
        s_ = bt @ X.T
        return (0.5 * (s_ + r2 * torch.exp(-s_))).mean(-1) + 0.5 * (rho * bt ** 2).sum(-1)

    value = objective(beta)
    eye = torch.eye(k + 1, dtype=x.dtype)
    for _ in range(max_iter):
        u = r2 * torch.exp(-(beta @ X.T))  # (P, D, n)
        grad = (0.5 * (1 - u)) @ X / n + rho * beta
        grad = grad * mask
        if float(grad.abs().max()) < tol:
            break
        hess = (X.T * (0.5 * u[..., None, :])) @ X / n + torch.diag_embed(rho)
        # a left-out feature: identity row and column, zero gradient, so its coefficient stays 0
        hess = hess * (mask[..., :, None] * mask[..., None, :]) + torch.diag_embed(1 - mask) * eye
        step = -torch.linalg.solve(hess, grad[..., None])[..., 0]
        t = torch.ones(P, D, dtype=x.dtype)
        for _ in range(30):
            trial = objective(beta + t[..., None] * step)
            worse = ~(trial <= value)
            if not bool(worse.any()):
                break
            t = torch.where(worse, t / 2, t)
        trial = objective(beta + t[..., None] * step)
        accept = trial < value
        if not bool(accept.any()):
            break  # at the optimum to rounding
        beta = torch.where(accept[..., None], beta + t[..., None] * step, beta)
        value = torch.where(accept, trial, value)
    return (beta[..., :k] * mask[..., :k]).transpose(1, 2).contiguous(), beta[..., k]


def fit_log_variance(x: torch.Tensor, squares: torch.Tensor, penalty: Penalty) -> tuple[torch.Tensor, torch.Tensor]:
    """``argmin_{w, b} mean_i ½(s_i + r²_i e^{−s_i}) + ½ Σ_j ρ_j w_j²`` with ``s = x w + b``, per output (convex);
    ``penalty`` ρ one number, one per feature (k,) or one per feature and output (k, D); an infinite ρ_j
    leaves feature j out (w_j = 0). x (n, k), squares (n, D) → w (k, D), b (D,)."""
    rho = _penalty_tensor(penalty, x.shape[1], squares.shape[1], x.dtype)
    w, b = fit_log_variances(x, squares, rho[None])
    return w[0], b[0]


def sequence_groups(loader: WindowLoader) -> torch.Tensor:
    """(n,) int: the source sequence of every frame of ``loader`` in its order, a sequence's degraded copies
    ``name|preset`` counted as the sequence."""
    names = [name.split(MIX_SEP)[0] for group in loader.batches() for name, _, length in group for _ in range(length)]
    return torch.tensor([sorted(set(names)).index(n) for n in names])


def held_out_nll(x: torch.Tensor, squares: torch.Tensor, groups: torch.Tensor, penalties=PENALTIES) -> torch.Tensor:
    """(P, D): per penalty (a number, one per feature, or one per feature and output) and output,
    ``Σ ½(s + r² e^{−s})`` over every frame, each group of ``groups`` (n,) predicted by :func:`fit_log_variance`
    fitted without it (all P in one :func:`fit_log_variances` per group). x (n, k) standardised, squares (n, D)."""
    rho = torch.stack([_penalty_tensor(p, x.shape[1], squares.shape[1], x.dtype) for p in penalties])
    held = torch.zeros(len(penalties), squares.shape[1], dtype=x.dtype)
    for k in groups.unique().tolist():
        out = groups == k
        w, b = fit_log_variances(x[~out], squares[~out], rho)
        s = torch.einsum("nk,pkd->pnd", x[out], w) + b[:, None, :]
        held = held + (0.5 * (s + squares[out] * torch.exp(-s))).sum(1)
    return held


def choose_penalties(x: torch.Tensor, squares: torch.Tensor, groups: torch.Tensor,
                     penalties=PENALTIES) -> list[float]:
    """Per output, the penalty with the least :func:`held_out_nll`; with one group (nothing to validate on),
    the strongest. x (n, k) standardised, squares (n, D) → D penalties."""
    if len(groups.unique()) < 2:
        return [float(max(penalties))] * squares.shape[1]
    return [float(penalties[i]) for i in held_out_nll(x, squares, groups, penalties).argmin(0).tolist()]


def fit_per_output(x: torch.Tensor, squares: torch.Tensor, penalties: list) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`fit_log_variance` of each output d at its own penalty ``penalties[d]`` (a number or one per
    feature). x (n, k), squares (n, D) → w (k, D), b (D,)."""
    w = torch.empty(x.shape[1], squares.shape[1], dtype=x.dtype)
    b = torch.empty(squares.shape[1], dtype=x.dtype)
    for d, rho in enumerate(penalties):
        wd, bd = fit_log_variance(x, squares[:, d:d + 1], rho)
        w[:, d], b[d] = wd[:, 0], bd[0]
    return w, b


def fit_noise_map(x: torch.Tensor, squares: torch.Tensor, groups: torch.Tensor,
                  penalties=PENALTIES) -> tuple[torch.Tensor, torch.Tensor, list[float]]:
    """The log-variance map ``s = x w + b`` of :func:`fit_log_variance`, each output d at its penalty
    ρ_d from :func:`choose_penalties`. x (n, k) standardised, squares (n, D), groups (n,) → w (k, D), b (D,),
    ρ (D,)."""
    chosen = choose_penalties(x, squares, groups, penalties)
    return (*fit_per_output(x, squares, chosen), chosen)


def motion_features(mu: torch.Tensor, floor: torch.Tensor) -> torch.Tensor:
    """``log(|μ| + ε)``: mu (n, 6), floor ε (6,) → (n, 6)."""
    return torch.log(mu.abs() + floor)


def _standardise(f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    mean, std = f.mean(0), f.std(0).clamp_min(1e-6)
    return (f - mean) / std, mean, std


def fit_motion_noise(mu: torch.Tensor, squares: torch.Tensor, groups: torch.Tensor, penalties=PENALTIES,
                     fractions=FLOOR_FRACTIONS, sensors: torch.Tensor | None = None,
                     sensor_groups: Sequence[int] | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
    """The power law ``s = c₀ + G [log(|μ| + ε), sensors]`` fitted to squared residuals (module docstring):
    ε = c·mean|μ| with the fraction c whose best penalties give the least :func:`held_out_nll` summed over
    the outputs; per output d a penalty ρ_d on the motion gains and, with ``sensors``, its own ρ'_d on the
    sensor gains, and whether d reads all six motions or its own axis alone (:func:`penalty_matrix`): the
    candidate with the least held-out NLL (a sensor signal is kept where the motion's gains overfit, and
    cross-axis gains that do not carry to a held-out sequence are left out). ``sensor_groups`` (the sizes of
    consecutive groups of sensor columns; None: one group): the first group's penalty is chosen with the
    motion's and the further groups left out, then each further group's penalty, or leaving it out, by the
    same held-out NLL with the rest kept. With one
    sequence group (nothing to validate on), the largest c and penalties.
    mu, squares (n, 6), groups (n,), sensors (n, k) or None → ε (6,), G (6, 6 + k), c₀ (6,),
    ``{"floor_fraction", "penalties", "sensor_penalties", "motion_inputs"}`` (sensor penalties per output, of
    the first group, None without sensors; with several groups also ``"sensor_group_penalties"``, per output
    one per group, None for a group left out; motion inputs ``"own"`` or ``"all"`` per output)."""

    def features(floor: torch.Tensor) -> torch.Tensor:
        f = motion_features(mu, floor)
        return f if sensors is None else torch.cat([f, sensors.to(f)], 1)

    D, k = squares.shape[1], 0 if sensors is None else sensors.shape[1]
    sizes = tuple(sensor_groups) if sensor_groups is not None else ((k,) if k else ())
    if sum(sizes) != k or any(n < 1 for n in sizes):
        raise ValueError(f"sensor_groups {sizes} must split the {k} sensor columns into non-empty groups")
    strongest = float(max(penalties))
    if len(groups.unique()) < 2:
        c, per_output = float(max(fractions)), [torch.full((6 + k,), strongest, dtype=mu.dtype)] * D
    else:
        best = None
        for fraction in fractions:
            x, _, _ = _standardise(features(fraction * mu.abs().mean(0)))
            scores = held_out_nll(x, squares, groups, penalties)  # (P, D)
            total = float(scores.min(0).values.sum())
            if best is None or total < best[0]:
                best = (total, fraction, x)
        _, c, x = best
        first = sizes[0] if sizes else 0  # the first sensor group: chosen with the motion, the others left out
        candidates = [penalty_matrix(a, [b] * first + [math.inf] * (k - first), k, D, own, mu.dtype)
                      for a in penalties for b in (penalties if k else (a,)) for own in (False, True)]
        best_index = held_out_nll(x, squares, groups, candidates).argmin(0).tolist()
        best_rho = torch.stack([candidates[i][:, d] for d, i in enumerate(best_index)], 1)  # (6 + k, D)
        for g in range(1, len(sizes)):  # then each further group: its own penalty, or left out, the rest kept
            columns = slice(6 + sum(sizes[:g]), 6 + sum(sizes[:g + 1]))
            trials = []
            for r in (*penalties, math.inf):
                trial = best_rho.clone()
                trial[columns] = r
                trials.append(trial)
            best_rho = torch.stack([trials[i][:, d] for d, i in
                                    enumerate(held_out_nll(x, squares, groups, trials).argmin(0).tolist())], 1)
        per_output = [best_rho[:, d] for d in range(D)]
    floor = c * mu.abs().mean(0)
    x, mean, std = _standardise(features(floor))
    w, b = fit_per_output(x, squares, per_output)
    gain = (w / std[:, None]).T  # x w + b with x = (f − mean) / std is G f + c₀
    motion = [v[:6] for v in per_output]
    chosen = {"floor_fraction": float(c), "penalties": [float(v[d]) for d, v in enumerate(motion)],
              "sensor_penalties": [float(v[6]) for v in per_output] if k else None,
              "motion_inputs": ["own" if bool(torch.isinf(v).sum() == 5) else "all" for v in motion]}
    if len(sizes) > 1:
        starts = [6 + sum(sizes[:g]) for g in range(len(sizes))]
        chosen["sensor_group_penalties"] = [[float(v[j]) if math.isfinite(float(v[j])) else None for j in starts]
                                            for v in per_output]
    return floor, gain, b - (mean / std) @ w, chosen


def penalty_matrix(motion: float, sensors: float | Sequence[float], k: int, outputs: int, own: bool,
                   dtype) -> torch.Tensor:
    """(6 + k, outputs) penalties: ``motion`` on the six log-motion gains and ``sensors`` (one number, or one
    per sensor column) on the k sensor gains of every output; with ``own``, output d reads only its own motion
    (the other five gains left out, an infinite penalty): an odometer's error on an axis growing with what it
    measures on that axis."""
    per_sensor = [float(sensors)] * k if isinstance(sensors, (int, float)) else [float(r) for r in sensors]
    if len(per_sensor) != k:
        raise ValueError(f"{len(per_sensor)} sensor penalties for {k} sensor columns")
    rho = torch.tensor([motion] * 6 + per_sensor, dtype=dtype)[:, None].repeat(1, outputs)
    if own:
        cross = ~torch.eye(6, outputs, dtype=torch.bool)
        rho[:6][cross] = math.inf
    return rho


def fit_noise_head(model: OdometryNet, loader: WindowLoader, penalties=PENALTIES, fractions=FLOOR_FRACTIONS,
                   device: str = "cpu") -> dict:
    """Refit ``model``'s noise on ``loader``'s frames as a power law in its predicted motion and a log-linear
    map of the sensor features (:func:`fit_motion_noise`): sets ``noise_floor`` ε, ``noise_gain`` G,
    ``sensor_gain`` H and the head's log-variance rows (weights 0, biases from c₀). Returns
    ``{"floor_fraction": c, "penalties": ρ (6,), "sensor_penalties": ρ' (6,), "sensor_group_penalties": the
    camera's and the gyroscope's ρ' per output (6, 2), "motion_inputs", "inputs": NOISE_INPUTS}``."""
    if not model.predicts_variance:
        raise ValueError(f"{model.name} predicts no variance to fit")
    _, mu, squares = noise_fit_data(model, loader, device)
    floor, gain, constant, chosen = fit_motion_noise(mu, squares, sequence_groups(loader), penalties, fractions,
                                                     sensor_fit_data(loader, mu), SENSOR_GROUPS)
    # s = b_h·scale + offset + G f, so b_h = (c₀ − offset) / scale
    scale, offset = model.output_scale[6:].double(), model.output_offset[6:].double()
    with torch.no_grad():
        model.noise_floor.copy_(floor.to(model.noise_floor))
        model.noise_gain.copy_(gain[:, :6].to(model.noise_gain))
        model.sensor_gain.copy_(gain[:, 6:].to(model.sensor_gain))
        model.head.weight[6:] = 0.0
        model.head.bias[6:] = ((constant - offset) / scale).to(model.head.bias)
    return {**chosen, "inputs": NOISE_INPUTS}
