"""Could the VIO noise head see a failing camera, and does the tuned (N, τ) matter? Two checks on a demo's output.

    python benchmarks/bench_vio_noise_head.py --data-root vio_out/synthetic --checkpoints vio_out/checkpoints
    python benchmarks/bench_vio_noise_head.py --posterior vio_out/uncertainty/main/posterior.pt --tune-trials 40

**Noise-head features.** ``noise_head.fit_noise_head`` refits ``mha_nll``'s six log-variances as a power law
in the predicted motion, ``s = c₀ + G log(|μ| + ε)`` (row ``motion``, the demo's). Here the same kind of fit
(``noise_head.fit_noise_map``: penalised Gaussian NLL, penalty per output by leave-one-sequence-out on the
validation windows the training used) is also made from three other feature sets — the pose head's input
``h`` (the core LSTM's output; the demo's noise head until this release); the visual encoder's output ``v``
for the frame pair; both — with the means frozen, and all are judged on the test sequences:

- how well each feature set tells a corrupted interval from a clean one (test AUC of a logistic regression
  trained on the validation windows, per vision corruption);
- the noise alone on the nominal test frames: NLL (nats per output, with ½ log 2π) and Spearman(|error|, std)
  per output;
- per vision corruption, on the intervals it hit: the predicted noise std degraded / nominal (mean over the
  six outputs, and tz), beside the error ratio on tz; and first, the root-mean-square error degraded /
  nominal per output there — what an honest std could rise by;
- before the fits, on the nominal test frames and on the mixed validation windows the noise is fitted on: each
  output's Spearman(|error|, |predicted motion|) and Spearman(|error|, |true motion|), which say whether a motion
  gain learnt on validation can carry to the test sequences (only where the two splits agree in sign); then the
  same per drive (each nominal validation end and test sequence alone), beside Spearman(|error|, the demo's
  noise std), which says whether a relation holds from one drive to the next or only pooled.

**Tuning landscape** (``--posterior``): the demo's posterior (``uncertainty/main/posterior.pt``) re-tuned from the
fit's default (N, τ) by validation NLL with ``--tune-trials`` Optuna trials, the same objective and samples
as the demo; prints the best trials with their objective values, so the demo's 15-trial choice can be put
beside a longer search.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch
from scipy.stats import rankdata, spearmanr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import laplace_toolkit as lt  # noqa: E402
from examples.vio_mha.data.degrade import CORRUPTIONS, degrade_split  # noqa: E402
from examples.vio_mha.evaluate import window_batches  # noqa: E402
from examples.vio_mha.noise_head import fit_motion_noise, fit_noise_map, motion_features, sequence_groups  # noqa: E402
from examples.vio_mha.pipeline import Data  # noqa: E402
from examples.vio_mha.train import eval_loader, get_train_config, load_model  # noqa: E402

FEATURE_SETS = ("motion", "h", "v", "hv")


class Capture:
    """Forward hooks that keep the pose head's input h (n, k) and the visual encoder's output v (n, m)."""

    def __init__(self, model):
        self.h: list[torch.Tensor] = []
        self.v: list[torch.Tensor] = []
        model.head.register_forward_hook(lambda _m, i, _o: self.h.append(i[0].flatten(0, -2)))
        model.visual.register_forward_hook(lambda _m, _i, o: self.v.append(o.flatten(1)))

    def take(self, mu: torch.Tensor) -> dict[str, torch.Tensor]:
        h, v = torch.cat(self.h).double(), torch.cat(self.v).double()
        self.h, self.v = [], []
        return {"h": h, "v": v, "hv": torch.cat([h, v], 1), "mu": mu}


@torch.no_grad()
def run(model, capture: Capture, batches) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Features of every frame of ``batches`` ((images, imu), targets, …) and the residuals (n, 6)."""
    means, residuals = [], []
    for (images, imu), y, *_ in batches:
        mu = model.poses(model(images, imu))
        means.append(mu.flatten(0, -2))
        residuals.append((mu - y).flatten(0, -2))
    return capture.take(torch.cat(means).double()), torch.cat(residuals).double()


def auc(labels: torch.Tensor, score: torch.Tensor) -> float:
    """Area under the ROC curve of ``score`` for boolean ``labels`` (rank form)."""
    r = torch.from_numpy(rankdata(score.numpy()))
    p, n = int(labels.sum()), int((~labels).sum())
    return float((r[labels].sum() - p * (p + 1) / 2) / (p * n))


def logistic(x: torch.Tensor, labels: torch.Tensor, penalty: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights (k,), bias of an L2-penalised logistic regression of ``labels`` (n,) on x (n, k) (L-BFGS)."""
    w = torch.zeros(x.shape[1], dtype=x.dtype, requires_grad=True)
    b = torch.zeros((), dtype=x.dtype, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=500, line_search_fn="strong_wolfe")
    t = labels.to(x.dtype)

    def objective():
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(x @ w + b, t) + 0.5 * penalty * (w ** 2).sum()
        loss.backward()
        return loss

    opt.step(objective)
    return w.detach(), b.detach()


@torch.no_grad()
def per_sequence(model, data) -> None:
    """Per nominal validation end and test sequence: Spearman(|error|, |predicted motion|) and Spearman(|error|,
    the network's noise std) per output — whether a relation holds from one drive to the next, or only pooled."""
    print("per sequence, nominal frames: Spearman(|error|, |predicted motion|) | Spearman(|error|, the demo's noise "
          "std), six outputs")
    for split, seqs in (("val", data.val), ("test", data.test)):
        for name, seq in seqs.items():
            out = torch.cat([model(*b[0]).flatten(0, -2) for b in window_batches(seq, 10, 16)])
            y = torch.cat([b[1].flatten(0, -2) for b in window_batches(seq, 10, 16)])
            mu, s = model.poses(out), out[:, 6:]
            error = (mu - y).abs()
            on_mu = [spearmanr(error[:, d], mu[:, d].abs())[0] for d in range(6)]
            on_noise = [spearmanr(error[:, d], s[:, d])[0] for d in range(6)]
            print(f"  {split:<4} {name:<7} ({len(y):>3} frames) {' '.join(f'{v:+.2f}' for v in on_mu)} | "
                  f"{' '.join(f'{v:+.2f}' for v in on_noise)}")


def noise_features(args) -> None:
    data = Data.load(args.data_root, "tiny", progress=False)
    model = load_model(Path(args.checkpoints) / "mha_nll.pt").eval()
    capture = Capture(model)
    val = eval_loader(data.mixed("val"), get_train_config("tiny").val_window)
    fit_x, fit_r = run(model, capture, val)
    groups = sequence_groups(val)
    # per vision corruption: validation windows of that corruption alone, to train the detector
    detect = {}
    for cond in CORRUPTIONS:
        seqs, hits = degrade_split(data.val, cond)
        x, _ = run(model, capture, (b[:2] for s in seqs.values() for b in window_batches(s, 10, 16)))
        detect[cond] = (x, torch.cat([hits[n].interval("any") for n in seqs]))
    test = {"nominal": (data.test, None)}
    for cond in (*CORRUPTIONS, "vision"):
        test[cond] = degrade_split(data.test, cond)
    measured = {}
    for cond, (seqs, hits) in test.items():
        x, r = run(model, capture, (b[:2] for s in seqs.values() for b in window_batches(s, 10, 16)))
        mask = None if hits is None else torch.cat([hits[n].interval("any") for n in seqs])
        measured[cond] = (x, r, mask)
    x_nom, r_nom, _ = measured["nominal"]
    ceiling = []
    for cond in (*CORRUPTIONS, "vision"):
        _, rd, mask = measured[cond]
        rms = (rd[mask] ** 2).mean(0).sqrt() / (r_nom[mask] ** 2).mean(0).sqrt()
        ceiling.append(f"{cond} {rms.mean():.3f} ({' '.join(f'{x:.2f}' for x in rms)})")
    print("rms error degraded / nominal on the hit intervals, mean over the outputs (per output) — what an honest "
          f"std can rise by: {'; '.join(ceiling)}")
    # the same on the validation windows the noise is fitted on, and against the true motion |y| = |μ − r| on both:
    # a gain fitted on validation carries to the test frames only where the two agree in sign
    for frames, x, r in (("nominal test", x_nom, r_nom), ("mixed validation", fit_x, fit_r)):
        on_mu = [spearmanr(r[:, d].abs(), x["mu"][:, d].abs())[0] for d in range(6)]
        on_true = [spearmanr(r[:, d].abs(), (x["mu"][:, d] - r[:, d]).abs())[0] for d in range(6)]
        print(f"{frames} frames: Spearman(|error|, |predicted motion|) {' '.join(f'{v:+.2f}' for v in on_mu)}; "
              f"(|error|, |true motion|) {' '.join(f'{v:+.2f}' for v in on_true)}")
    per_sequence(model, data)
    capture.h, capture.v = [], []  # per_sequence's forwards are not features of the fits below
    print("noise head refitted from each feature set (mha_nll, means frozen; test sequences)")
    for name in FEATURE_SETS:
        if name == "motion":  # the motion power law alone (fit_noise_head adds the sensor features since)
            floor, gain, constant, info = fit_motion_noise(fit_x["mu"], fit_r ** 2, groups)
            chosen = info["penalties"]

            def features(x, floor=floor):
                return motion_features(x["mu"], floor)

            def log_var(x, gain=gain, constant=constant, features=features):
                return features(x) @ gain.T + constant
        else:
            mean, std = fit_x[name].mean(0), fit_x[name].std(0).clamp_min(1e-6)
            w, b, chosen = fit_noise_map((fit_x[name] - mean) / std, fit_r ** 2, groups)

            def features(x, name=name):
                return x[name]

            def log_var(x, name=name, mean=mean, std=std, w=w, b=b):
                return ((x[name] - mean) / std) @ w + b
        s = log_var(x_nom)
        nll = (0.5 * (math.log(2 * math.pi) + s + r_nom ** 2 * torch.exp(-s))).mean().item()
        rho = [spearmanr(r_nom[:, d].abs(), s[:, d])[0] for d in range(6)]
        width = features(fit_x).shape[1]
        extra = f"; floor {info['floor_fraction']:g} × mean|μ|" if name == "motion" else ""
        print(f"  {name:<6} ({width} features; penalties {' '.join(f'{p:g}' for p in chosen)}{extra})")
        print(f"      nominal: noise NLL {nll:.3f}; Spearman {' '.join(f'{v:+.2f}' for v in rho)}")
        aucs = []
        for cond, (xd, labels) in detect.items():
            fd = features(xd)
            mu, sd = fd.mean(0), fd.std(0).clamp_min(1e-6)
            wl, bl = logistic((fd - mu) / sd, labels)
            xt, _, mask = measured[cond]
            aucs.append(f"{cond} {auc(mask, ((features(xt) - mu) / sd) @ wl + bl):.2f}")
        print(f"      AUC of detecting the corruption: {', '.join(aucs)}")
        ratios = []
        for cond in (*CORRUPTIONS, "vision"):
            xd, rd, mask = measured[cond]
            ratio = (log_var(xd)[mask] / 2).exp().mean(0) / (s[mask] / 2).exp().mean(0)
            err = rd[mask].abs().mean(0) / r_nom[mask].abs().mean(0)
            ratios.append(f"{cond} {ratio.mean():.3f} (tz {ratio[2]:.2f}, error {err[2]:.2f})")
        print(f"      noise std degraded / nominal on the hit intervals: {'; '.join(ratios)}")


def tuning_landscape(args) -> None:
    data = Data.load(args.data_root, "tiny", progress=False)
    model = load_model(Path(args.checkpoints) / "mha_nll.pt")
    post = lt.load_posterior(args.posterior, model)
    tuned = (post.scale, post.prior_precision)
    post.scale, post.prior_precision = args.start_n, args.start_tau
    t0 = time.perf_counter()
    result = lt.tune(post, eval_loader(data.val, 10), n_trials=args.tune_trials, objective="nll", n_samples=10,
                     seed=args.seed, progress=False, method="mc")
    trials = sorted((t for t in result.study.trials if t.value is not None), key=lambda t: t.value)
    print(f"tuning landscape: {args.tune_trials} trials ({result.sampler}, seed {args.seed}, "
          f"{time.perf_counter() - t0:.0f} s); the saved posterior's N = {tuned[0]:.3g}, τ = {tuned[1]:.3g}")
    print("  trial        N        τ   val NLL")
    for t in trials[:args.show] + [None] + trials[-3:]:
        if t is None:
            print("  ...")
            continue
        print(f"  {t.number:>5} {10 ** t.params['log10_scale']:>8.3g} {10 ** t.params['log10_prior']:>8.3g} "
              f"{t.value:>9.4f}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-root", default="vio_out/synthetic")
    p.add_argument("--checkpoints", default="vio_out/checkpoints")
    p.add_argument("--posterior", help="a saved posterior of mha_nll: run the tuning landscape instead")
    p.add_argument("--tune-trials", type=int, default=40)
    p.add_argument("--start-n", type=float, default=312.0, help="the N tuning starts from (the demo's default)")
    p.add_argument("--start-tau", type=float, default=1.0, help="the τ tuning starts from")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--show", type=int, default=8, help="best trials to print")
    args = p.parse_args(argv)
    if args.posterior:
        tuning_landscape(args)
    else:
        noise_features(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
