"""``monojsg bench model``: detector forward / forward+backward time and peak memory (+ the refinement's cost)."""

from __future__ import annotations

import argparse

from monojsg.cli.args import add_threads

HELP = "time the detector (forward, forward+backward, peak memory) and the refinement's added cost"
DESCRIPTION = """\
At batch 1 and 1280×384 by default: the stage-1 detector's inference (forward + decoding) and
training step (forward + loss + backward) on the CPU, and on CUDA too when a GPU is present
(--device all, the default); peak memory as peak RSS of fresh processes on the CPU and
torch.cuda.max_memory_allocated on CUDA. Then, unless --no-refine, the refinement's added
inference time and memory next to the detector alone for each --k (monojsg.bench.refine).
Timings on a machine shared with other jobs are pessimistic.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--input-size", type=int, nargs=2, default=[384, 1280], metavar=("H", "W"), help="input size")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--device", default="all", help="cpu, cuda, or all (cpu, plus cuda when available)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs (median) after --warmup runs")
    p.add_argument("--warmup", type=int, default=1)
    add_threads(p, default=1)
    p.add_argument("--head-conv", type=int, default=256, help="head channels (kitti.yaml: 256)")
    p.add_argument("--no-memory", action="store_true", help="skip the CPU peak-RSS child processes")
    p.add_argument("--no-refine", action="store_true", help="only the detector")
    p.add_argument("--k", type=int, nargs="+", default=[20, 50], help="refinement proposals per image")
    p.add_argument("--json", default=None, help="also write all figures to this JSON file")


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    import torch

    from monojsg.bench import model as bench

    torch.set_num_threads(args.threads)
    size = tuple(args.input_size)
    if args.device == "all":
        devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    else:
        devices = [args.device]
    if "cuda" in devices and not torch.cuda.is_available():
        print("error: --device cuda but no CUDA device is available", file=sys.stderr)
        return 2
    results: dict = {"detector": {}, "refine": {}}
    # Peak-RSS children first, while this process is small (a forked child starts with its parent's RSS).
    memory = None if args.no_memory else bench.cpu_peak_memory(size, args.batch_size, args.head_conv, args.threads)
    refine_memory = None
    if not args.no_refine and not args.no_memory:
        try:
            from monojsg.bench import refine as refine_bench

            refine_memory = refine_bench.peak_memory(list(args.k), size, args.threads)
        except ImportError:
            pass
    for dev in devices:
        timing = bench.measure(size, args.batch_size, dev, args.repeats, args.warmup, args.head_conv)
        print(bench.format_report(timing, memory if dev == "cpu" else None), flush=True)
        results["detector"][dev] = {"timing": timing, "peak_rss_mb": memory if dev == "cpu" else None}
    if not args.no_refine:
        try:
            from monojsg.bench import refine as refine_bench
        except ImportError:
            print("refinement benchmark not available (monojsg.bench.refine missing)")
        else:
            for dev in devices:
                timing = refine_bench.measure(list(args.k), size, args.repeats, dev)
                mem = refine_memory if dev == "cpu" else None
                print(refine_bench.format_report(timing, mem), flush=True)
                results["refine"][dev] = {"timing": timing, "peak_rss_mb": mem}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2, default=str)
    return 0
