"""The shard schema (version 1): one Parquet row per frame, defined once here.

Documented for users in ``docs/schema.md``. Writers stamp ``monojsg.schema_version`` into the
Parquet key-value metadata; :func:`check_schema_version` refuses anything else. Nested ``[N, k]``
columns are lists of fixed-size lists; :func:`table_to_records` flattens them row-major (flat lists
of ``N·k`` values are accepted too).

Next to the shards, one manifest per (dataset, split), ``manifest-<dataset>-<split>.json``
(:class:`Manifest`, found by :func:`find_manifest`), records the schema version, the job's
config, the code version, per shard its file, frame ids, row count and sha256, and the frames
that were skipped with the reason.

Modules: :mod:`.columns` (names, Arrow types, the in-memory row :class:`FrameRecord`),
:mod:`.codec` (mask RLE; records ↔ Arrow tables), :mod:`.writer` (:class:`ShardWriter`),
:mod:`.manifest` (:class:`Manifest`), :mod:`.reader` (version check, :class:`ShardReader`).

This package depends on numpy and pyarrow only (no torch), so preprocessing, evaluation and
visualisation can use it.
"""

from monojsg.schema.codec import mask_to_rle, records_to_table, rle_area, rle_to_mask, table_to_records
from monojsg.schema.columns import (
    COLUMNS,
    DEFAULT_ROW_GROUP_FRAMES,
    MANIFEST_FORMAT,
    MANIFEST_NAME,
    NESTED_WIDTH,
    NOC_COLUMNS,
    NULLABLE,
    OBJECT_COLUMNS,
    SCHEMA_VERSION,
    SCHEMA_VERSION_KEY,
    FrameRecord,
    ShardError,
    arrow_schema,
    object_fields,
)
from monojsg.schema.manifest import (
    Manifest,
    ManifestCorrupt,
    ManifestNotFound,
    ManifestUnreadable,
    ShardEntry,
    find_manifest,
    list_manifests,
    manifest_name,
    safe_name,
    shard_folder,
)
from monojsg.schema.reader import ShardReader, check_schema_version, open_shard, opened_shard
from monojsg.schema.writer import SHARD_INFO_KEY, ShardWriter, read_shard_info, sha256_file, write_shard

__all__ = [
    "COLUMNS",
    "DEFAULT_ROW_GROUP_FRAMES",
    "MANIFEST_FORMAT",
    "MANIFEST_NAME",
    "NESTED_WIDTH",
    "NOC_COLUMNS",
    "NULLABLE",
    "OBJECT_COLUMNS",
    "SCHEMA_VERSION",
    "SCHEMA_VERSION_KEY",
    "SHARD_INFO_KEY",
    "FrameRecord",
    "Manifest",
    "ManifestCorrupt",
    "ManifestNotFound",
    "ManifestUnreadable",
    "ShardEntry",
    "ShardError",
    "ShardReader",
    "ShardWriter",
    "arrow_schema",
    "check_schema_version",
    "find_manifest",
    "list_manifests",
    "manifest_name",
    "safe_name",
    "shard_folder",
    "mask_to_rle",
    "object_fields",
    "open_shard",
    "read_shard_info",
    "opened_shard",
    "records_to_table",
    "rle_area",
    "rle_to_mask",
    "sha256_file",
    "table_to_records",
    "write_shard",
]
