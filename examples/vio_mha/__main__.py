"""Command line of the VIO showcase: ``python -m examples.vio_mha {params,kitti-eval,generate,train,evaluate,
uncertainty,demo} --help``."""

from __future__ import annotations

import argparse
import json
import sys

from .cli import add_pipeline_commands


def cmd_params(args) -> int:
    """``params``: print the paper's parameter table (total and fusion parameters per model) for a preset."""
    from .models import parameter_table

    rows = parameter_table(args.preset)
    print(f"{'Model':<10} {'#Total param':>14} {'#Fusion param':>26}")
    for r in rows:
        print(f"{r['model']:<10} {r['total']:>14,} {r['fusion']:>26}")
    return 0


def cmd_kitti_eval(args) -> int:
    """``kitti-eval``: t_rel, r_rel and ATE of an estimated KITTI pose file against a ground-truth one."""
    from .kitti_metrics import evaluate_sequence, format_result, json_safe, read_poses

    gt, est = read_poses(args.gt), read_poses(args.est)
    if len(gt) != len(est):
        print(f"error: {args.gt} has {len(gt)} poses, {args.est} has {len(est)}", file=sys.stderr)
        return 2
    res = evaluate_sequence(gt, est, args.name)
    if args.json:
        print(json.dumps(json_safe(res.as_dict()), indent=1))
    else:
        print(format_result(res))
    return 0


def main(argv=None) -> int:
    """The command line: ``params``, ``kitti-eval`` and the pipeline's commands; returns the exit status."""
    parser = argparse.ArgumentParser(prog="python -m examples.vio_mha", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("params", help="print the paper's parameter table for a preset")
    p.add_argument("--preset", default="paper", choices=["paper", "tiny"])
    p.set_defaults(func=cmd_params)
    p = sub.add_parser("kitti-eval", help="score any pair of KITTI pose files with the devkit's metric")
    p.add_argument("--gt", required=True, help="ground-truth KITTI pose file")
    p.add_argument("--est", required=True, help="estimated KITTI pose file (same frames)")
    p.add_argument("--name", default="", help="sequence name in the report")
    p.add_argument("--json", action="store_true", help='print {"t_rel": …, "r_rel": …, "segments": …}')
    p.set_defaults(func=cmd_kitti_eval)
    add_pipeline_commands(sub)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as error:  # bad input: a data root, a checkpoint, a --set field
        print(f"error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
