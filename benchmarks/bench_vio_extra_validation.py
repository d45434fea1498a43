"""Would more held-out drives give ``mha_nll``'s noise head the test sequences' relations? A refit on the
validation ends plus extra synthetic drives, the mean network unchanged.

    python benchmarks/bench_vio_extra_validation.py --data-root vio_out/synthetic --checkpoints vio_out/checkpoints \
        --extra 11,12,13 --out /tmp/extra3
    python benchmarks/bench_vio_error_structure.py --data-root vio_out/synthetic --checkpoints /tmp/extra3 \
        --repeat-bursts 3 --blur 24 --gyro-bias 0.05

The first command renders the drives ``--extra`` (``--frames`` each; the world's configuration otherwise, and
every sequence has its own seed, so they are new drives and the demo's sequences are untouched) into
``OUT/world``, reads them with their ``.mat`` IMU (they have no KITTI raw drive), mixes the corruptions into them
and into the demo's validation ends as the demo does, refits the noise head there
(``noise_head.fit_noise_head``: leave-one-sequence-out choices, each extra drive one sequence) and writes the
checkpoint directory ``OUT`` (the refitted ``mha_nll.pt``, links to the other checkpoints). The second prints, on
the test sequences, what the noise head then does: its Spearman correlation with the error, its ratio on
repeated frames, under blur and under a gyroscope bias.

``--harsher`` adds every drive once more under each sweep corruption alone at a severity between the sweep's first
and last (:data:`HARSHER`, none on the sweep's grid, the harshest unseen); ``--extra ""`` renders no extra drive:

    python benchmarks/bench_vio_extra_validation.py --extra "" --harsher --out /tmp/harsh/ckpt
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from examples.vio_mha.data.degrade import SWEEP, degradation_seed, degrade_sequence  # noqa: E402
from examples.vio_mha.data.synthetic import SyntheticConfig, generate  # noqa: E402
from examples.vio_mha.data.windows import MIX_SEP  # noqa: E402
from examples.vio_mha.models import get_preset  # noqa: E402
from examples.vio_mha.noise_head import fit_noise_head  # noqa: E402
from examples.vio_mha.pipeline import Data  # noqa: E402
from examples.vio_mha.train import eval_loader, get_train_config, load_model, load_split, mix_degradations  # noqa: E402

#: ``--harsher``: each sweep corruption once more at a severity between the sweep's first and last (about
#: their geometric mean, none of them on the sweep's grid), the harshest severities staying unseen
HARSHER = {"occlusion": 280.0, "noise_blur": 10.0, "missing_images": 5, "gyro_bias": 0.015, "accel_noise": 1.5,
           "missing_imu": 0.7}


def harsher_copies(data: dict, seed: int) -> dict:
    """Every sequence of ``data`` under each sweep corruption at its ``HARSHER`` severity, keyed
    ``name|harsh_<corruption>`` (so leave-one-sequence-out leaves a sequence's copies out together)."""
    out = {}
    for corruption, value in HARSHER.items():
        degradation = SWEEP[corruption].at(value)
        for name, seq in data.items():
            out[f"{name}{MIX_SEP}harsh_{corruption}"] = degrade_sequence(
                seq, degradation, degradation_seed(f"harsh_{corruption}", name, seed))[0]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-root", default="vio_out/synthetic")
    ap.add_argument("--checkpoints", default="vio_out/checkpoints")
    ap.add_argument("--extra", default="11,12,13", help="names of the extra drives (two digits each)")
    ap.add_argument("--frames", type=int, default=500, help="frames per extra drive")
    ap.add_argument("--out", required=True, help="the checkpoint directory to write")
    ap.add_argument("--harsher", action="store_true",
                    help="also each sweep corruption alone at a harsher severity (HARSHER), on every drive")
    args = ap.parse_args()
    out, checkpoints = Path(args.out), Path(args.checkpoints)
    names = [n for n in args.extra.split(",") if n]
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data = Data.load(args.data_root, "tiny", progress=False)
    extra = {}
    if names:
        world = generate(out / "world", SyntheticConfig(frames={n: args.frames for n in names}), progress=False)
        extra = load_split(world, names, get_preset("tiny").image_size, imu="mat", progress=False)
    print(f"{len(names)} extra drives of {args.frames} frames rendered and read in {time.perf_counter() - t0:.0f} s; "
          f"validation frames {sum(s.frames for s in data.val.values())} + {sum(s.frames for s in extra.values())}")
    model = load_model(checkpoints / "mha_nll.pt")
    config = get_train_config("tiny")
    t0 = time.perf_counter()
    mixed = mix_degradations({**data.val, **extra}, seed=data.seed)
    if args.harsher:
        mixed.update(harsher_copies({**data.val, **extra}, data.seed))
    chosen = fit_noise_head(model, eval_loader(mixed, config.val_window, config.batch_size))
    print(f"refit in {time.perf_counter() - t0:.0f} s: {chosen}")
    for p in checkpoints.glob("*.pt"):
        if p.name != "mha_nll.pt":
            (out / p.name).unlink(missing_ok=True)
            (out / p.name).symlink_to(p.resolve())
    state = torch.load(checkpoints / "mha_nll.pt", map_location="cpu", weights_only=False)
    state["best"], state["history"]["noise_head"] = model.state_dict(), chosen
    torch.save(state, out / "mha_nll.pt")
    print(f"wrote {out / 'mha_nll.pt'}; sensor gain (outputs × sensor features):\n{model.sensor_gain}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
