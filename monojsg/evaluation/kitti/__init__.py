"""KITTI object-benchmark evaluation: AP|R11 and AP|R40 for 2D, BEV, 3D and AOS.

The devkit protocol (difficulties, neighbouring classes, DontCare, minimum heights, strict and
loose overlaps, score thresholds at 41 recall positions, AOS) in plain numpy, equal to the devkit's
Python port (``kitti-object-eval-python``) on every printed value; see ``docs/evaluation.md``.

    from monojsg.evaluation.kitti import evaluate_kitti_dirs
    res = evaluate_kitti_dirs("training/label_2", "results/data", ids="ImageSets/val.txt")
    print(res.format_report()); print(res.headline()); res.value("Car", "3d", "moderate", "R40")
"""

from .evaluate import (
    KittiEvalResult,
    evaluate_kitti,
    evaluate_kitti_dirs,
    evaluate_kitti_shards,
    read_kitti_dirs,
    read_result_files,
    read_shard_ground_truth,
    read_split_file,
)
from .protocol import (
    ALL_METRICS,
    DEFAULT_CLASSES,
    DIFFICULTIES,
    EVAL_CLASSES,
    MIN_OVERLAPS,
    OVERLAP_SETS,
    RECALL_MODES,
)

__all__ = [
    "ALL_METRICS",
    "DEFAULT_CLASSES",
    "DIFFICULTIES",
    "EVAL_CLASSES",
    "MIN_OVERLAPS",
    "OVERLAP_SETS",
    "RECALL_MODES",
    "KittiEvalResult",
    "evaluate_kitti",
    "evaluate_kitti_dirs",
    "evaluate_kitti_shards",
    "read_kitti_dirs",
    "read_result_files",
    "read_shard_ground_truth",
    "read_split_file",
]
