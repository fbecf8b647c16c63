"""``monojsg bench loader``: throughput, latency and memory of the shard loader (see monojsg.bench.loader)."""

from __future__ import annotations

import argparse
import json

HELP = "throughput / latency / RSS of the shard loader vs its decode-only floor and the online KITTI pipeline"
DESCRIPTION = (
    "Streams SHARDS with the training loader for --seconds per phase and prints samples/s, p50/p95 batch "
    "latency and peak RSS (main + workers), with two references measured in the same run: the decode-only "
    "floor (same images decoded and resized, nothing else) and the 'online' pipeline that reads the KITTI "
    "label / calib / velodyne files and builds the NOC targets for every sample (needs the KITTI tree: "
    "--kitti-root, default the root recorded in the manifest). A last phase repeats the dataset --grow times "
    "to show that memory does not grow with its size. Also printed: the in-memory size of a row group, the "
    "shuffle quality (distinct segments per batch, rank correlation of emission vs storage order) of the emitted "
    "batches and of the global sequence for several --shuffle-row-groups / --shuffle-buffer, and peak RSS per "
    "worker. --synthetic-segments writes Waymo-like shards (one per segment, row groups of 16 consecutive frames) "
    "instead of reading SHARDS; --local-s3 also puts the shards on a local S3-compatible server (moto, a dev "
    "dependency) and measures, in the same run, the remote loader with a warm cache against the local one and "
    "the bytes the first epoch reads over HTTP. Timings on a shared machine are pessimistic."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("shards", nargs="?", default=None, help="shard directory (holds manifest.json); "
                        "optional with --synthetic-segments")
    parser.add_argument("--workers", type=int, default=2, help="DataLoader worker processes")
    parser.add_argument("--batch-size", type=int, default=8, help="samples per batch")
    parser.add_argument("--seconds", type=float, default=15.0, help="measured wall time per phase")
    parser.add_argument("--kitti-root", default=None, help="KITTI tree for the online reference")
    parser.add_argument("--repeat", type=int, default=None, help="list the shards this many times (default: >= 256 frames)")
    parser.add_argument("--grow", type=int, default=10, help="dataset growth factor of the memory phase")
    parser.add_argument("--rounds", type=int, default=2, help="phases take turns this many times (fairer on a loaded machine)")
    parser.add_argument("--cpu-samples", type=int, default=64, help="samples per pipeline of the in-process CPU-cost phase")
    parser.add_argument("--preset", choices=("auto", "kitti", "waymo"), default="auto", help="input size preset")
    parser.add_argument("--shuffle-row-groups", type=int, default=None, help="row groups open side by side (default: the loader's)")
    parser.add_argument("--shuffle-buffer", type=int, default=None, help="block-shuffle size (default: the loader's)")
    parser.add_argument("--synthetic-segments", type=int, default=0, metavar="N",
                        help="bench on N Waymo-like synthetic segments written to a temporary folder")
    parser.add_argument("--segment-frames", type=int, default=48, help="frames per synthetic segment")
    parser.add_argument("--local-s3", action="store_true", help="also stream the shards from a local S3-compatible server")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")


def run(args: argparse.Namespace) -> int:
    from monojsg.bench.loader import bench_loader
    from monojsg.datasets import LoaderConfig, StreamConfig
    from monojsg.schema import ShardError

    if args.shards is None and not args.synthetic_segments:
        print("error: give SHARDS or --synthetic-segments")
        return 2
    over = {k: v for k, v in (("shuffle_row_groups", args.shuffle_row_groups), ("shuffle_buffer", args.shuffle_buffer)) if v is not None}
    cfg = None if args.preset == "auto" else (LoaderConfig.kitti() if args.preset == "kitti" else LoaderConfig.waymo())
    try:
        res = bench_loader(
            args.shards,
            workers=args.workers,
            batch_size=args.batch_size,
            seconds=args.seconds,
            kitti_root=args.kitti_root,
            cfg=cfg,
            repeat=args.repeat,
            grow=args.grow,
            rounds=args.rounds,
            cpu_samples=args.cpu_samples,
            stream=StreamConfig(**over),
            synthetic_segments=args.synthetic_segments,
            segment_frames=args.segment_frames,
            local_s3=args.local_s3,
        )
    except (ShardError, ValueError) as exc:
        print(f"error: {exc}")
        return 2
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0
