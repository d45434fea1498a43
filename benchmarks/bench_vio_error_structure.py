"""How much of a VIO network's per-frame error is a slowly varying bias, per sequence and output.

    python benchmarks/bench_vio_error_structure.py --data-root vio_out/synthetic --checkpoints vio_out/checkpoints

For one checkpoint (default ``mha_nll``), deterministic forward passes over the nominal test sequences and the
nominal validation ends of the training sequences. Per sequence and output it prints the RMS error, the mean
error (a bias over the whole sequence) and the share of the error's mean square carried by its running mean
over ``2·half + 1`` frames (``--half``, default 25: 5 s at 10 Hz),

    slow share = mean(ē_t²) / mean(e_t²),   ē_t = mean of e over frames t − half … t + half (edges repeated),

and, pooled over the test sequences, the Spearman correlation of the absolute error with candidate per-frame
features: the predicted and the true |motion| of the same output, and the network's own noise std.

A share near 1 means the error is a drift that persists for seconds: no per-frame std can rank such errors
frame by frame, and a path band has to carry it as a correlated (or persistent) noise.

Then **repeated frames** (``--repeat-bursts``, default 3 and 10): each split's sequences under the missing-images
corruption alone (probability 0.1, bursts of that many frames; seeded by the name ``vision`` on the validation
ends, by the sweep's ``missing_images`` on the test sequences), and on the frames whose image repeats the
previous one the RMS error degraded over the same frames undegraded, beside the network's noise std ratio on
them: what the noise head could learn on the validation ends, against what it meets on the test sequences; the
same on the caught-up frames, the delivered frames right after a run of repeats (``camera_features``' second
column).
Then every interval, delivered or repeated, grouped by the number of repeated intervals in its window of 10
(``camera_features``' last column): the RMS error degraded / undegraded per group, since the network reads a
window at once.

Then **blur** (``--blur``, default σ = 4, 12 and 24 px): the test sequences under the sweep's noise + blur at each
σ (seeded as the sweep's ``noise_blur``), on the intervals it hit: the predicted |motion| degraded / undegraded, the
mean error (the bias) degraded and undegraded, the RMS error ratio and the noise std ratio. The noise head's
motion gain reads the predicted motion, so a network that overestimates the motion under a corruption also
changes its noise there.

Last, **the gyroscope bias** (``--gyro-bias``, default 0.005, 0.02 and 0.05 rad/s): how much of each rotation the
network takes from the gyroscope. A least-squares map ``A`` of the mean gyroscope rate per interval to the true
rotation (pitch, yaw, roll) on the nominal test frames, its R² per rotation, and under the sweep's bias (seeded as
its ``gyro_bias``) the RMS of the network's rotation minus ``A·ω`` and the RMS error, each degraded / undegraded:
an output the network copies from the gyroscope keeps that difference while its error grows.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from scipy.stats import spearmanr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from examples.vio_mha.data.degrade import SWEEP, degradation_seed, degrade_sequence  # noqa: E402
from examples.vio_mha.evaluate import window_batches  # noqa: E402
from examples.vio_mha.laplace_step import POSE_LABELS  # noqa: E402
from examples.vio_mha.models.networks import camera_features  # noqa: E402
from examples.vio_mha.pipeline import Data  # noqa: E402
from examples.vio_mha.train import load_model  # noqa: E402


def slow_share(e: torch.Tensor, half: int) -> torch.Tensor:
    """``mean(ē²) / mean(e²)`` per column of e (F, D), ē the running mean over 2·half + 1 frames."""
    padded = torch.nn.functional.pad(e.T[None], (half, half), mode="replicate")[0]  # (D, F + 2·half)
    running = padded.unfold(1, 2 * half + 1, 1).mean(-1).T  # (F, D)
    return running.pow(2).mean(0) / e.pow(2).mean(0)


@torch.no_grad()
def outputs(model, seq) -> torch.Tensor:
    """The network's raw outputs (F−1, 6 or 12) over contiguous windows of 10 frames."""
    return torch.cat([model(i, u).flatten(0, 1) for (i, u), _, _ in window_batches(seq, 10, 16)]).double()


@torch.no_grad()
def repeated_frame_ratios(model, seqs: dict, burst: int, seed_name: str, caught_up: bool = False
                          ) -> tuple[int, torch.Tensor, torch.Tensor]:
    """On the frames a missing-images corruption (bursts of ``burst``) repeats (with ``caught_up``: on the
    delivered frames right after such a run, whose motion arrives at once), pooled over ``seqs``: their count, the
    RMS error degraded / undegraded (6,) and the noise std degraded / undegraded (6,; ones for a network without a
    noise head)."""
    e0, e1, v0, v1 = [], [], [], []
    for name, seq in seqs.items():
        degraded, _ = degrade_sequence(seq, SWEEP["missing_images"].at(burst), degradation_seed(seed_name, name))
        out0, out1 = outputs(model, seq), outputs(model, degraded)
        features = torch.cat([camera_features(i).flatten(0, 1) for (i, _), _, _ in window_batches(degraded, 10, 16)])
        repeated = features[:, 1] > 0 if caught_up else features[:, 0] == 1
        y = seq.targets.double()
        e0.append((out0[:, :6] - y)[repeated])
        e1.append((out1[:, :6] - y)[repeated])
        if out0.shape[1] == 12:
            v0.append(out0[repeated, 6:].exp())
            v1.append(out1[repeated, 6:].exp())
    e0, e1 = torch.cat(e0), torch.cat(e1)
    ratio = (e1.pow(2).mean(0) / e0.pow(2).mean(0)).sqrt()
    std = (torch.cat(v1).mean(0) / torch.cat(v0).mean(0)).sqrt() if v0 else torch.ones(6, dtype=ratio.dtype)
    return len(e0), ratio, std


@torch.no_grad()
def window_repeat_ratios(model, seqs: dict, burst: int, seed_name: str, least: int = 20
                         ) -> dict[int, tuple[int, torch.Tensor]]:
    """Every interval of ``seqs`` under missing images (bursts of ``burst``), grouped by the number k of repeated
    intervals in its window: k → (intervals, RMS error degraded / undegraded (6,)), groups of ≥ ``least``."""
    e0, e1, counts = [], [], []
    for name, seq in seqs.items():
        degraded, _ = degrade_sequence(seq, SWEEP["missing_images"].at(burst), degradation_seed(seed_name, name))
        y = seq.targets.double()
        e0.append(outputs(model, seq)[:, :6] - y)
        e1.append(outputs(model, degraded)[:, :6] - y)
        counts.append(torch.cat([camera_features(i)[..., 3].flatten() for (i, _), _, _ in
                                 window_batches(degraded, 10, 16)]).expm1().round().long())
    e0, e1, k = torch.cat(e0), torch.cat(e1), torch.cat(counts)
    return {int(c): (int((k == c).sum()), (e1[k == c].pow(2).mean(0) / e0[k == c].pow(2).mean(0)).sqrt())
            for c in k.unique().tolist() if (k == c).sum() >= least}


@torch.no_grad()
def blur_shift(model, seqs: dict, sigma: float) -> dict[str, torch.Tensor]:
    """On the intervals the sweep's noise + blur of ``sigma`` px hit, pooled over ``seqs``: ``motion`` mean |μ|
    degraded / undegraded, ``bias`` and ``nominal_bias`` the mean error, ``error`` the RMS error ratio and ``std``
    the noise std ratio (ones without a noise head), each (6,)."""
    e0, e1, m0, m1, v0, v1 = [], [], [], [], [], []
    for name, seq in seqs.items():
        degraded, hits = degrade_sequence(seq, SWEEP["noise_blur"].at(sigma), degradation_seed("noise_blur", name))
        hit = hits.interval("any")
        out0, out1, y = outputs(model, seq)[hit], outputs(model, degraded)[hit], seq.targets.double()[hit]
        e0.append(out0[:, :6] - y)
        e1.append(out1[:, :6] - y)
        m0.append(out0[:, :6].abs())
        m1.append(out1[:, :6].abs())
        v0.append(out0[:, 6:].exp() if out0.shape[1] == 12 else torch.ones_like(y))
        v1.append(out1[:, 6:].exp() if out1.shape[1] == 12 else torch.ones_like(y))
    e0, e1 = torch.cat(e0), torch.cat(e1)
    return {"motion": torch.cat(m1).mean(0) / torch.cat(m0).mean(0), "bias": e1.mean(0), "nominal_bias": e0.mean(0),
            "error": (e1.pow(2).mean(0) / e0.pow(2).mean(0)).sqrt(),
            "std": (torch.cat(v1).mean(0) / torch.cat(v0).mean(0)).sqrt()}


@torch.no_grad()
def gyro_agreement(model, seqs: dict, biases: list[float]
                   ) -> tuple[torch.Tensor, list[tuple[float, torch.Tensor, torch.Tensor]]]:
    """R² (3,) of the true rotations (pitch, yaw, roll) on the mean gyroscope rate per interval (a least-squares
    map A on the undegraded ``seqs``), and per bias: the RMS of the predicted rotation minus ``A·ω`` and the RMS
    rotation error, degraded / undegraded (3,) each."""
    def run(s: dict) -> tuple[torch.Tensor, torch.Tensor]:
        mu = torch.cat([outputs(model, q)[:, 3:6] for q in s.values()])
        return mu, torch.cat([q.imu[..., 3:].mean(1).double() for q in s.values()])

    y = torch.cat([q.targets.double()[:, 3:6] for q in seqs.values()])
    mu0, g0 = run(seqs)
    A = torch.linalg.lstsq(g0, y).solution  # (3, 3): y ≈ g A
    r2 = 1 - (y - g0 @ A).pow(2).mean(0) / y.var(0)
    rows = []
    for bias in biases:
        degraded = {n: degrade_sequence(q, SWEEP["gyro_bias"].at(bias), degradation_seed("gyro_bias", n))[0]
                    for n, q in seqs.items()}
        mu1, g1 = run(degraded)
        rms = lambda v: v.pow(2).mean(0).sqrt()  # noqa: E731
        rows.append((bias, rms(mu1 - g1 @ A) / rms(mu0 - g0 @ A), rms(mu1 - y) / rms(mu0 - y)))
    return r2, rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-root", required=True)
    p.add_argument("--checkpoints", required=True)
    p.add_argument("--model", default="mha_nll")
    p.add_argument("--half", type=int, default=25)
    p.add_argument("--repeat-bursts", type=int, nargs="*", default=[3, 10])
    p.add_argument("--blur", type=float, nargs="*", default=[4.0, 12.0, 24.0],
                   help="blur σ (px) on the test sequences")
    p.add_argument("--gyro-bias", type=float, nargs="*", default=[0.005, 0.02, 0.05],
                   help="rad/s, on the test sequences")
    args = p.parse_args()
    data = Data.load(args.data_root, "tiny", progress=False)
    model = load_model(Path(args.checkpoints) / f"{args.model}.pt")
    print("per sequence and output (" + " ".join(POSE_LABELS) + "): RMS error | mean error | slow share")
    pooled = []
    for split, seqs in (("test", data.test), ("val", data.val)):
        for name, seq in seqs.items():
            out = outputs(model, seq)
            e = out[:, :6] - seq.targets.double()
            fmt = lambda v: " ".join(f"{x:.3g}" for x in v.tolist())  # noqa: E731
            print(f"  {split} {name}: {fmt(e.pow(2).mean(0).sqrt())} | {fmt(e.mean(0))} | "
                  f"{fmt(slow_share(e, args.half))}")
            if split == "test":
                pooled.append((e, out, seq.targets.double()))
    e = torch.cat([x[0] for x in pooled]).abs()
    out = torch.cat([x[1] for x in pooled])
    y = torch.cat([x[2] for x in pooled])
    print("Spearman(|error|, feature) on the nominal test frames, per output:")
    features = {"predicted |motion|": out[:, :6].abs(), "true |motion|": y.abs()}
    if out.shape[1] == 12:
        features["noise std"] = (0.5 * out[:, 6:]).exp()
    for label, f in features.items():
        rho = [spearmanr(e[:, d], f[:, d]).statistic for d in range(6)]
        print(f"  {label}: " + " ".join(f"{r:+.2f}" for r in rho))
    print("repeated frames under missing images: RMS error degraded / undegraded on them | noise std ratio")
    for burst in args.repeat_bursts:
        for split, seqs, seed_name in (("val", data.val, "vision"), ("test", data.test, "missing_images")):
            for caught_up, what in ((False, "frames"), (True, "caught-up frames")):
                n, ratio, std = repeated_frame_ratios(model, seqs, burst, seed_name, caught_up)
                print(f"  bursts of {burst}, {split} ({n} {what}): " + " ".join(f"{x:.2f}" for x in ratio.tolist())
                      + " | " + " ".join(f"{x:.2f}" for x in std.tolist()))
    print("every interval by its window's repeated intervals k: RMS error degraded / undegraded")
    for burst in args.repeat_bursts:
        for split, seqs, seed_name in (("val", data.val, "vision"), ("test", data.test, "missing_images")):
            groups = window_repeat_ratios(model, seqs, burst, seed_name)
            print(f"  bursts of {burst}, {split}: " + "; ".join(
                f"k={k} ({n}): " + " ".join(f"{x:.2f}" for x in r.tolist()) for k, (n, r) in groups.items()))
    print("noise + blur on the test sequences, hit intervals: |motion| ratio | mean error degraded (undegraded) | "
          "RMS error ratio | noise std ratio")
    for sigma in args.blur:
        r = blur_shift(model, data.test, sigma)
        fmt = lambda v, d=2: " ".join(f"{x:.{d}f}" for x in v.tolist())  # noqa: E731
        print(f"  σ = {sigma:g} px: {fmt(r['motion'], 3)} | {fmt(r['bias'], 4)} ({fmt(r['nominal_bias'], 4)}) | "
              f"{fmt(r['error'])} | {fmt(r['std'])}")
    if args.gyro_bias:
        r2, rows = gyro_agreement(model, data.test, args.gyro_bias)
        print("gyroscope bias on the test sequences (pitch yaw roll): R² of the true rotation on the gyroscope "
              f"{' '.join(f'{x:.4f}' for x in r2.tolist())}; per bias, (rotation − A·ω) RMS ratio | RMS error ratio")
        for bias, agreement, error in rows:
            print(f"  {bias:g} rad/s: " + " ".join(f"{x:.2f}" for x in agreement.tolist()) + " | "
                  + " ".join(f"{x:.2f}" for x in error.tolist()))


if __name__ == "__main__":
    main()
