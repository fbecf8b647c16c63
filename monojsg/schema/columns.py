"""Columns of shard schema version 1 (name → Arrow type) and the in-memory row, :class:`FrameRecord`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from monojsg.geometry import KittiObjects

SCHEMA_VERSION = 1
SCHEMA_VERSION_KEY = b"monojsg.schema_version"
MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = "monojsg-shards"

#: Frames per Parquet row group: the loader's unit of work (≈ 20–40 MB of PNG bytes for KITTI).
DEFAULT_ROW_GROUP_FRAMES = 16


class ShardError(RuntimeError):
    """A shard or manifest cannot be used; the message names the shard (and frame)."""


def _fixed(t: pa.DataType, k: int) -> pa.DataType:
    return pa.list_(t, k)


#: Column name → Arrow type. Column names are the public interface.
COLUMNS: dict[str, pa.DataType] = {
    # frame
    "dataset": pa.string(),
    "split": pa.string(),
    "frame_id": pa.string(),
    "image": pa.binary(),
    "image_format": pa.string(),
    "image_height": pa.int32(),
    "image_width": pa.int32(),
    "P2": _fixed(pa.float64(), 12),
    "lidar_to_cam": _fixed(pa.float64(), 16),
    # optional per-frame extras (null where a dataset has none)
    "distortion": pa.list_(pa.float64()),  # Waymo camera distortion (k1 k2 p1 p2 k3); ignored downstream
    "timestamp_micros": pa.int64(),  # Waymo frame timestamp
    # per object, equal lengths within a row
    "obj_class": pa.list_(pa.string()),
    "obj_truncated": pa.list_(pa.float64()),
    "obj_occluded": pa.list_(pa.int8()),
    "obj_alpha": pa.list_(pa.float64()),
    "obj_box2d": pa.list_(_fixed(pa.float64(), 4)),
    "obj_dims_hwl": pa.list_(_fixed(pa.float64(), 3)),
    "obj_location": pa.list_(_fixed(pa.float64(), 3)),
    "obj_rotation_y": pa.list_(pa.float64()),
    "obj_num_noc": pa.list_(pa.int32()),
    "obj_num_lidar_points": pa.list_(pa.int32()),  # all lidar points inside the (enlarged) box
    "obj_mask_rle": pa.list_(pa.list_(pa.int32())),
    "obj_difficulty": pa.list_(pa.int8()),  # Waymo LEVEL_1 = 1 / LEVEL_2 = 2 (official rule); null for KITTI
    "obj_source_type": pa.list_(pa.string()),  # the dataset's own type name (Waymo TYPE_*); null for KITTI
    # the dataset's own point counts (Waymo lidar_box); null for KITTI and absent from older shards
    "obj_num_lidar_points_in_box": pa.list_(pa.int32()),
    "obj_num_top_lidar_points_in_box": pa.list_(pa.int32()),
    # NOC samples, flattened over objects
    "noc_obj_index": pa.list_(pa.int16()),
    "noc_uv": pa.list_(_fixed(pa.float32(), 2)),
    "noc_xyz": pa.list_(_fixed(pa.float32(), 3)),
    "noc_depth": pa.list_(pa.float32()),
    # optional: every z-buffered in-image lidar point of the frame (camera frame), for viz / depth
    "lidar_xyz": pa.list_(_fixed(pa.float32(), 3)),
}

#: Columns that may be null (the rest are required for every row).
NULLABLE = frozenset({"distortion", "timestamp_micros", "obj_difficulty", "obj_source_type", "lidar_xyz",
                      "obj_num_lidar_points_in_box", "obj_num_top_lidar_points_in_box"})
#: Columns added to version 1 after its first shards were written: an older shard lacks them, reads
#: as null there, and a consumer that needs one raises :func:`missing_column_error`.
ADDED_COLUMNS = ("obj_num_lidar_points_in_box", "obj_num_top_lidar_points_in_box")

#: ``[N, k]`` columns: name → k.
NESTED_WIDTH = {
    "obj_box2d": 4,
    "obj_dims_hwl": 3,
    "obj_location": 3,
    "noc_uv": 2,
    "noc_xyz": 3,
    "lidar_xyz": 3,
}
OBJECT_COLUMNS = tuple(c for c in COLUMNS if c.startswith("obj_"))
NOC_COLUMNS = ("noc_obj_index", "noc_uv", "noc_xyz", "noc_depth")


def arrow_schema() -> pa.Schema:
    """The Arrow schema of version 1 with the version stamped in its metadata."""
    return pa.schema(
        [pa.field(name, t, nullable=name in NULLABLE) for name, t in COLUMNS.items()],
        metadata={SCHEMA_VERSION_KEY: str(SCHEMA_VERSION).encode()},
    )


@dataclass
class FrameRecord:
    """One frame in memory (what a row holds), numpy arrays with the shapes of the schema.

    ``obj_mask_rle`` holds one ``int32`` array of COCO uncompressed RLE counts per object
    (column-major, starting with a run of zeros; mask size ``(image_height, image_width)``).
    """

    dataset: str
    split: str
    frame_id: str
    image: bytes
    image_format: str
    image_height: int
    image_width: int
    P2: np.ndarray  # [3, 4]
    lidar_to_cam: np.ndarray  # [4, 4]
    obj_class: np.ndarray  # [N] str
    obj_truncated: np.ndarray  # [N]
    obj_occluded: np.ndarray  # [N] int8
    obj_alpha: np.ndarray  # [N]
    obj_box2d: np.ndarray  # [N, 4]
    obj_dims_hwl: np.ndarray  # [N, 3]
    obj_location: np.ndarray  # [N, 3]
    obj_rotation_y: np.ndarray  # [N]
    obj_num_noc: np.ndarray  # [N] int32
    obj_num_lidar_points: np.ndarray  # [N] int32
    obj_mask_rle: list[np.ndarray]  # N × [R] int32
    noc_obj_index: np.ndarray  # [M] int16
    noc_uv: np.ndarray  # [M, 2] float32
    noc_xyz: np.ndarray  # [M, 3] float32
    noc_depth: np.ndarray  # [M] float32
    obj_difficulty: np.ndarray | None = None  # [N] int8
    obj_source_type: np.ndarray | None = None  # [N] str
    distortion: np.ndarray | None = None
    timestamp_micros: int | None = None
    lidar_xyz: np.ndarray | None = None  # [L, 3] float32
    obj_num_lidar_points_in_box: np.ndarray | None = None  # [N] int32 (Waymo's own count)
    obj_num_top_lidar_points_in_box: np.ndarray | None = None  # [N] int32 (Waymo's own TOP-lidar count)

    @property
    def num_objects(self) -> int:
        return int(len(self.obj_class))

    def objects(self) -> KittiObjects:
        """The frame's labelled objects as :class:`~monojsg.geometry.KittiObjects` (score NaN)."""
        n = self.num_objects
        return KittiObjects(
            cls=np.asarray(self.obj_class, dtype=object),
            truncated=np.asarray(self.obj_truncated, dtype=np.float64).reshape(n),
            occluded=np.asarray(self.obj_occluded, dtype=np.int64).reshape(n),
            alpha=np.asarray(self.obj_alpha, dtype=np.float64).reshape(n),
            box2d=np.asarray(self.obj_box2d, dtype=np.float64).reshape(n, 4),
            dims_hwl=np.asarray(self.obj_dims_hwl, dtype=np.float64).reshape(n, 3),
            location=np.asarray(self.obj_location, dtype=np.float64).reshape(n, 3),
            rotation_y=np.asarray(self.obj_rotation_y, dtype=np.float64).reshape(n),
            score=np.full(n, np.nan),
        )

    def validate(self) -> None:
        """Check shapes and equal per-object lengths; raises ``ValueError`` naming the frame."""
        n, m = self.num_objects, len(self.noc_obj_index)
        problems = []
        for name in OBJECT_COLUMNS:
            v = getattr(self, name)
            if v is None:
                continue
            if len(v) != n:
                problems.append(f"{name} has {len(v)} entries for {n} objects")
        for name in NOC_COLUMNS:
            if len(getattr(self, name)) != m:
                problems.append(f"{name} has {len(getattr(self, name))} entries for {m} NOC samples")
        for name, k in NESTED_WIDTH.items():
            v = getattr(self, name)
            if v is not None and (np.asarray(v).ndim != 2 or np.asarray(v).shape[1] != k):
                problems.append(f"{name} must be [*, {k}], got {np.asarray(v).shape}")
        if m and (self.noc_obj_index.min() < 0 or self.noc_obj_index.max() >= n):
            problems.append("noc_obj_index out of range")
        if problems:
            raise ValueError(f"frame {self.frame_id}: " + "; ".join(problems))


def missing_column_error(where: str, column: str, purpose: str) -> ShardError:
    """The error for a shard (``where``: its path or frame) that lacks a column a consumer needs."""
    hint = (" (the column was added to schema version 1 later; re-run 'monojsg preprocess' to write it)"
            if column in ADDED_COLUMNS else "")
    return ShardError(f"{where}: no column {column!r}, needed {purpose}{hint}")


def object_fields(objects: KittiObjects) -> dict[str, Any]:
    """The label columns of a row (``obj_class`` … ``obj_rotation_y``) from per-object fields;
    the inverse of :meth:`FrameRecord.objects`."""
    return {
        "obj_class": objects.cls,
        "obj_truncated": objects.truncated,
        "obj_occluded": objects.occluded.astype(np.int8),
        "obj_alpha": objects.alpha,
        "obj_box2d": objects.box2d,
        "obj_dims_hwl": objects.dims_hwl,
        "obj_location": objects.location,
        "obj_rotation_y": objects.rotation_y,
    }
