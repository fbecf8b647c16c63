"""``monojsg preprocess kitti``: KITTI object tree → versioned Parquet shards with NOC targets and masks."""

from __future__ import annotations

import argparse

from monojsg.cli.args import INTERRUPTED, add_job_arguments, job_kwargs

HELP = "turn a KITTI object-detection tree into Parquet shards (images, labels, NOC targets, visible masks)"
DESCRIPTION = (
    "One-time job. For every frame: the original image bytes, P2 and lidar->camera, every label (DontCare "
    "kept), the visible mask of each object (filled projection of its 3D box minus nearer objects, as COCO "
    "RLE) and its NOC samples (z-buffered lidar points inside the box enlarged by --box-margin, ground band "
    "excluded). Output: <out-dir>/kitti-<split>-NNNNN-<job id>.parquet and manifest-kitti-<split>.json (schema "
    "version, config, checksums, fingerprints, skipped frames); other splits in the same folder are left alone, and "
    "the previous dataset stays readable until the new one is committed. The output is the same whatever --workers "
    "and --backend; a dead "
    "worker's shard is retried; --resume reuses the shards whose fingerprint (config, code, input files) still "
    "matches. Jobs: docs/preprocessing.md; schema: docs/schema.md; geometry: docs/geometry.md."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from monojsg.preprocessing.kitti.pipeline import DEFAULT_FRAMES_PER_SHARD
    from monojsg.preprocessing.noc import DEFAULT_MARGIN, GROUND_CLEARANCE

    p.add_argument("--root-path", required=True,
                   help="folder that holds training/ and testing/ (the object/ nesting is accepted too)")
    p.add_argument("--split", default=None,
                   help="train | val | trainval | test, or NAME for any <root>/ImageSets/NAME.txt (ids from "
                        "training/, or testing/ for names starting with 'test'), or a path to an id file; "
                        "default: every frame of training/")
    p.add_argument("--frames-per-shard", type=int, default=DEFAULT_FRAMES_PER_SHARD, help="frames per Parquet file")
    p.add_argument("--box-margin", type=float, default=DEFAULT_MARGIN,
                   help="total enlargement of each box dimension for the NOC in-box test, metres "
                        "(0.1 = the official MonoJSG value)")
    p.add_argument("--ground-clearance", type=float, default=GROUND_CLEARANCE,
                   help="points lower than this above a box's bottom face are ground, never NOC (metres)")
    p.add_argument("--no-lidar-column", action="store_true",
                   help="leave the optional lidar_xyz column null (smaller shards)")
    add_job_arguments(p, "shard", "input files'")


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from monojsg.geometry import DataFormatError
    from monojsg.preprocessing.engine import JobError
    from monojsg.preprocessing.kitti import format_summary, preprocess_kitti

    if args.workers < 1 or args.frames_per_shard < 1 or args.max_retries < 0:
        print("error: --workers and --frames-per-shard must be >= 1, --max-retries >= 0", file=sys.stderr)
        return 2
    if args.box_margin < 0 or args.ground_clearance < 0:
        print("error: --box-margin and --ground-clearance must be >= 0", file=sys.stderr)
        return 2
    try:
        summary = preprocess_kitti(
            args.root_path,
            args.out_dir,
            split=args.split,
            workers=args.workers,
            resume=args.resume,
            frames_per_shard=args.frames_per_shard,
            box_margin=args.box_margin,
            on_error=args.on_error,
            progress=not args.no_progress,
            ground_clearance=args.ground_clearance,
            store_lidar=not args.no_lidar_column,
            backend=args.backend,
            ray_address=args.ray_address,
            max_retries=args.max_retries,
            **job_kwargs(args),
        )
    except (DataFormatError, JobError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(INTERRUPTED.format(out=args.out_dir), file=sys.stderr)
        return 130
    print(json.dumps(summary, indent=1) if args.json else format_summary(summary))
    return 0
