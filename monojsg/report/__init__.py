"""``monojsg report``: a whole shard set at once — per-object and per-frame quality tables (Parquet),
coverage plots, galleries of suspicious and random objects, and a comparison of two sets.

Evaluation / visualisation layer: depends on :mod:`monojsg.geometry`, :mod:`monojsg.schema` and
:mod:`monojsg.visualization` (and the KITTI protocol constants), never on torch models. Streams
over row groups with bounded memory (:mod:`monojsg.report.scan`, :mod:`monojsg.report.aggregate`).
"""

from .aggregate import ChangeTracker, SetAggregates
from .build import build_report
from .scan import iter_row_groups, scan_shard_set
from .tables import FRAME_SCHEMA, OBJECT_SCHEMA, TABLE_COLUMNS, mask_stats, row_group_tables

__all__ = [
    "FRAME_SCHEMA",
    "OBJECT_SCHEMA",
    "TABLE_COLUMNS",
    "ChangeTracker",
    "SetAggregates",
    "build_report",
    "iter_row_groups",
    "mask_stats",
    "row_group_tables",
    "scan_shard_set",
]
