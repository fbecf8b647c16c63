"""Converters into the neutral tables: Waymo shards (ground truth) and ``monojsg infer`` KITTI result
files (predictions), from the KITTI-style camera frame back to the Waymo vehicle frame.

A shard row holds ``lidar_to_cam`` (vehicle → KITTI-style camera, 4×4). A camera-frame box
(bottom centre, ``h w l``, ``rotation_y``) maps back with
:func:`monojsg.geometry.waymo.kitti_boxes_to_waymo`: the gravity centre is transformed as a point;
the heading is that of the upright vehicle-frame box whose camera-frame heading is ``rotation_y``,
so a shard's box maps back onto the dataset's box exactly, also for a pitched or rolled camera.

Ground truth is the official one: each box's point count is the dataset's own
(``obj_num_lidar_points_in_box``; ``obj_num_top_lidar_points_in_box`` for the camera-only LET tool),
so the evaluator drops the 0-point boxes and levels the rest exactly as Waymo's tools do. Shards
written before those columns existed are refused with a message naming the shard.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from monojsg.geometry import DataFormatError, KittiObjects, read_kitti_label, result_file_name
from monojsg.geometry.waymo import detection_level, kitti_boxes_to_waymo
from monojsg.schema import ShardError, ShardReader
from monojsg.schema.columns import missing_column_error

from .tables import TYPE_CODES, BoxTable

#: Detector / shard class names → Waymo types (the shards keep the Waymo type in ``obj_source_type``).
CLASS_TO_TYPE = {"Car": "VEHICLE", "Pedestrian": "PEDESTRIAN", "Cyclist": "CYCLIST", "Sign": "SIGN"}

_SHARD_COLUMNS = [
    "dataset",
    "frame_id",
    "timestamp_micros",
    "lidar_to_cam",
    "obj_class",
    "obj_dims_hwl",
    "obj_location",
    "obj_rotation_y",
    "obj_truncated",
    "obj_occluded",
    "obj_alpha",
    "obj_box2d",
    "obj_difficulty",
    "obj_source_type",
    "obj_num_lidar_points_in_box",
    "obj_num_top_lidar_points_in_box",
]
#: ``load_shards_and_results(point_counts=...)``: which of the dataset's counts levels the GT.
POINT_COUNT_COLUMNS = {"lidar": "obj_num_lidar_points_in_box", "top": "obj_num_top_lidar_points_in_box"}


def kitti_objects_to_boxes(objects: KittiObjects, lidar_to_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """KITTI camera-frame boxes → vehicle-frame ``center [N, 3]``, ``size [N, 3]`` (l, w, h), ``heading [N]``
    (:func:`monojsg.geometry.waymo.kitti_boxes_to_waymo`).

    Args:
        objects: boxes in the camera frame of ``lidar_to_cam``.
        lidar_to_cam: ``[4, 4]`` vehicle → camera (the shard column).
    """
    return kitti_boxes_to_waymo(objects.location, objects.dims_hwl, objects.rotation_y,
                                np.asarray(lidar_to_cam, dtype=np.float64).reshape(4, 4))


def split_frame_id(frame_id: str, timestamp_micros: int | None) -> tuple[str, int]:
    """``<segment>/<timestamp>`` (the Waymo shards' frame id) → ``(segment, timestamp)``; the shard's
    ``timestamp_micros`` column wins when present."""
    seg, sep, tail = frame_id.rpartition("/")
    if timestamp_micros is not None:
        return (seg if sep else frame_id), int(timestamp_micros)
    if sep and tail.isdigit():
        return seg, int(tail)
    return frame_id, 0


def _types_of(classes, source_types) -> np.ndarray:
    """Waymo type codes ``[N]`` (0 = not evaluated) from ``obj_source_type`` or the class names."""
    out = np.zeros(len(classes), np.int8)
    for i, c in enumerate(classes):
        name = None
        if source_types is not None and source_types[i]:
            s = str(source_types[i]).upper()
            name = s[5:] if s.startswith("TYPE_") else s
        if name not in TYPE_CODES:
            name = CLASS_TO_TYPE.get(str(c))
        out[i] = TYPE_CODES.get(name, 0) if name else 0
    return out


def _result_path(results_dir: Path, frame_id: str) -> Path | None:
    for cand in (results_dir / result_file_name(frame_id), results_dir / f"{frame_id}.txt"):
        if cand.is_file():
            return cand
    return None


@dataclass
class ConversionSummary:
    """What the converter read (printed by the CLI)."""

    frames: int = 0
    gt_boxes: int = 0
    pred_boxes: int = 0
    missing_result_files: int = 0
    gt_without_points: int = 0  # GT boxes with a 0 dataset point count (dropped by the protocol)
    skipped_classes: dict[str, int] = field(default_factory=dict)

    def skip(self, name: str) -> None:
        self.skipped_classes[name] = self.skipped_classes.get(name, 0) + 1

    def describe(self, point_counts: str = "lidar") -> str:
        """What was read, as the commands print it."""
        text = (f"read {self.frames} frames: {self.gt_boxes} GT boxes ({self.gt_without_points} without "
                f"{'top-' if point_counts == 'top' else ''}lidar points, dropped), {self.pred_boxes} predictions, "
                f"{self.missing_result_files} frames without a result file (no detections)")  # fmt: skip
        if self.skipped_classes:
            text += f"\nskipped (class not evaluated): {self.skipped_classes}"
        return text


def _append(parts: dict[str, list], seg: str, ts: int, types, center, size, heading, **extra) -> None:
    n = len(types)
    parts["segment"].append(np.full(n, seg, dtype=object))
    parts["timestamp_micros"].append(np.full(n, ts, np.int64))
    parts["type"].append(types)
    parts["center"].append(center)
    parts["size"].append(size)
    parts["heading"].append(heading)
    for k, v in extra.items():
        parts[k].append(v)


def _table(parts: dict[str, list], kind: str) -> BoxTable:
    if not parts["type"]:
        return BoxTable.empty()
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    n = len(cat["type"])
    return BoxTable(
        segment=cat["segment"],
        timestamp_micros=cat["timestamp_micros"],
        type=cat["type"].astype(np.int8),
        center=cat["center"].reshape(n, 3),
        size=cat["size"].reshape(n, 3),
        heading=cat["heading"],
        score=cat["score"].astype(np.float32) if kind == "pred" else np.ones(n, np.float32),
        num_lidar_points=cat["num_lidar_points"] if kind == "gt" else np.zeros(n, np.int64),
        difficulty=cat["difficulty"].astype(np.int8) if kind == "gt" else np.zeros(n, np.int8),
    )


def load_shards_and_results(
    shards: str | Path, results_dir: str | Path | None = None, point_counts: str = "lidar", split: str | None = None
) -> tuple[BoxTable, BoxTable, ConversionSummary]:
    """Ground truth from a Waymo shard directory and, optionally, predictions from result files.

    Args:
        shards: a ``monojsg preprocess waymo`` output directory (a manifest + shards; ``split`` picks one of several).
        results_dir: ``monojsg infer`` output: ``R/<frame_id>.txt`` (or ``R/<segment>_<timestamp>.txt``)
            per frame, 16 KITTI fields with the score; a missing file means no detections.
        point_counts: ``"lidar"`` — each GT box's ``num_lidar_points`` is the dataset's
            ``num_lidar_points_in_box`` and its level the shard's (official) ``obj_difficulty``
            (3D AP, ``compute_detection_metrics_main.cc``); ``"top"`` — ``num_top_lidar_points_in_box``
            and levels from that count alone (the camera-only LET tool).
    Returns:
        ``(gt, pred, summary)``; classes other than Car / Pedestrian / Cyclist (/ Sign) are skipped
        and counted in ``summary.skipped_classes``.
    Raises:
        ShardError naming the shard when it lacks the dataset's point counts (written before they
        were kept); DataFormatError for a missing results directory or a bad result file.
    """
    if point_counts not in POINT_COUNT_COLUMNS:
        raise ValueError(f"point_counts must be one of {sorted(POINT_COUNT_COLUMNS)}, got {point_counts!r}")
    count_column = POINT_COUNT_COLUMNS[point_counts]
    reader = ShardReader(shards, columns=_SHARD_COLUMNS, split=split)
    shard_of = {fid: e.file for e in reader.manifest.shards for fid in e.frame_ids}
    res = None if results_dir is None else Path(results_dir)
    if res is not None and not res.is_dir():
        raise DataFormatError(res, "results directory not found")
    gt_parts: dict[str, list] = {k: [] for k in ("segment", "timestamp_micros", "type", "center", "size", "heading",
                                                  "num_lidar_points", "difficulty")}
    pd_parts: dict[str, list] = {k: [] for k in ("segment", "timestamp_micros", "type", "center", "size", "heading",
                                                  "score")}
    summary = ConversionSummary()
    for i in range(len(reader)):
        rec = reader[i]
        seg, ts = split_frame_id(rec.frame_id, rec.timestamp_micros)
        summary.frames += 1
        counts = getattr(rec, count_column)
        where = f"{Path(reader.root) / shard_of.get(rec.frame_id, '?')} (frame {rec.frame_id})"
        if rec.dataset != "waymo":
            raise ShardError(f"{where}: a {rec.dataset!r} shard, not a Waymo one (monojsg preprocess waymo)")
        if counts is None:
            raise missing_column_error(where, count_column, "for the official Waymo ground truth (0-point boxes "
                                       "dropped, levels from the dataset's own point counts)")
        counts = np.asarray(counts, np.int64).reshape(-1)
        types = _types_of(rec.obj_class, rec.obj_source_type)
        for c in np.asarray(rec.obj_class, dtype=object)[types == 0]:
            summary.skip(f"gt:{c}")
        keep = types > 0
        if keep.any():
            center, size, heading = kitti_objects_to_boxes(rec.objects()[keep], rec.lidar_to_cam)
            if point_counts == "lidar" and rec.obj_difficulty is not None:
                human = np.asarray(rec.obj_difficulty, np.int64).reshape(-1)
            else:
                human = np.zeros(rec.num_objects, np.int64)
            _append(gt_parts, seg, ts, types[keep], center, size, heading,
                    num_lidar_points=counts[keep], difficulty=detection_level(counts, human)[keep])
            summary.gt_boxes += int(keep.sum())
            summary.gt_without_points += int((counts[keep] <= 0).sum())
        if res is None:
            continue
        path = _result_path(res, rec.frame_id)
        if path is None:
            summary.missing_result_files += 1
            continue
        dets = read_kitti_label(path, with_score=True)
        if len(dets) == 0:
            continue
        dtypes = _types_of(dets.cls, None)
        for c in dets.cls[dtypes == 0]:
            summary.skip(f"pred:{c}")
        keep = dtypes > 0
        if keep.any():
            center, size, heading = kitti_objects_to_boxes(dets[keep], rec.lidar_to_cam)
            _append(pd_parts, seg, ts, dtypes[keep], center, size, heading, score=dets.score[keep])
            summary.pred_boxes += int(keep.sum())
    reader.close()
    return _table(gt_parts, "gt"), _table(pd_parts, "pred"), summary


def shards_to_ground_truth(shards: str | Path, point_counts: str = "lidar") -> BoxTable:
    """The ground-truth table of a Waymo shard directory (see :func:`load_shards_and_results`)."""
    return load_shards_and_results(shards, None, point_counts)[0]
