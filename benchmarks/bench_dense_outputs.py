"""Dense outputs: the fit and both predictives of a conv encoder–decoder with a 64×64 map per sample.

    python benchmarks/bench_dense_outputs.py [--size 64] [--batch 8] [--timeout 300] [--steps fit:diag:mc,...]

Workload: 1×S×S inputs → Conv(1→16, stride 2) → Conv(16→16, stride 2) → 2× upsample + Conv(16→16) → 2× upsample +
Conv(16→1): a 1×S×S map per sample (S = 64: 4,096 output elements), 4,945 parameters, 4 batches of ``--batch``
samples for the fit, one batch for the predictives. Each step runs in a fresh subprocess (at most ``--timeout``
seconds, address space capped at 12 GiB) and reports its wall time and the growth of the peak resident set
(``ru_maxrss``) over the set-up (imports, model, data, a warm-up of the same step on a 4×4-output model).
Steps: ``fit:<structure>:<fisher>`` (``fisher`` may be ``auto``), and ``glm:<glm_variance>`` / ``mc`` (n_samples = 30)
on a posterior fitted with ``diag, mc`` (the fit not timed): ``glm:exact`` the closed form over K backward vectors,
``glm:sampled`` the JVP estimator, ``glm:auto`` the default's choice.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time, torch
from torch import nn
import laplace_toolkit as lt
resource.setrlimit(resource.RLIMIT_AS, (12 << 30, 12 << 30))
torch.set_num_threads(1)
step, size, batch = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])

def net():
    torch.manual_seed(0)
    return nn.Sequential(nn.Conv2d(1, 16, 3, 2, 1), nn.ReLU(), nn.Conv2d(16, 16, 3, 2, 1), nn.ReLU(),
                         nn.Upsample(scale_factor=2), nn.Conv2d(16, 16, 3, 1, 1), nn.ReLU(),
                         nn.Upsample(scale_factor=2), nn.Conv2d(16, 1, 3, 1, 1))

def data(s):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(4 * batch, 1, s, s, generator=g)
    y = x.roll(1, -1) + 0.1 * torch.randn(x.shape, generator=g)
    return [(x[i:i + batch], y[i:i + batch]) for i in range(0, len(x), batch)]

def run(model, loader):
    kind, *opt = step.split(":")
    if kind == "fit":
        return lt.fit_laplace(model, loader, structure=opt[0], fisher=opt[1], progress=False)
    post = lt.fit_laplace(model, loader, structure="diag", fisher="mc", progress=False)
    x = loader[0][0]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t = time.perf_counter()
    if kind == "mc":
        pred = post.predict(x, method="mc")
    else:
        pred = post.predict(x, method="glm", glm_variance=opt[0])
    return pred, time.perf_counter() - t, peak

run(net(), data(4))  # warm-up: one-time imports and initialisation
model, loader = net(), data(size)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t = time.perf_counter()
out = run(model, loader)
seconds = time.perf_counter() - t
if isinstance(out, tuple):  # a predictive: timed without its fit, memory over the fitted posterior
    _, seconds, base = out
growth = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base
print(json.dumps({"seconds": seconds, "growth_mib": growth / 1024,
                  "params": sum(p.numel() for p in model.parameters())}))
"""

STEPS = ("fit:diag:mc,fit:kfac:mc,fit:full:auto,fit:diag:exact,fit:kfac:exact,fit:full:exact,"
         "mc,glm:auto,glm:sampled,glm:exact")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=64, help="output map side S (S×S outputs per sample)")
    ap.add_argument("--batch", type=int, default=8, help="samples per batch")
    ap.add_argument("--timeout", type=int, default=300, help="seconds per step before it is reported as stopped")
    ap.add_argument("--steps", default=STEPS, help=f"comma-separated steps (default {STEPS})")
    args = ap.parse_args()
    print(f"{args.size}×{args.size} outputs per sample, batch {args.batch}")
    for step in args.steps.split(","):
        try:
            r = subprocess.run([sys.executable, "-c", CHILD, step, str(args.size), str(args.batch)],
                               capture_output=True, text=True, timeout=args.timeout)
        except subprocess.TimeoutExpired:
            print(f"{step:16} stopped after {args.timeout} s", flush=True)
            continue
        if r.returncode != 0:
            last = (r.stderr.strip().splitlines() or ["?"])[-1]
            print(f"{step:16} failed: {last[:160]}", flush=True)
            continue
        m = json.loads(r.stdout.strip().splitlines()[-1])
        print(f"{step:16} {m['seconds']:8.2f} s  peak RSS +{m['growth_mib']:8.1f} MiB  ({m['params']} parameters)",
              flush=True)


if __name__ == "__main__":
    main()
