"""``monojsg eval kitti``: AP|R11 and AP|R40 (2D, BEV, 3D, AOS) of a KITTI result folder."""

from __future__ import annotations

import argparse

HELP = "KITTI AP|R11 and AP|R40 for 2D, BEV, 3D and AOS, equal to the official devkit (plain numpy)"
DESCRIPTION = (
    "Evaluate KITTI-format result files (16 fields, with score) against label_2 files with the official "
    "object-benchmark protocol: difficulties easy/moderate/hard (min height 40/25/25 px, max occlusion 0/1/2, "
    "max truncation 0.15/0.3/0.5), Van / Person_sitting as neighbouring classes of Car / Pedestrian, "
    "DontCare regions, strict (Car 0.7, others 0.5) and loose overlaps, 41 recall positions. Prints the "
    "devkit's blocks ('Car AP@0.70, 0.70, 0.70:' = R11, 'Car AP_R40@...' = R40) for every class and both "
    "overlap sets, then a compact table. A frame without a result file has no detections. Values equal "
    "those of the devkit's Python port (kitti-object-eval-python); see docs/evaluation.md."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from monojsg.evaluation.kitti.protocol import DEFAULT_CLASSES, EVAL_CLASSES

    p.add_argument("--gt-dir", required=True, help="ground-truth folder with <id>.txt label files (training/label_2)")
    p.add_argument("--pred-dir", required=True, help="result folder with <id>.txt files (16 fields: label + score)")
    p.add_argument("--ids", default=None, metavar="FILE",
                   help="split file with one frame id per line (e.g. ImageSets/val.txt); default: every "
                        "*.txt in --gt-dir")
    p.add_argument("--classes", nargs="+", default=list(DEFAULT_CLASSES), metavar="CLASS",
                   help=f"classes to evaluate (any of {', '.join(EVAL_CLASSES)})")
    p.add_argument("--json", default=None, metavar="OUT",
                   help="also write every value keyed by class, overlap set, recall mode, metric and difficulty")
    p.add_argument("--dontcare-all-metrics", action="store_true",
                   help="discount detections in DontCare regions for BEV and 3D too (the C++ devkit); by "
                        "default only for 2D, as the Python port does")
    p.add_argument("--quiet", action="store_true", help="print only the compact table")


def run(args: argparse.Namespace) -> int:
    import sys

    from monojsg.evaluation.kitti import evaluate_kitti_dirs
    from monojsg.geometry import DataFormatError

    try:
        result = evaluate_kitti_dirs(
            args.gt_dir, args.pred_dir, ids=args.ids, classes=args.classes,
            dontcare_all_metrics=args.dontcare_all_metrics,
        )
    except DataFormatError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(result.format_report())
    print(result.headline(), end="")
    if args.json:
        result.to_json(args.json)
        print(f"wrote {args.json}")
    return 0
