"""``monojsg bench eval-kitti``: time the KITTI evaluator (read + evaluate) on val-sized synthetic data."""

from __future__ import annotations

import argparse

HELP = "time monojsg eval kitti on 3769 frames of KITTI-like labels and predictions"
DESCRIPTION = (
    "Generates KITTI-like ground truth (all label classes, DontCare, truncation, occlusion; ~10 objects per "
    "frame) and noisy scored predictions, writes them as label/result files, then times reading them back and "
    "the full evaluation (Car/Pedestrian/Cyclist, strict and loose overlaps, bbox/bev/3d/aos, R11 and R40). "
    "Single-threaded numpy."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", type=int, default=3769, help="number of frames (3769 = KITTI val)")
    p.add_argument("--objects", type=int, default=10, help="mean objects per frame (Poisson)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the synthetic data")
    p.add_argument("--json", action="store_true", help="print the timings as JSON")


def run(args: argparse.Namespace) -> int:
    import json

    from monojsg.bench.eval_kitti import run_bench

    if args.frames < 1 or args.objects < 1:
        print("error: --frames and --objects must be >= 1")
        return 2
    r = run_bench(frames=args.frames, objects=args.objects, seed=args.seed)
    if args.json:
        print(json.dumps({k: v for k, v in r.items() if k != "headline"}, indent=2))
        return 0
    print(r["headline"])
    print(
        f"{r['frames']} frames, {r['gt_objects']} ground-truth objects, {r['detections']} detections\n"
        f"read {r['read_s']:.2f} s + evaluate {r['evaluate_s']:.2f} s = {r['read_and_evaluate_s']:.2f} s "
        f"(data generation {r['generate_s']:.2f} s and file writing {r['write_s']:.2f} s not counted)"
    )
    return 0
