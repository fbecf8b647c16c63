"""``monojsg bench eval-waymo``: time the Waymo evaluator on a synthetic validation-sized set."""

from __future__ import annotations

import argparse
import json

HELP = "time `monojsg eval waymo` on synthetic frames (default 40,000 frames × ~10 boxes)"
DESCRIPTION = """\
Builds a synthetic Waymo-like GT / prediction pair in memory (monocular-detector-like noise, false
positives, duplicates; see monojsg/evaluation/waymo/bench.py) and evaluates it once on one core,
printing the time and the metrics table. Done-when target: 40,000 frames × ~10 boxes in ≤ 2 min.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=40_000, help="number of frames")
    parser.add_argument("--boxes", type=int, default=10, help="mean GT boxes per frame")
    parser.add_argument("--mode", choices=("3d", "let"), default="3d")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write the timings and headline metrics here")


def run(args: argparse.Namespace) -> int:
    from monojsg.bench.eval_waymo import run_benchmark

    out = run_benchmark(args.frames, args.boxes, args.mode, args.seed)
    print(out.pop("report"))
    print(
        f"{out['frames']} frames, {out['gt_boxes']} GT, {out['pred_boxes']} predictions ({out['mode']}): "
        f"evaluated in {out['evaluate_s']:.1f} s (synthetic data built in {out['generate_s']:.1f} s)"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0
