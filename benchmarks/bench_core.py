"""Core benchmark: diag / KFAC fits, sampling and the MC predictive beside autograd floors and laplace-torch.

    python benchmarks/bench_core.py [--repeats 5] [--no-peer]

Workload (fixed): MLP 16→256→256→6 with tanh, 8,192 training samples of ``sin(X·W) + 0.1·noise``,
batch 256, 2,048 test points, 2 threads; and a small LSTM + MultiheadAttention sequence regressor.
Every figure is a median over repeats and is reported as a ratio to a floor measured in the same run.
laplace-torch (with BackPACK) is the peer: ``pip install -e '.[bench]'`` then remove torchvision.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torch import nn
from torch.utils.data import DataLoader, TensorDataset

sys.path.insert(0, str(Path(__file__).parent))
from common import attempt, median_time, row  # noqa: E402

import laplace_toolkit as lt  # noqa: E402


def mlp_workload(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    W = torch.randn(16, 6, generator=g)
    X = torch.randn(8192, 16, generator=g)
    Y = torch.sin(X @ W) + 0.1 * torch.randn(8192, 6, generator=g)
    Xt = torch.randn(2048, 16, generator=g)
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(16, 256), nn.Tanh(), nn.Linear(256, 256), nn.Tanh(), nn.Linear(256, 6))
    loader = DataLoader(TensorDataset(X, Y), batch_size=256)
    return model, loader, Xt


class SeqRegressor(nn.Module):
    def __init__(self, d_in=6, h=32, d_out=6):
        super().__init__()
        self.enc = nn.Linear(d_in, h)
        self.lstm = nn.LSTM(h, h, batch_first=True, bidirectional=True)
        self.attn = nn.MultiheadAttention(2 * h, 4, batch_first=True)
        self.head = nn.Linear(2 * h, d_out)

    def forward(self, x):
        h, _ = self.lstm(torch.relu(self.enc(x)))
        a, _ = self.attn(h, h, h, need_weights=False)
        return self.head(a + h)


def seq_workload(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(512, 10, 6, generator=g)
    Y = torch.cumsum(X, 1)[..., :6] * 0.1
    torch.manual_seed(seed)
    return SeqRegressor(), DataLoader(TensorDataset(X, Y), batch_size=32)


def fwd_bwd(model, loader):
    for x, y in loader:
        model.zero_grad()
        (0.5 * ((model(x) - y) ** 2).sum(-1).mean()).backward()


def output_jacobian(model, x):
    """The GLM predictive's floor: one forward and one batched backward over the output's unit vectors."""
    out = model(x)
    K = out[0].numel()
    eye = torch.eye(K).reshape(K, 1, *out.shape[1:]).expand(K, *out.shape)
    torch.autograd.grad(out, list(model.parameters()), eye, is_grads_batched=True)


def forwards(model, x, n):
    with torch.no_grad():
        for _ in range(n):
            model(x)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-peer", action="store_true", help="skip laplace-torch")
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    R = args.repeats
    peer = None
    if not args.no_peer:
        try:
            import laplace as peer
            from laplace.curvature import BackPackGGN
        except ImportError as e:
            print(f"laplace-torch not importable ({e}); peer rows skipped")
            peer = None

    model, loader, Xt = mlp_workload()
    fit = lambda **kw: lt.fit_laplace(model, loader, progress=False, **kw)  # noqa: E731
    t_fb = median_time(lambda: fwd_bwd(model, loader), R)
    t_fwd30 = median_time(lambda: forwards(model, Xt, 30), R)
    print(f"MLP 16-256-256-6, 8192 samples, batch 256, threads={torch.get_num_threads()}; medians of {R}")
    print(f"floor: one forward+backward pass over the data = {t_fb * 1e3:.1f} ms; "
          f"30 forward passes on the test set = {t_fwd30 * 1e3:.1f} ms")
    res = {}
    for structure in ("diag", "kfac"):
        for fisher in ("mc", "exact", "empirical"):
            res[structure, fisher] = median_time(lambda: fit(structure=structure, fisher=fisher), R)
    peer_t = {}
    if peer is not None:
        def la_fit(structure, stochastic):
            la = peer.Laplace(model, "regression", subset_of_weights="all", hessian_structure=structure,
                              backend=BackPackGGN, backend_kwargs={"stochastic": stochastic})
            la.fit(loader, progress_bar=False)
            return la
        for structure in ("diag", "kron"):
            for stochastic in (False, True):
                peer_t[structure, stochastic] = attempt(lambda: la_fit(structure, stochastic), R)
    print()
    for (s, f), t in res.items():
        line = row(f"ours {s:4} fisher={f}", t, t_fb, "fwd+bwd")
        if peer is not None and f in ("mc", "exact"):
            p = peer_t["diag" if s == "diag" else "kron", f == "mc"]
            if not isinstance(p, str):
                line += f"  {t / p:5.2f}× laplace-torch+BackPACK ({p * 1e3:.0f} ms)"
        print(line)
    for (s, stoch), t in peer_t.items():
        print(row(f"laplace-torch {s:4} BackPACK {'mc' if stoch else 'exact'}", t, t_fb, "fwd+bwd"))

    t_default = median_time(lambda: fit(), R)
    post = fit()
    t_jac = median_time(lambda: output_jacobian(model, Xt), R)
    t_glm = median_time(lambda: post.predict(Xt), R)
    print()
    print(row(f"ours defaults fit (auto: {post.structure}, fisher={post.fisher})", t_default, t_fb, "fwd+bwd",
              "(target ≤ 1.5×)"))
    print(row("ours defaults predict (GLM)", t_glm, t_jac, "output Jacobian", f"({t_glm / t_fwd30:.2f}× 30 fwd)"))
    post_d = fit(structure="diag")
    post_k = fit(structure="kfac")
    t_pred = median_time(lambda: post_d.predict(Xt, n_samples=30, method="mc"), R)
    print()
    print(row("ours predict(n_samples=30), diag", t_pred, t_fwd30, "30 forwards", "(target ≤ 1.2×)"))
    print(row("ours predict(n_samples=30), kfac", median_time(lambda: post_k.predict(Xt, n_samples=30, method="mc"), R),
              t_fwd30, "30 forwards"))
    if peer is not None:
        la = la_fit("diag", False)
        print(row("laplace-torch predict nn/mc 30 samples, diag",
                  attempt(lambda: la(Xt, pred_type="nn", link_approx="mc", n_samples=30), R),
                  t_fwd30, "30 forwards"))
    t_sd = median_time(lambda: post_d.sample_stacked(30), R)
    t_sk = median_time(lambda: post_k.sample_stacked(30), R)
    print(row("ours sample(30) kfac", t_sk, t_sd, "sample(30) diag", "(target ≤ 2×)"))

    smodel, sloader = seq_workload()
    t_sfb = median_time(lambda: fwd_bwd(smodel, sloader), R)
    print()
    print(f"LSTM + MultiheadAttention sequence regressor ({sum(p.numel() for p in smodel.parameters())} "
          f"parameters, 512 windows of 10 steps, batch 32): fwd+bwd = {t_sfb * 1e3:.1f} ms")
    for f in ("mc", "exact"):
        t = median_time(lambda: lt.fit_laplace(smodel, sloader, structure="diag", fisher=f, progress=False), R)
        print(row(f"ours diag fisher={f}", t, t_sfb, "fwd+bwd", "(target mc ≤ 3×)" if f == "mc" else ""))
    t = median_time(lambda: lt.fit_laplace(smodel, sloader, structure="kfac", fisher="mc", progress=False), R)
    print(row("ours kfac fisher=mc (the default here)", t, t_sfb, "fwd+bwd", "(target ≤ 3.5×)"))
    spost = lt.fit_laplace(smodel, sloader, progress=False)
    sx = torch.cat([x for x, _ in sloader])[:256]
    t_sj = median_time(lambda: output_jacobian(smodel, sx), R)
    t_sg = median_time(lambda: spost.predict(sx), R)
    t_s30 = median_time(lambda: forwards(smodel, sx, 30), R)
    print(row("ours defaults predict (GLM), 256 windows", t_sg, t_sj, "output Jacobian",
              f"({t_sg / t_s30:.2f}× 30 fwd)"))
    print(row("ours predict(n_samples=30, method='mc')", median_time(lambda: spost.predict(sx, method="mc"), R),
              t_s30, "30 fwd"))
    if peer is not None:
        for structure in ("diag", "kron"):
            def la_seq():
                la = peer.Laplace(smodel, "regression", hessian_structure=structure, backend=BackPackGGN)
                la.fit(sloader, progress_bar=False)
                return la
            print(row(f"laplace-torch {structure} BackPACK exact", attempt(la_seq, 1, 0), t_sfb, "fwd+bwd"))


if __name__ == "__main__":
    main()
