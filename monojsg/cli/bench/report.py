"""``monojsg bench report``: frames/s of the report's tables on a shard set grown to --frames."""

from __future__ import annotations

import argparse

HELP = "time monojsg report's tables (frames/s, one core) on a shard set repeated to --frames frames"
DESCRIPTION = (
    "Writes a temporary shard set of --frames frames by cycling the frames of SHARDS (new frame ids, every "
    "column, the images included; not timed), then times the streaming pass that writes objects.parquet and "
    "frames.parquet and folds the aggregates, with Arrow's thread pools at one thread: with the in-camera "
    "lidar count (reads lidar_xyz) and without it (--no-lidar). --html also times a whole report "
    "(tables, plots, galleries)."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("shards", help="shard directory to repeat (e.g. the 8 KITTI sample frames, preprocessed)")
    p.add_argument("--frames", type=int, default=2000, help="frames of the grown shard set")
    p.add_argument("--no-lidar", action="store_true", help="only time the pass without the lidar count")
    p.add_argument("--html", action="store_true", help="also time a whole report (plots and galleries)")
    p.add_argument("--workdir", help="folder for the temporary shard set (default: the system temp folder)")
    p.add_argument("--json", action="store_true", help="print the timings as JSON")


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from monojsg.bench.report import run_bench
    from monojsg.schema import ShardError

    if args.frames < 1:
        print("error: --frames must be >= 1", file=sys.stderr)
        return 2
    try:
        r = run_bench(args.shards, args.frames, with_lidar=not args.no_lidar, html=args.html, workdir=args.workdir)
    except (ShardError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(r, indent=2))
        return 0
    print(f"{r['frames']} frames ({r['data_bytes'] / 1e6:.0f} MB of shards, written in {r['write_s']:.1f} s, not timed)")
    for key, what in (("tables", "tables with the lidar count"), ("tables_no_lidar", "tables without it (--no-lidar)")):
        if key in r:
            t = r[key]
            print(f"  {what:<34} {t['wall_s']:6.2f} s wall: {t['frames_per_s']:7.1f} frames/s "
                  f"({t['frames_per_cpu_s']:.1f} per CPU-second), {t['objects']} objects")  # fmt: skip
    if "full_report_s" in r:
        print(f"  whole report (tables, plots, galleries): {r['full_report_s']:.1f} s")
    print(f"  peak RSS {r['peak_rss_mb']:.0f} MB")
    return 0
