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
    "batches and, from the plan, the mixing and memory of a process for several partitions per process / "
    "--shuffle-buffer, and peak RSS per "
    "worker. --synthetic-segments writes Waymo-like shards (one per segment, row groups of 16 consecutive frames) "
    "instead of reading SHARDS; --local-s3 also puts the shards on a local S3-compatible server (moto, a dev "
    "dependency) and measures, in the same run, the first epoch from a cold bucket (--latency-ms added to every "
    "request) beside the local first epoch, the bytes it reads over HTTP, and the remote loader with a warm cache "
    "against the local one. Always printed first: the read amplification (bytes read and rows decoded per delivered "
    "sample, per process and in total) of 1 rank x --workers read for real from the readers' counters, and with "
    "--simulate-ranks W of W ranks x --workers from the plan (read for real too when W x workers <= "
    "--run-max-processes). Timings on a shared machine are pessimistic."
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
    parser.add_argument("--shuffle-row-groups", type=int, default=None, help="partitions (open row groups) per reading process (default: the loader's)")
    parser.add_argument("--shuffle-buffer", type=int, default=None, help="block-shuffle size (default: the loader's)")
    parser.add_argument("--synthetic-segments", type=int, default=0, metavar="N",
                        help="bench on N Waymo-like synthetic segments written to a temporary folder")
    parser.add_argument("--segment-frames", type=int, default=48, help="frames per synthetic segment")
    parser.add_argument("--local-s3", action="store_true", help="also stream the shards from a local S3-compatible server")
    parser.add_argument("--latency-ms", type=float, default=0.0,
                        help="with --local-s3: milliseconds the server adds to every request (a far-away bucket)")
    parser.add_argument("--canonical-partitions", type=int, default=None, metavar="C",
                        help="canonical partition count (default: shuffle-row-groups x ranks x workers)")
    parser.add_argument("--download-ahead", type=int, default=None,
                        help="with a cache: shards each worker downloads at once ahead of need (default: the loader's)")
    parser.add_argument("--simulate-ranks", type=int, default=0, metavar="W",
                        help="also the read amplification of W ranks x --workers (planned; read for real when small)")
    parser.add_argument("--run-max-processes", type=int, default=4,
                        help="read a simulated topology for real when ranks x workers is at most this")
    parser.add_argument("--amplification-only", action="store_true",
                        help="print the read amplification and stop (no timed phases)")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")


def run(args: argparse.Namespace) -> int:
    from monojsg.bench.loader import bench_loader
    from monojsg.datasets import LoaderConfig, StreamConfig
    from monojsg.schema import ShardError

    if args.shards is None and not args.synthetic_segments:
        print("error: give SHARDS or --synthetic-segments")
        return 2
    over = {k: v for k, v in (("shuffle_row_groups", args.shuffle_row_groups), ("shuffle_buffer", args.shuffle_buffer),
                              ("canonical_partitions", args.canonical_partitions),
                              ("download_ahead", args.download_ahead)) if v is not None}  # fmt: skip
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
            latency_ms=args.latency_ms,
            simulate_ranks=args.simulate_ranks,
            run_max_processes=args.run_max_processes,
            amplification_only=args.amplification_only,
        )
    except (ShardError, ValueError) as exc:
        print(f"error: {exc}")
        return 2
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0
