"""Refit ``mha_nll``'s noise head in a demo's checkpoint with the current code, the mean network unchanged.

    python benchmarks/refit_vio_noise_head.py --data-root vio_out/synthetic --checkpoint vio_out/checkpoints/mha_nll.pt

What ``train_model`` does when it resumes a checkpoint whose ``history["noise_head"]["inputs"]`` is not the
current ``noise_head.NOISE_INPUTS`` (``noise_head.fit_noise_head`` on the mixed validation windows), without
re-running the rest of the demo; prints what the refit chose and writes the checkpoint in place.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from examples.vio_mha.noise_head import fit_noise_head  # noqa: E402
from examples.vio_mha.pipeline import Data  # noqa: E402
from examples.vio_mha.train import eval_loader, get_train_config, load_model  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-root", default="vio_out/synthetic")
    ap.add_argument("--checkpoint", default="vio_out/checkpoints/mha_nll.pt")
    args = ap.parse_args()
    data = Data.load(args.data_root, "tiny", progress=False)
    model = load_model(args.checkpoint)
    config = get_train_config("tiny")
    chosen = fit_noise_head(model, eval_loader(data.mixed("val"), config.val_window, config.batch_size))
    state = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    state["best"], state["history"]["noise_head"] = model.state_dict(), chosen
    torch.save(state, args.checkpoint)
    print(chosen)
    print("sensor gain (outputs × repeated, caught up, log energy):")
    print(model.sensor_gain)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
