"""``monojsg bench synth``: frames/s per worker of the synthetic KITTI generator."""

from __future__ import annotations

import argparse
import json

from monojsg.cli.synth_kitti import parse_image_size

HELP = "benchmark the synthetic KITTI generator (frames/s per worker)"
DESCRIPTION = (
    "Generate and write synthetic KITTI frames into a temporary folder and report frames/s per worker "
    "(wall and CPU time, per stage), and with --workers N > 1 the frames/s of a pool of N processes. "
    "The issue-3 target is >= 2 frames/s per worker at 1242x375. On a shared machine the wall figure is "
    "pessimistic; the CPU-time figure is what one free core gives."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=16, help="frames to time")
    parser.add_argument("--image-size", type=parse_image_size, default=(1242, 375), metavar="WxH", help="image size")
    parser.add_argument("--workers", type=int, nargs="+", default=[1], help="worker counts to time (1 = in-process)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def run(args: argparse.Namespace) -> int:
    from monojsg.bench.synth import bench_synth, format_bench

    if args.frames < 1:
        print("monojsg bench synth: error: --frames must be >= 1")
        return 2
    res = bench_synth(frames=args.frames, image_size=args.image_size, workers=tuple(args.workers), seed=args.seed)
    print(json.dumps(res, indent=2) if args.json else format_bench(res))
    return 0
