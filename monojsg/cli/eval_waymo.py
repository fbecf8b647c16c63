"""``monojsg eval waymo``: Waymo 3D AP / APH (LEVEL_1, LEVEL_2, by range) or camera-only LET-AP."""

from __future__ import annotations

import argparse
import sys

HELP = "Waymo 3D AP/APH (L1/L2, by range) or camera-only LET-AP/APH/APL, as the official metric"
DESCRIPTION = """\
Evaluate vehicle-frame boxes with the official Waymo detection protocol, in numpy (no TensorFlow).

Inputs, either
  --gt GT.parquet --pred PRED.parquet   neutral tables, one row per box (docs/evaluation_waymo.md):
                                        segment, timestamp_micros, type, center_x/y/z, length, width,
                                        height, heading; GT adds num_lidar_points, difficulty;
                                        predictions add score
  --shards S --results R                the project's Waymo shards and `monojsg infer` result files
                                        (camera frame, converted back to the vehicle frame); the GT
                                        point counts are the dataset's own (num_lidar_points_in_box,
                                        num_top_lidar_points_in_box in --mode let), kept in the shards

Protocol (3d): GT without lidar points dropped; a labelled LEVEL_1 / LEVEL_2 is kept, an unlabelled
box is LEVEL_2 iff it has ≤ 5 points (compute_detection_metrics_main.cc); Hungarian
matching per frame and per breakdown shard at each score cut-off 0.00…1.00; IoU 0.7 vehicle,
0.5 pedestrian / cyclist (--vehicle-iou 0.5 for the paper's second table); APH weights TPs by
1 − |Δheading|/π. --mode let: LET-3D-AP / APH / APL (longitudinal tolerance max(10 % range, 0.5 m)
from the camera position (1.43, 0, 2.18), IoU 0.5 vehicle / 0.3 others, LEVEL_2).

Prints a table in % (type × level rows; overall and 0–30, 30–50, 50+ m columns); --json writes
the metrics on a 0–1 scale keyed VEHICLE_LEVEL_1, VEHICLE_LEVEL_1/RANGE_[0,30), ...
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--gt", help="ground-truth table (Parquet)")
    parser.add_argument("--pred", help="prediction table (Parquet)")
    parser.add_argument("--shards", help="Waymo shard directory (instead of --gt)")
    parser.add_argument("--split", default=None,
                        help="with --shards: the split, when the directory holds several")
    parser.add_argument("--results", help="directory of KITTI result files R/<frame_id>.txt (with --shards)")
    parser.add_argument("--mode", choices=("3d", "let"), default="3d", help="3D AP/APH or camera-only LET-AP/APH/APL")
    parser.add_argument(
        "--vehicle-iou", type=float, default=None, help="vehicle IoU threshold (default 0.7 in 3d mode, 0.5 in let mode)"
    )
    parser.add_argument("--json", help="write the metrics (0–1 scale) to this JSON file")
    parser.add_argument(
        "--save-tables", metavar="DIR", help="with --shards: also write the converted gt.parquet / pred.parquet here"
    )


def run(args: argparse.Namespace) -> int:
    from monojsg.evaluation.waymo import (
        WaymoEvalConfig,
        evaluate_waymo,
        load_shards_and_results,
        read_box_table,
        write_box_table,
    )
    from monojsg.geometry import DataFormatError
    from monojsg.schema import ShardError

    cfg = WaymoEvalConfig.for_mode(args.mode, args.vehicle_iou)
    if bool(args.shards) == bool(args.gt):
        print("error: give either --gt GT --pred PRED or --shards S --results R", file=sys.stderr)
        return 2
    try:
        if args.shards:
            if not args.results:
                print("error: --shards needs --results (the `monojsg infer` output directory)", file=sys.stderr)
                return 2
            gt, pred, summary = load_shards_and_results(args.shards, args.results, point_counts=cfg.point_counts,
                                                        split=args.split)
            print(summary.describe(cfg.point_counts))
            if args.save_tables:
                write_box_table(f"{args.save_tables}/gt.parquet", gt, "gt")
                write_box_table(f"{args.save_tables}/pred.parquet", pred, "pred")
        else:
            if not args.pred:
                print("error: --gt needs --pred", file=sys.stderr)
                return 2
            gt = read_box_table(args.gt, "gt")
            pred = read_box_table(args.pred, "pred")
        result = evaluate_waymo(gt, pred, cfg)
    except (DataFormatError, ShardError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(result.format_report())
    if args.json:
        result.to_json(args.json)
        print(f"wrote {args.json}")
    return 0
