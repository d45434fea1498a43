"""Which layers carry the paper's experiment's epistemic variance, per output, nominal against a corruption.

The paper's experiment (``--config paper``: the diagonal Laplace over every parameter of ``mha``, epistemic
variance only) draws S parameter sets from its saved posterior. For each top-level module of the network
(``visual`` the FlowNet encoder, ``inertial`` the IMU encoder, the two projections, ``fusion``, ``core`` the LSTM,
``head``) the sets perturb that module alone, every other parameter at the MAP, and the variance of the relative
poses over the sets is that module's part of the epistemic variance (the parts add up to the whole to first
order, the posterior being diagonal). Printed per corruption, on the intervals it hit: the RMS epistemic std
degraded / nominal per module and output, and each module's share of the nominal variance.

    python benchmarks/bench_vio_epistemic_layers.py --data-root vio_out/synthetic --checkpoints vio_out/checkpoints
        [--uncertainty vio_out/uncertainty] [--samples 10]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch
from torch.func import functional_call

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import vio_demo  # noqa: E402

from examples.vio_mha.data.degrade import SWEEP, degrade_with  # noqa: E402
from examples.vio_mha.evaluate import window_batches  # noqa: E402

LABELS = ("tx", "ty", "tz", "pitch", "yaw", "roll")
#: (corruption of ``degrade.SWEEP``, severity): the harshest vision severities of the sweep
CONDITIONS = (("missing_images", 10), ("noise_blur", 24.0), ("occlusion", 376.0))


@torch.no_grad()
def pose_variance(model, seqs: dict, parameter_sets: list[dict[str, torch.Tensor]]) -> torch.Tensor:
    """The variance over ``parameter_sets`` of the relative poses of every sequence in ``seqs``, ``[frames, 6]``."""
    outs = []
    for params in parameter_sets:
        outs.append(torch.cat([model.poses(functional_call(model, params, (images, imu))).flatten(0, 1)
                               for seq in seqs.values() for (images, imu), _, _ in window_batches(seq, 10, 16)]))
    return torch.stack(outs).var(0)


def main() -> int:
    args, data, runs = vio_demo(__doc__.split("\n\n")[0], ["paper"])
    (_, model, post), = runs
    model.eval()
    samples = post.sample_stacked(args.samples, seed=0)
    groups: dict[str, list[str]] = {"all": list(samples)}
    for name in samples:
        groups.setdefault(name.split(".")[0], []).append(name)
    map_params = {n: p.detach() for n, p in model.named_parameters()}
    print("parameters per module: " + ", ".join(f"{g} {sum(samples[n][0].numel() for n in names):,}"
                                                  for g, names in groups.items() if g != "all"))

    def variances(seqs: dict) -> dict[str, torch.Tensor]:
        return {g: pose_variance(model, seqs, [{**map_params, **{n: samples[n][s] for n in names}}
                                               for s in range(args.samples)]) for g, names in groups.items()}

    start = time.perf_counter()
    nominal = variances(data.test)
    for corruption, severity in CONDITIONS:
        seqs, hits = degrade_with(data.test, SWEEP[corruption].at(severity), corruption)
        degraded = variances(seqs)
        hit = torch.cat([hits[n].interval("any") for n in seqs])  # the windows tile each sequence's F − 1 intervals
        assert len(hit) == len(nominal["all"]), (len(hit), len(nominal["all"]))
        print(f"\n{corruption} {severity} ({int(hit.sum())} hit intervals, {time.perf_counter() - start:.0f} s): "
              f"RMS epistemic std degraded / nominal ({' '.join(LABELS)}), and the module's share of the nominal "
              "variance")
        whole = nominal["all"][hit].mean(0)
        for g in groups:
            ratio = (degraded[g][hit].mean(0) / nominal[g][hit].mean(0)).sqrt()
            share = nominal[g][hit].mean(0) / whole
            print(f"  {g:16s} ratio " + " ".join(f"{float(x):5.2f}" for x in ratio)
                  + "   share " + " ".join(f"{float(x):5.2f}" for x in share))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
