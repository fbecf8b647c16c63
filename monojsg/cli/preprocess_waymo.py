"""``monojsg preprocess waymo``: Waymo Open Dataset (v2 Parquet or v1 TFRecord) → versioned Parquet shards."""

from __future__ import annotations

import argparse

from monojsg.cli.args import INTERRUPTED, add_job_arguments, job_kwargs

HELP = "turn Waymo Open Dataset segments (v2 Parquet, or v1 TFRecord without TensorFlow) into Parquet shards"
DESCRIPTION = (
    "One-time job, one shard per segment (<out-dir>/waymo-<split>-<segment>-<job id>.parquet + manifest-waymo-<split>.json), the same "
    "schema as KITTI. For every --frame-stride-th frame of each segment: the camera's JPEG bytes untouched, P2 "
    "from the intrinsics (the distortion is stored in its own column and ignored, as the paper and its peers "
    "do), lidar_to_cam (vehicle -> KITTI-style camera frame), the labelled vehicles / pedestrians / cyclists in "
    "the camera as KITTI boxes (Car / Pedestrian / Cyclist, the Waymo type in obj_source_type, Waymo LEVEL_1/2 "
    "in obj_difficulty), and NOC samples and visible masks by the same code as KITTI. v2 input: "
    "<root>/<split>/<component>/<segment>.parquet, read one segment at a time with column projection; v1 input: "
    "<root>[/<split>]/*.tfrecord. --resume reuses segments whose fingerprint (config, code, the segment's files) "
    "still matches; a dead worker's segment is retried; --on-error skip records a bad segment in the manifest. "
    "Details: docs/waymo.md, docs/preprocessing.md."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from monojsg.preprocessing.noc import DEFAULT_MARGIN

    p.add_argument("--root-path", required=True,
                   help="v2: folder holding <split>/<component>/<segment>.parquet; v1: folder of *.tfrecord "
                        "segments (or of <split>/*.tfrecord)")
    p.add_argument("--split", default="training", help="training | validation | testing")
    p.add_argument("--format", dest="fmt", choices=("v2", "v1"), default="v2", help="input format")
    p.add_argument("--frame-stride", type=int, default=1,
                   help="keep every N-th frame of a segment in time order (the paper: 3 for training, 1 for validation)")
    p.add_argument("--camera", default="FRONT", help="camera: FRONT, FRONT_LEFT, FRONT_RIGHT, SIDE_LEFT, SIDE_RIGHT")
    p.add_argument("--box-margin", type=float, default=DEFAULT_MARGIN,
                   help="total enlargement of each box dimension for the NOC in-box test, metres (as KITTI)")
    p.add_argument("--returns", default="1,2", help="range-image returns to use: 1 or 1,2")
    p.add_argument("--min-lidar-points", type=int, default=1,
                   help="drop boxes with fewer lidar points (Waymo's num_lidar_points_in_box)")
    p.add_argument("--no-lidar-column", action="store_true", help="leave the optional lidar_xyz column null")
    p.add_argument("--segments", default=None, help="comma-separated segment names to convert (default: all)")
    add_job_arguments(p, "segment", "the segment's files'")


def format_summary(s: dict) -> str:
    noc = s.get("noc_per_object", {})
    lines = [
        f"segments: {s['segments']} (converted {s['segments_converted']}, reused {s['segments_reused']}, "
        f"skipped {s['segments_skipped']})",
        f"frames: {s['frames']} (converted now {s['frames_converted']})",
        "objects: " + (", ".join(f"{k} {v}" for k, v in s.get("objects", {}).items()) or "none"),
        f"NOC samples: {s.get('noc_samples')}, per object p5/median/p95 {noc.get('p5')}/{noc.get('median')}/"
        f"{noc.get('p95')}, objects without NOC {s.get('objects_without_noc')}",
        f"wall {s['wall_s']:.1f} s, {s['frames_per_s']} frames/s of converted frames ({s['frames_per_s_per_worker']} "
        f"per worker, {s['executor']} x{s['workers']}), peak RSS per worker {s['peak_rss_mb_per_worker']} MB",
    ]
    by = s.get("skipped_by_cause", {})
    lines.append(f"skipped: {len(s.get('skipped', []))} (data {by.get('data', 0)}, io {by.get('io', 0)}, "
                 f"worker {by.get('worker', 0)}); read {s.get('input_mb_read_per_frame')} MB per converted frame")
    for sk in s.get("skipped", []):
        lines.append(f"  [{sk.get('cause', 'data')}] {sk['reason']}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from monojsg.geometry import DataFormatError
    from monojsg.preprocessing.engine import JobError
    from monojsg.preprocessing.waymo import preprocess_waymo

    try:
        returns = tuple(int(r) for r in args.returns.split(","))
    except ValueError:
        print(f"error: --returns must be 1 or 1,2, got {args.returns!r}", file=sys.stderr)
        return 2
    if args.workers < 1 or args.frame_stride < 1 or args.max_retries < 0 or not set(returns) <= {1, 2}:
        print("error: --workers and --frame-stride must be >= 1, --returns within 1,2", file=sys.stderr)
        return 2
    try:
        summary = preprocess_waymo(
            args.root_path, args.out_dir, args.split, fmt=args.fmt, camera=args.camera,
            frame_stride=args.frame_stride, workers=args.workers, resume=args.resume, on_error=args.on_error,
            margin=args.box_margin, returns=returns, min_lidar_points=args.min_lidar_points,
            keep_lidar=not args.no_lidar_column, backend=args.backend, ray_address=args.ray_address,
            max_retries=args.max_retries,
            segments=None if args.segments is None else [s for s in args.segments.split(",") if s],
            progress=not args.no_progress,
            **job_kwargs(args),
        )
    except (DataFormatError, JobError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(INTERRUPTED.format(out=args.out_dir), file=sys.stderr)
        return 130
    print(json.dumps(summary, indent=1) if args.json else format_summary(summary))
    return 0
