"""Run under torchrun by tests/test_distributed.py: a fit of this rank's shard, saved per rank."""

import sys

import torch
import torch.distributed as dist

import laplace_toolkit as lt
from tests.distributed_problem import problem


def main(out: str) -> None:
    dist.init_process_group("gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    model, x, y = problem()
    wrapped = torch.nn.parallel.DistributedDataParallel(model)  # a DDP model and the plain one both work
    shard = [(x[i:i + 8], y[i:i + 8]) for i in range(8 * rank, len(x), 8 * world)]  # interleaved batches
    results = {}
    for structure, fisher in (("diag", "exact"), ("diag", "empirical"), ("kfac", "exact"), ("diag", "mc")):
        likelihood = lt.GaussianLikelihood([1.0, 2.0]) if fisher == "mc" else None  # fixed: the oracle refits shards
        post = lt.fit_laplace(wrapped if fisher == "empirical" else model, shard, structure=structure,
                              fisher=fisher, likelihood=likelihood, progress=False)
        results[f"{structure}-{fisher}"] = {"fisher": post.fisher_diagonal(), "variance": post.variance(),
                                            "noise": post.noise_variance, "n": post.num_train}
    torch.save(results, f"{out}/rank{rank}.pt")
    dist.destroy_process_group()


if __name__ == "__main__":
    main(sys.argv[1])
