"""``monojsg report``: tables, plots and galleries of a whole shard set (and a diff of two)."""

from __future__ import annotations

import argparse

from monojsg.cli.args import add_progress

HELP = "inspect a whole shard set: per-object quality tables, coverage plots, galleries, a diff of two sets"
DESCRIPTION = (
    "Streams over the shards' row groups (bounded memory, the image bytes are never read for the tables) and "
    "writes to --out-dir: objects.parquet (one row per object: class, difficulty, depth, 2D box size, NOC "
    "samples, lidar counts, mask area and its share inside the 2D box, NOC spread, mean reprojection "
    "residual, suspicion), frames.parquet (one row per frame, skipped frames from the manifest with their "
    "reason), summary.json, and index.html with PNG plots (objects per class and difficulty, depth per class, "
    "NOC samples against depth, coverage by depth, mask against box area, skipped frames) and two galleries "
    "(most suspicious, random) whose captions name the frame id and object index for 'monojsg viz noc'. "
    "--compare B draws both sets in every plot and lists the objects whose NOC count changed the most "
    "(e.g. after another --box-margin). Details: docs/report.md."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("shards", help="shard directory written by 'monojsg preprocess' (or one of its manifest files)")
    p.add_argument("--split", default=None,
                   help="the split to report when the directory holds several (e.g. train and val written into one "
                        "folder); the error without it lists the splits present")
    p.add_argument("--out-dir", required=True, help="report folder (index.html, *.parquet, img/)")
    p.add_argument("--compare", metavar="B", help="a second shard directory to draw beside the first")
    p.add_argument("--compare-split", default=None, help="the split of --compare, when its directory holds several")
    p.add_argument("--names", nargs=2, metavar=("A", "B"), help="labels of the two sets (default: folder names)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random gallery and the scatter sample")
    p.add_argument("--no-html", action="store_true", help="only the tables and summary.json (no plots, no crops)")
    p.add_argument("--no-lidar", action="store_true",
                   help="skip num_lidar_in_camera (does not read the lidar_xyz column)")  # fmt: skip
    add_progress(p)


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from monojsg.report import build_report
    from monojsg.schema import ShardError, find_manifest

    try:
        shards = find_manifest(args.shards, args.split) if args.split else args.shards
        compare = find_manifest(args.compare, args.compare_split) if args.compare and args.compare_split else args.compare
        s = build_report(
            shards, args.out_dir, compare=compare, names=tuple(args.names) if args.names else None,
            seed=args.seed, html=not args.no_html, with_lidar=not args.no_lidar, progress=not args.no_progress,
        )  # fmt: skip
    except ShardError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out_dir)
    for st in s["sets"]:
        cov = st["coverage"]
        n = sum(cov["objects"])
        ge1 = sum(cov["with_ge_1"])
        print(f"{st['name']}: {st['frames']} frames ({st['skipped']} skipped), {st['objects']} objects, "
              f"{st['noc_samples']} NOC samples; objects with >= 1 NOC: {ge1}/{n}")  # fmt: skip
    if "changes" in s:
        c = s["changes"]
        print(f"compare: {c['matched']} objects matched, {c['changed']} changed their NOC count")
        for r in c["rows"][:5]:
            print(f"  {r['frame_id']} #{r['object']} {r['class']} {r['depth']:.1f} m: {r['num_noc_a']} vs {r['num_noc_b']}")
    print(f"tables: {out / 'objects.parquet'}, {out / 'frames.parquet'}")
    if not args.no_html:
        print(f"page:   {out / 'index.html'}")
    return 0
