"""``monojsg bench preprocess``: throughput (frames/s per worker) and peak RSS of ``preprocess kitti``."""

from __future__ import annotations

import argparse

HELP = "benchmark 'preprocess kitti' on repeated real frames: frames/s per worker and peak RSS"
DESCRIPTION = (
    "Repeats the frames of <root>/training (symbolic links; full velodyne scans) to --frames frames, runs the real "
    "job in a fresh process per backend and worker count and reports the job's frames/s (interpreter start-up "
    "excluded), frames/s per worker, the peak RSS (largest of the job process and its workers) and where the "
    "job's wall time went. With --rss-check-frames the job also runs on fewer frames, so that RSS can be compared "
    "across sizes (it should be flat). --out-dir / --local-s3 also send the shards to a URI / a local S3 server (compared with disk in the same run); --baseline-python runs "
    "another checkout's code beside ours. Timings on a shared machine are pessimistic: compare rows of one run."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--root-path", required=True, help="KITTI folder holding training/ (e.g. the 8 real sample frames)")
    p.add_argument("--frames", type=int, default=512, help="frames to convert (source frames repeated)")
    p.add_argument("--workers", type=int, nargs="+", default=[1], help="worker counts to run")
    p.add_argument("--frames-per-shard", type=int, default=128, help="frames per shard")
    p.add_argument("--rss-check-frames", type=int, default=128,
                   help="also run this many frames (first worker count) to compare peak RSS; 0 to skip")
    p.add_argument("--work-dir", default=None, help="where the temporary tree and shards go (default: system temp)")
    p.add_argument("--backend", nargs="+", choices=("local", "ray"), default=["local"],
                   help="executors to run (ray: a local Ray instance with --workers CPUs)")
    p.add_argument("--out-dir", default=None,
                   help="also write the shards to this folder or URI (s3://bucket/prefix), beside the work dir on disk "
                        "(removed after each run)")
    p.add_argument("--local-s3", action="store_true",
                   help="also write the shards to a bucket on a local S3-compatible server (moto on 127.0.0.1)")
    p.add_argument("--baseline-python", default=None,
                   help="another checkout's interpreter (e.g. ../main/.venv/bin/python): runs the same local jobs "
                        "right before ours, for an old-vs-new comparison under the same load")
    p.add_argument("--repeat", type=int, default=1, help="runs per configuration (alternating with the baseline)")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from monojsg.bench.preprocess_kitti import bench_preprocess, format_rows

    if args.frames < 1 or min(args.workers) < 1:
        print("error: --frames and --workers must be >= 1", file=sys.stderr)
        return 2
    rows = bench_preprocess(args.root_path, args.frames, tuple(args.workers), args.frames_per_shard,
                            args.rss_check_frames or None, args.work_dir, backends=tuple(args.backend),
                            out_dir=args.out_dir, baseline_python=args.baseline_python, repeat=args.repeat,
                            local_s3=args.local_s3)
    print(format_rows(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0
