"""``monojsg preprocess kitti``: KITTI object tree → versioned Parquet shards with NOC targets and masks."""

from __future__ import annotations

import argparse

from monojsg.cli.engine_options import INTERRUPTED, add_engine_arguments, engine_kwargs

HELP = "turn a KITTI object-detection tree into Parquet shards (images, labels, NOC targets, visible masks)"
DESCRIPTION = (
    "One-time job. For every frame: the original image bytes, P2 and lidar->camera, every label (DontCare "
    "kept), the visible mask of each object (filled projection of its 3D box minus nearer objects, as COCO "
    "RLE) and its NOC samples (z-buffered lidar points inside the box enlarged by --box-margin, ground band "
    "excluded). Output: <out-dir>/kitti-<split>-NNNNN-<job id>.parquet and manifest-kitti-<split>.json (schema "
    "version, config, checksums, fingerprints, skipped frames); other splits in the same folder are left alone, and "
    "the previous dataset stays readable until the new one is committed. The output is the same whatever --workers and --backend; a dead "
    "worker's shard is retried; --resume reuses the shards whose fingerprint (config, code, input files) still "
    "matches. Jobs: docs/preprocessing.md; schema: docs/schema.md; geometry: docs/geometry.md."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from monojsg.preprocessing.kitti.pipeline import DEFAULT_FRAMES_PER_SHARD
    from monojsg.preprocessing.noc import DEFAULT_MARGIN, GROUND_CLEARANCE

    p.add_argument("--root-path", required=True,
                   help="folder that holds training/ and testing/ (the object/ nesting is accepted too)")
    p.add_argument("--out-dir", required=True,
                   help="output folder (or URI) for the shards and the split's manifest; any number of splits and "
                        "datasets may share one")
    p.add_argument("--split", default=None,
                   help="train | val | trainval | test, or NAME for any <root>/ImageSets/NAME.txt (ids from "
                        "training/, or testing/ for names starting with 'test'), or a path to an id file; "
                        "default: every frame of training/")
    p.add_argument("--workers", type=int, default=1,
                   help="1: convert in this process; N: N worker processes (or N CPUs of a local Ray instance), each "
                        "converting and writing whole shards (output does not depend on it)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local processes, or one Ray task per shard (needs 'pip install monojsg[ray]')")
    p.add_argument("--ray-address", default=None,
                   help="address of a running Ray cluster for --backend ray (default: start a local Ray instance)")
    p.add_argument("--max-retries", type=int, default=1,
                   help="retries of a shard whose worker died (OOM kill, crash) before the job fails naming it")
    p.add_argument("--resume", action="store_true",
                   help="reuse shards whose fingerprint matches (config, code, schema version, input files' sizes and "
                        "mtimes); prints what is reused and why the rest is redone")
    p.add_argument("--frames-per-shard", type=int, default=DEFAULT_FRAMES_PER_SHARD, help="frames per Parquet file")
    p.add_argument("--box-margin", type=float, default=DEFAULT_MARGIN,
                   help="total enlargement of each box dimension for the NOC in-box test, metres "
                        "(0.1 = the official MonoJSG value)")
    p.add_argument("--ground-clearance", type=float, default=GROUND_CLEARANCE,
                   help="points lower than this above a box's bottom face are ground, never NOC (metres)")
    p.add_argument("--no-lidar-column", action="store_true",
                   help="leave the optional lidar_xyz column null (smaller shards)")
    p.add_argument("--on-error", choices=("fail", "skip"), default="fail",
                   help="bad input file: stop with a non-zero exit code, or record the frame as skipped and go on")
    add_engine_arguments(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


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
            **engine_kwargs(args),
        )
    except (DataFormatError, JobError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(INTERRUPTED.format(out=args.out_dir), file=sys.stderr)
        return 130
    print(json.dumps(summary, indent=1) if args.json else format_summary(summary))
    return 0
