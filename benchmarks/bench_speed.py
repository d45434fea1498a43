"""The speed table: every fit, prediction and tuning trial against its floor and laplace-torch, one command.

The fits compared with laplace-torch take ``GaussianLikelihood()`` (unit noise), the GGN / Fisher laplace-torch
computes with its default σ = 1; the row "default fit" is ``fit_laplace(model, loader)`` itself, whose
default likelihood takes one extra forward pass over the data for the noise ratios between outputs.

    python benchmarks/bench_speed.py [--repeats 5] [--rounds 2] [--threads 2] [--only PREFIX] [--no-peer] [--collated]

Every case runs in its own fresh Python process (``--worker CASE``), which builds the workload from its
seed: identical data and weights in every process (checked by a checksum). Inside a process the case and
its floor are timed alternately, ``--repeats`` times each after one warm-up of both, so the ratio to the
floor is from one invocation under the same load. A case and its laplace-torch counterpart run in
``--rounds`` rounds, alternating which goes first, and their ratio is that of the medians over all
rounds. Floors: one forward+backward pass over the training data (``fwd+bwd``), 30 plain forward passes
over the test inputs (``30 fwd``), one forward plus one batched backward over the output's unit vectors
(``output Jacobian``, the GLM predictive's floor), one validation predict (``val predict``) and the diagonal GLM
predictive of the same posterior (``GLM diag``, the floor of ``predict(..., covariance=True)``); the plain GLM / MC
predict of the same posterior (``GLM predict``, ``MC predict``) is the floor of the UCB's input gradient by
``predict(..., differentiable=True)``.

The workloads' loaders are ``DataLoader`` s over a ``TensorDataset``, which this library reads by slicing
(``batches.loader_items``) while the floors and laplace-torch iterate the loader, collating sample by sample.
``--collated`` gives every loader a collate function of its own, so every system (and floor) collates: the
comparison of the arithmetic alone.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

sys.path.insert(0, str(Path(__file__).parent))
import workloads as W  # noqa: E402

HERE = Path(__file__).resolve()


@dataclass
class Case:
    """What one worker times: ``fn`` against ``floor`` (``per`` divides ``fn``'s time, e.g. trials per call)."""

    fn: Callable[[], object]
    floor: Callable[[], object]
    checksum: float
    per: int = 1


def _fit(model, loader, **kw):
    import laplace_toolkit as lt

    return lt.fit_laplace(model, loader, progress=False, **kw)


def _unit_fit(model, loader, **kw):
    """A fit with unit noise, ``GaussianLikelihood()``: the GGN / Fisher laplace-torch computes (σ = 1)."""
    import laplace_toolkit as lt

    return _fit(model, loader, likelihood=lt.GaussianLikelihood(), **kw)


def _ucb_gradient(post, X, method: str):
    """The acquisition step of Bayesian optimisation: ``∂ Σ (mean + 2·std) / ∂X`` (``differentiable=True``)."""
    x = X.clone().requires_grad_(True)
    pred = post.predict(x, method=method, differentiable=True)
    return torch.autograd.grad((pred.mean + 2 * pred.std).sum(), x)[0]


def _peer_fit(model, loader, structure: str, stochastic: bool):
    from laplace import Laplace
    from laplace.curvature import BackPackGGN

    la = Laplace(model, "regression", subset_of_weights="all", hessian_structure=structure,
                 backend=BackPackGGN, backend_kwargs={"stochastic": stochastic})
    la.fit(loader, progress_bar=False)
    return la


def _tune_trials(post, val, sampler_name: str, n: int = 40) -> float:
    """Seconds per trial of ``tune(post, val, objective="nll", n_trials=n)``: the mean duration of its trials."""
    import laplace_toolkit as lt

    sampler = None if sampler_name == "default" else _sampler(sampler_name)
    res = lt.tune(post, val, objective="nll", n_trials=n, progress=False, sampler=sampler)
    post.scale, post.prior_precision = 1.0, 1.0
    return statistics.mean(t.duration.total_seconds() for t in res.study.trials)


def _sampler(name: str):
    import optuna

    return {"gp": lambda: optuna.samplers.GPSampler(seed=0),
            "gp-deterministic": lambda: optuna.samplers.GPSampler(seed=0, deterministic_objective=True),
            "tpe": lambda: optuna.samplers.TPESampler(seed=0)}[name]()


def make_case(name: str) -> Case:
    """Build case ``name`` ("mlp.ours.fit.diag.mc", "seq.peer.fit.kron.exact", "mlp.ours.trial.gp", …)."""
    parts = name.split(".")
    if parts[0] == "mlp":
        model, loader, Xt = W.mlp_workload()
        check = W.checksum(model, loader)
        fb = lambda: W.fwd_bwd(model, loader)  # noqa: E731
        f30 = lambda: W.forwards(model, Xt, 30)  # noqa: E731
        system, what = parts[1], parts[2]
        if what == "fit":
            s, f = parts[3], parts[4]
            if system == "peer":
                return Case(lambda: _peer_fit(model, loader, s, f == "mc"), fb, check)
            if s == "default":  # the one call: the residual pass for the noise ratios, then KFAC
                return Case(lambda: _fit(model, loader), fb, check)
            return Case(lambda: _unit_fit(model, loader, structure=s, fisher=f), fb, check)
        if what == "predict":
            kind = parts[3]
            if system == "peer":
                la = _peer_fit(model, loader, "diag", False)
                return Case(lambda: la(Xt, pred_type="nn", link_approx="mc", n_samples=30), f30, check)
            post = _fit(model, loader, structure=parts[4])
            if kind == "glm":
                return Case(lambda: post.predict(Xt, method="glm"), lambda: W.output_jacobian(model, Xt), check)
            if kind == "glmcov":  # the D×D covariance against the diagonal GLM predictive of the same posterior
                return Case(lambda: post.predict(Xt, method="glm", covariance=True),
                            lambda: post.predict(Xt, method="glm"), check)
            if kind in ("glmdiff", "mcdiff"):  # the UCB gradient against the plain predict of the same posterior
                method = kind.removesuffix("diff")
                return Case(lambda: _ucb_gradient(post, Xt, method), lambda: post.predict(Xt, method=method), check)
            return Case(lambda: post.predict(Xt, n_samples=30, method="mc"), f30, check)
        if what == "sample":
            post = _fit(model, loader, structure=parts[3])
            diag = _fit(model, loader, structure="diag")
            return Case(lambda: post.sample_stacked(30), lambda: diag.sample_stacked(30), check)
        if what == "trial":
            post = _fit(model, loader, structure="diag")
            val = W.validation_batches(model, Xt)
            n = 40
            return Case(lambda: _tune_trials(post, val, parts[3], n), lambda: post.predict_loader(val), check)
    if parts[0] in ("seq", "cnn", "vio"):
        model, loader = {"seq": W.seq_workload, "cnn": W.cnn_workload, "vio": W.vio_workload}[parts[0]]()
        check = W.checksum(model, loader)
        fb = lambda: W.fwd_bwd(model, loader)  # noqa: E731
        system, what = parts[1], parts[2]
        if what == "fit":
            s, f = parts[3], parts[4]
            if system == "peer":
                return Case(lambda: _peer_fit(model, loader, s, f == "mc"), fb, check)
            return Case(lambda: _unit_fit(model, loader, structure=s, fisher=f), fb, check)
        if what == "predict":
            post = _fit(model, loader)
            x = torch.cat([x for x, _ in loader])[:256]
            return Case(lambda: post.predict(x), lambda: W.output_jacobian(model, x), check)
    raise ValueError(f"unknown case {name!r}")


def worker(name: str, repeats: int) -> dict:
    """Time case ``name`` in this process: floor and case alternately, after one warm-up of each."""
    case = make_case(name)
    out: dict = {"case": name, "checksum": case.checksum}
    try:
        case.floor()
        measured = case.fn()
        times, floors = [], []
        for _ in range(repeats):
            t = time.perf_counter()
            case.floor()
            floors.append(time.perf_counter() - t)
            t = time.perf_counter()
            measured = case.fn()
            times.append((time.perf_counter() - t) / case.per)
            if isinstance(measured, float):  # the case reports its own per-item time (tuning trials)
                times[-1] = measured
    except Exception as e:  # noqa: BLE001 - a peer that refuses a model: report its message
        out["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:64]}"
        return out
    out["times"], out["floors"] = times, floors
    return out


def run_worker(name: str, repeats: int, threads: int) -> dict:
    cmd = [sys.executable, str(HERE), "--worker", name, "--repeats", str(repeats), "--threads", str(threads)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode or not lines:
        return {"case": name, "error": (proc.stderr.strip().splitlines() or ["no output"])[-1][:120]}
    return json.loads(lines[-1])


#: (label, our case, laplace-torch's case or None, floor name, target: (against, bound) or None); ``against`` is
#: "peer", "floor", "trial", or an earlier row's case (its median time)
ROWS: list[tuple[str, str, str | None, str, tuple[str, float] | None]] = [
    ("MLP diag fisher=exact fit", "mlp.ours.fit.diag.exact", "mlp.peer.fit.diag.exact", "fwd+bwd", ("peer", 0.7)),
    ("MLP diag fisher=mc fit", "mlp.ours.fit.diag.mc", "mlp.peer.fit.diag.mc", "fwd+bwd", ("floor", 1.3)),
    ("MLP diag fisher=empirical fit", "mlp.ours.fit.diag.empirical", None, "fwd+bwd", None),
    ("MLP KFAC fisher=exact fit", "mlp.ours.fit.kfac.exact", "mlp.peer.fit.kron.exact", "fwd+bwd", ("peer", 0.5)),
    ("MLP KFAC fisher=mc fit", "mlp.ours.fit.kfac.mc", "mlp.peer.fit.kron.mc", "fwd+bwd", ("peer", 0.5)),
    ("MLP EKFAC fisher=exact fit", "mlp.ours.fit.ekfac.exact", None, "fwd+bwd", ("mlp.ours.fit.kfac.exact", 3.0)),
    ("MLP EKFAC fisher=mc fit", "mlp.ours.fit.ekfac.mc", None, "fwd+bwd", ("mlp.ours.fit.kfac.mc", 3.0)),
    ("MLP default fit (fit_laplace(model, loader))", "mlp.ours.fit.default.default", None, "fwd+bwd", None),
    ("MLP predict(n_samples=30, method='mc'), diag", "mlp.ours.predict.mc.diag", "mlp.peer.predict.mc.diag",
     "30 fwd", ("floor", 1.2)),
    ("MLP predict, GLM (the default), KFAC", "mlp.ours.predict.glm.kfac", None, "output Jacobian", None),
    ("MLP predict, GLM 6×6 covariance, KFAC", "mlp.ours.predict.glmcov.kfac", None, "GLM diag", ("floor", 2.0)),
    ("MLP predict, GLM 6×6 covariance, diag", "mlp.ours.predict.glmcov.diag", None, "GLM diag", ("floor", 2.0)),
    ("MLP UCB input gradient, GLM, KFAC", "mlp.ours.predict.glmdiff.kfac", None, "GLM predict", None),
    ("MLP UCB input gradient, MC, KFAC", "mlp.ours.predict.mcdiff.kfac", None, "MC predict", None),
    ("MLP sample(30) KFAC (floor: sample(30) diag)", "mlp.ours.sample.kfac", None, "sample diag", None),
    ("MLP tuning trial, default sampler", "mlp.ours.trial.default", None, "val predict", ("trial", 1.2)),
    ("seq diag fisher=mc fit", "seq.ours.fit.diag.mc", "seq.peer.fit.diag.mc", "fwd+bwd", ("floor", 3.0)),
    ("seq KFAC fisher=mc fit", "seq.ours.fit.kfac.mc", "seq.peer.fit.kron.mc", "fwd+bwd", ("floor", 3.5)),
    ("seq diag fisher=exact fit (60 outputs per window)", "seq.ours.fit.diag.exact", "seq.peer.fit.diag.exact",
     "fwd+bwd", None),
    ("seq predict, GLM (the default), 256 windows", "seq.ours.predict.glm", None, "output Jacobian", None),
    ("CNN diag fisher=exact fit", "cnn.ours.fit.diag.exact", "cnn.peer.fit.diag.exact", "fwd+bwd", None),
    ("CNN diag fisher=mc fit", "cnn.ours.fit.diag.mc", "cnn.peer.fit.diag.mc", "fwd+bwd", None),
    ("CNN KFAC fisher=mc fit", "cnn.ours.fit.kfac.mc", "cnn.peer.fit.kron.mc", "fwd+bwd", None),
    ("VIO tiny MHA diag fisher=mc fit (10 batches)", "vio.ours.fit.diag.mc", None, "fwd+bwd", None),
]


def _median(r: dict, key: str) -> float:
    return statistics.median(r[key])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats per process (medians of these)")
    ap.add_argument("--rounds", type=int, default=2, help="processes per case, alternating order with the peer")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--only", default="", help="rows whose our-case name starts with this")
    ap.add_argument("--no-peer", action="store_true", help="skip laplace-torch")
    ap.add_argument("--collated", action="store_true",
                    help="every loader collates sample by sample (no system reads the TensorDataset by slicing)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.collated:
        os.environ[W.COLLATED] = "1"  # the workers inherit it
    if args.worker:
        print(json.dumps(worker(args.worker, args.repeats)))
        return
    gpu = "a GPU is present, but this table is of the CPU" if torch.cuda.is_available() else "no GPU on this machine"
    print(f"{args.threads} threads, {args.repeats} repeats × {args.rounds} fresh processes per case; "
          f"torch {torch.__version__}, device cpu ({gpu})"
          + ("; loaders collated sample by sample (--collated)" if args.collated else ""))
    print(f"{'case':<50} {'ours':>9} {'/ floor':>16} {'laplace-torch':>14} {'ours/peer':>9}  target")
    checks: dict[str, set[float]] = {}
    timed: dict[str, float] = {}
    for label, ours, peer, floor_name, target in ROWS:
        if not ours.startswith(args.only):
            continue
        results: dict[str, list[dict]] = {ours: [], **({peer: []} if peer and not args.no_peer else {})}
        for r in range(args.rounds):
            order = list(results) if r % 2 == 0 else list(results)[::-1]
            for name in order:
                results[name].append(run_worker(name, args.repeats, args.threads))
        merged = {}
        for name, runs in results.items():
            errs = [x["error"] for x in runs if "error" in x]
            if errs:
                merged[name] = errs[0]
                continue
            checks.setdefault(name.split(".")[0], set()).update(round(x["checksum"], 6) for x in runs)
            merged[name] = {"times": [t for x in runs for t in x["times"]],
                            "floors": [t for x in runs for t in x["floors"]]}
        o = merged[ours]
        if isinstance(o, str):
            print(f"{label:<50} error: {o}")
            continue
        t, fl = _median(o, "times"), _median(o, "floors")
        timed[ours] = t
        line = f"{label:<50} {t * 1e3:7.1f}ms {t / fl:6.2f}× {floor_name:<8}"
        p = merged.get(peer) if peer else None
        ratio = None
        if isinstance(p, dict):
            tp = _median(p, "times")
            ratio = t / tp
            line += f" {tp * 1e3:11.1f}ms {ratio:8.2f}×"
        elif isinstance(p, str):
            line += f"  laplace-torch: {p}"
        else:
            line += " " * 25
        if target:
            against, bound = target
            if against == "peer":
                value = ratio
                text = f"≤ {bound}× laplace-torch"
            elif against in timed or "." in against:  # an earlier row of this invocation
                value = t / timed[against] if against in timed else None
                text = f"≤ {bound}× {against}"
            elif against == "trial":
                value = t / (bound * fl + 5e-3) * bound  # ≤ bound·floor + 5 ms ⇔ value ≤ bound
                text = f"≤ {bound}× {floor_name} + 5 ms"
            else:
                value = t / fl
                text = f"≤ {bound}× {floor_name}"
            verdict = "" if value is None else ("met" if value <= bound else "MISSED")
            line += f"  {text}: {verdict}"
        print(line, flush=True)
    for workload, sums in checks.items():
        if len(sums) > 1:
            print(f"WARNING: the {workload} processes built different workloads (checksums {sorted(sums)})")


if __name__ == "__main__":
    main()
