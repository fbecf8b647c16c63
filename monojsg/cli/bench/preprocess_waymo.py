"""``monojsg bench preprocess-waymo``: frames/s, peak RSS per worker and the NOC check on a synthetic full-size segment."""

from __future__ import annotations

import argparse

HELP = "benchmark 'preprocess waymo' on a synthetic full-size v2 segment (frames/s, peak RSS, NOC check)"
DESCRIPTION = (
    "Writes a synthetic Waymo v2 segment with the real sensor set (TOP 64x2650 + 4 short-range 200x600 lidars, "
    "two returns, per-pixel TOP poses, 1920x1280 FRONT JPEG; 199 frames by default) in the exact v2 schema, "
    "converts it in a fresh worker process, and checks that every NOC sample reprojects within 0.01 px. Reports "
    "frames/s and peak RSS per worker (target <= 4 GB) and the bytes the reader read per converted frame, by its "
    "own counter (the bucket read volume of the cost model in docs/waymo.md). Generating the segment takes longer than converting it."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", type=int, default=199, help="frames in the synthetic segment")
    p.add_argument("--frame-stride", type=int, nargs="+", default=[1],
                   help="convert every N-th frame; several values convert the same segment once each (e.g. 1 5: "
                        "compare the bytes read per converted frame)")
    p.add_argument("--row-group-frames", type=int, default=1,
                   help="frames per row group of the synthetic files: 1 = the time-ordered layout the reader can "
                        "skip by (waymo-open-dataset#841's re-encoding); 0 = one row group per file, where nothing "
                        "can be skipped (docs/waymo.md)")
    p.add_argument("--small", action="store_true", help="reduced lidar / image resolution (quick smoke run)")
    p.add_argument("--work-dir", default=None, help="where to write the segment and shards (kept); default: a temp dir")
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def run(args: argparse.Namespace) -> int:
    import json

    from monojsg.bench.preprocess_waymo import format_result, run_benchmark

    r = run_benchmark(frames=args.frames, frame_stride=tuple(args.frame_stride), work_dir=args.work_dir,
                      full_size=not args.small, row_group_frames=args.row_group_frames)
    print(json.dumps(r, indent=1) if args.json else format_result(r))
    return 0 if all(run["noc_check"]["ok"] and run["rss_ok"] for run in r["runs"]) else 1
