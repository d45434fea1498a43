"""Peak memory of a diagonal fit against the model's parameter memory plus one batch's activations.

    python benchmarks/bench_memory.py

Each measurement runs in a fresh subprocess and reads the peak resident set size (``ru_maxrss``): first
after a warm-up fit of a tiny model (one-time imports and initialisation), building the model and data
and one forward+backward pass of one batch (the baseline, which holds the parameters, their gradients
and one batch's activations), then after ``fit_laplace``. The growth
of the peak during the fit is compared with the parameter memory plus one batch's activations.
Workload: MLP 16→2048→2048→6 (4.2 M parameters, 17 MB), 4,096 samples, batch 256.
"""

from __future__ import annotations

import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, torch
from torch import nn
import laplace_toolkit as lt
torch.set_num_threads(2)
torch.manual_seed(0)
model = nn.Sequential(nn.Linear(16, 2048), nn.Tanh(), nn.Linear(2048, 2048), nn.Tanh(), nn.Linear(2048, 6))
X, Y = torch.randn(4096, 16), torch.randn(4096, 6)
loader = [(X[i:i + 256], Y[i:i + 256]) for i in range(0, 4096, 256)]
# warm up the same code paths on a tiny model first, so one-time imports and initialisation are not counted
tiny = nn.Sequential(nn.Linear(16, 4), nn.Tanh(), nn.Linear(4, 6))
lt.fit_laplace(tiny, loader[:1], structure=sys.argv[1], fisher=sys.argv[2], progress=False)
out = model(X[:256])
((out - Y[:256]) ** 2).sum().backward()
acts = 256 * (16 + 2048 * 4 + 6) * 4  # inputs, pre- and post-activations of both hidden layers, output
del out
peak = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
base = peak()
lt.fit_laplace(model, loader, structure=sys.argv[1], fisher=sys.argv[2], progress=False)
params = sum(p.numel() * p.element_size() for p in model.parameters())
print(json.dumps({"growth": peak() - base, "params": params, "acts": acts}))
"""


def main():
    print("diag fit peak-memory growth, relative to parameter memory + one batch's activations")
    for structure, fisher in (("diag", "mc"), ("diag", "exact"), ("kfac", "mc")):
        r = json.loads(subprocess.run([sys.executable, "-c", CHILD, structure, fisher], capture_output=True,
                                      text=True, check=True).stdout)
        ref = r["params"] + r["acts"]
        print(f"{structure:4} fisher={fisher:5}: growth {r['growth'] / 2**20:7.1f} MiB; params "
              f"{r['params'] / 2**20:.1f} MiB + activations {r['acts'] / 2**20:.1f} MiB = {ref / 2**20:.1f} MiB; "
              f"ratio {r['growth'] / ref:.2f} (target for diag ≤ 3)")


if __name__ == "__main__":
    main()
