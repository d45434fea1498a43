"""Curvature under torch.distributed: two gloo ranks on CPU equal one process over the same data."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

import laplace_toolkit as lt
from tests.distributed_problem import problem

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           str(ROOT / "tests" / "distributed_worker.py"), str(out)]
    env = {"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    subprocess.run(cmd, cwd=ROOT, check=True, timeout=300, env={**__import__("os").environ, **env})
    return [torch.load(out / f"rank{r}.pt", weights_only=True) for r in range(2)]


@pytest.mark.parametrize("config", [("diag", "exact"), ("diag", "empirical"), ("kfac", "exact")])
def test_two_ranks_equal_one_process(two_ranks, config):
    structure, fisher = config
    model, x, y = problem()
    single = lt.fit_laplace(model, [(x[i:i + 8], y[i:i + 8]) for i in range(0, 48, 8)], structure=structure,
                            fisher=fisher, progress=False)
    for rank in two_ranks:
        r = rank[f"{structure}-{fisher}"]
        assert r["n"] == 48
        for name, f in single.fisher_diagonal().items():
            torch.testing.assert_close(r["fisher"][name], f, rtol=1e-10, atol=1e-12)
        for name, v in single.variance().items():
            torch.testing.assert_close(r["variance"][name], v, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(r["noise"], single.noise_variance)


def test_mc_ranks_agree_and_equal_the_shards_refitted_with_each_ranks_stream(two_ranks):
    a, b = (r["diag-mc"]["fisher"] for r in two_ranks)
    for name in a:
        torch.testing.assert_close(a[name], b[name])  # every rank holds the same posterior
    # the oracle: rank r draws from seed + 1_000_003·r; one process refits each shard with that seed
    model, x, y = problem()
    likelihood = lt.GaussianLikelihood([1.0, 2.0])
    shards = [[(x[i:i + 8], y[i:i + 8]) for i in range(8 * r, 48, 16)] for r in range(2)]
    fits = [lt.fit_laplace(model, shard, fisher="mc", likelihood=likelihood, seed=1_000_003 * r,
                           progress=False).fisher_diagonal() for r, shard in enumerate(shards)]
    for name in a:
        torch.testing.assert_close(a[name], 0.5 * (fits[0][name] + fits[1][name]), rtol=1e-10, atol=1e-12)
    # and the ranks' streams differ: the same stream on both would give another Fisher
    same = lt.fit_laplace(model, shards[1], fisher="mc", likelihood=likelihood, seed=0, progress=False)
    assert not torch.allclose(0.5 * (fits[0][name] + same.fisher_diagonal()[name]), a[name])
