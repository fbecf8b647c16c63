"""Streaming pass over a shard set: one row group at a time → ``objects.parquet``, ``frames.parquet``
and the bounded aggregates. Memory is one row group of the projected columns plus the aggregates,
whatever the number of frames."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from monojsg import storage
from monojsg.schema import Manifest, ShardError, opened_shard, shard_folder

from .aggregate import ChangeTracker, SetAggregates
from .tables import LIDAR_COLUMN, TABLE_COLUMNS, extra_count_columns, row_group_tables, skipped_frames_table


@dataclass
class RowGroup:
    shard: str
    index: int  # row group within the shard
    first_frame: int  # manifest-order index of its first frame
    table: pa.Table


def iter_row_groups(root: str | Path, columns: list[str]) -> Iterator[RowGroup]:
    """Every row group of the shard set in manifest order, projected to ``columns`` (those present).

    One shard file is open at a time (closed before the next is opened, or when the iteration stops)."""
    man = Manifest.read(root)
    folder = shard_folder(root)
    first = 0
    for entry in man.shards:
        path = storage.join(folder, entry.file)
        with opened_shard(path, expected_bytes=entry.num_bytes, listed=True) as pf:
            have = [c for c in columns if c in pf.schema_arrow.names]
            for rg in range(pf.metadata.num_row_groups):
                t = pf.read_row_group(rg, columns=have)
                yield RowGroup(entry.file, rg, first, t)
                first += t.num_rows


class _TableSink:
    """``ParquetWriter`` to ``<path>.tmp``, renamed on :meth:`close` (a killed report leaves no half file)."""

    def __init__(self, path: Path, schema: pa.Schema) -> None:
        self.path = path
        self.tmp = path.with_name(path.name + ".tmp")
        self.writer = pq.ParquetWriter(self.tmp, schema, compression="zstd")

    def write(self, table: pa.Table) -> None:
        if table.num_rows:
            self.writer.write_table(table)

    def close(self) -> None:
        self.writer.close()
        self.tmp.replace(self.path)


def scan_shard_set(
    root: str | Path,
    name: str,
    out_dir: str | Path | None = None,
    seed: int = 0,
    with_lidar: bool = True,
    change_tracker: ChangeTracker | None = None,
    keep_counts: bool = False,
    progress: Callable[[int], None] | None = None,
) -> tuple[SetAggregates, dict[str, tuple[np.ndarray, np.ndarray]] | None]:
    """One pass over the shard set ``root``.

    Writes ``objects.parquet`` / ``frames.parquet`` to ``out_dir`` (when given), folds every row group
    into a :class:`SetAggregates`, feeds ``change_tracker`` and, with ``keep_counts``, returns the
    per-frame ``(classes, num_noc)`` needed to compare another set against this one.
    """
    man = Manifest.read(root)
    agg = SetAggregates(name, seed=seed)
    agg.skipped = list(man.skipped)
    counts: dict[str, tuple[np.ndarray, np.ndarray]] | None = {} if keep_counts else None
    extras: list[str] = []
    if man.shards:
        try:
            with opened_shard(storage.join(shard_folder(root), man.shards[0].file)) as pf:
                extras = extra_count_columns(pf.schema_arrow.names)
        except ShardError:
            pass  # iter_row_groups names the file and the problem
    cols = list(TABLE_COLUMNS) + ([LIDAR_COLUMN] if with_lidar else []) + extras
    sinks = None
    if out_dir is not None:
        from .tables import FRAME_SCHEMA, object_schema

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        sinks = (_TableSink(out / "objects.parquet", object_schema(extras)),
                 _TableSink(out / "frames.parquet", FRAME_SCHEMA))  # fmt: skip
    try:
        for rg in iter_row_groups(root, cols):
            try:
                t = row_group_tables(rg.table, rg.shard, rg.index, rg.first_frame, with_lidar, extras)
            except (pa.ArrowInvalid, ValueError, IndexError) as exc:
                raise ShardError(f"{storage.join(root, rg.shard)}: row group {rg.index}: cannot be tabulated ({exc})") from exc
            agg.add(t.objects, t.frames)
            if change_tracker is not None:
                change_tracker.add(t.objects)
            if counts is not None:
                _keep_counts(t.objects, counts)
            if sinks:
                sinks[0].write(t.objects)
                sinks[1].write(t.frames)
            if progress:
                progress(rg.table.num_rows)
        if sinks:
            sinks[1].write(skipped_frames_table(agg.skipped, agg.frames))
            for s in sinks:
                s.close()
            sinks = None
    finally:
        if sinks:
            for s in sinks:
                s.writer.close()
                s.tmp.unlink(missing_ok=True)
    return agg, counts


def _keep_counts(objects: pa.Table, counts: dict) -> None:
    fid = objects.column("frame_id").to_numpy(zero_copy_only=False).astype(object)
    cls = objects.column("class").to_numpy(zero_copy_only=False).astype(object)
    n = objects.column("num_noc").to_numpy(zero_copy_only=False).astype(np.int32)
    if not len(fid):
        return
    starts = np.flatnonzero(np.r_[True, fid[1:] != fid[:-1]])
    for s, e in zip(starts, np.r_[starts[1:], len(fid)]):
        counts[fid[s]] = (cls[s:e].copy(), n[s:e].copy())
