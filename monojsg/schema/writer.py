"""Writing shards: :class:`ShardWriter` (streamed row groups, atomic rename) and :func:`write_shard`."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from pathlib import Path

import pyarrow.parquet as pq

from monojsg.schema.codec import records_to_table
from monojsg.schema.columns import COLUMNS, DEFAULT_ROW_GROUP_FRAMES, FrameRecord, ShardError, arrow_schema


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


_COMPRESSION = {name: ("none" if name == "image" else "zstd") for name in COLUMNS}


class ShardWriter:
    """Stream frames into one shard, one row group at a time; atomic and deterministic.

    Frames are buffered up to ``row_group_frames`` and written as one row group, so memory stays
    bounded by a row group whatever the shard size. The file is written as ``path.tmp`` and renamed
    onto ``path`` by :meth:`close` (after an fsync), which returns the sha256 of the final file. Use
    as a context manager; leaving the block with an exception removes the temporary file.
    :func:`write_shard` is this writer applied to a list, so both give the same bytes.
    """

    def __init__(self, path: str | Path, row_group_frames: int = DEFAULT_ROW_GROUP_FRAMES) -> None:
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        self.row_group_frames = max(1, int(row_group_frames))
        self.num_rows = 0
        self.num_row_groups = 0
        self.frame_ids: list[str] = []
        self._buffer: list[FrameRecord] = []
        self._writer: pq.ParquetWriter | None = None
        self._closed = False

    def _open(self) -> pq.ParquetWriter:
        if self._writer is None:
            self._writer = pq.ParquetWriter(
                self.tmp,
                arrow_schema(),
                compression=_COMPRESSION,
                write_statistics=["frame_id"],
                use_dictionary=["dataset", "split", "image_format"],
            )
        return self._writer

    def write(self, record: FrameRecord) -> None:
        """Add one frame (validated)."""
        record.validate()
        self._buffer.append(record)
        self.frame_ids.append(record.frame_id)
        self.num_rows += 1
        if len(self._buffer) >= self.row_group_frames:
            self._flush()

    def _flush(self) -> None:
        if self._buffer:
            self._open().write_table(records_to_table(self._buffer), row_group_size=len(self._buffer))
            self.num_row_groups += 1
            self._buffer = []

    def close(self) -> str:
        """Flush, fsync, rename onto ``path``; returns the file's sha256."""
        if self._closed:
            raise ShardError(f"{self.path}: writer already closed")
        self._flush()
        self._open().close()  # a shard without frames is a valid 0-row file
        with open(self.tmp, "rb+") as f:
            os.fsync(f.fileno())
        digest = sha256_file(self.tmp)
        self.tmp.replace(self.path)
        self._closed = True
        return digest

    def abort(self) -> None:
        """Drop the temporary file (the final path is left untouched)."""
        if self._writer is not None:
            try:
                self._writer.close()
            except Exception:  # noqa: BLE001 - best effort on an error path
                pass
        self.tmp.unlink(missing_ok=True)
        self._closed = True

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and not self._closed:
            self.abort()


def write_shard(path: str | Path, records: Sequence[FrameRecord], row_group_frames: int = DEFAULT_ROW_GROUP_FRAMES) -> str:
    """Write records to ``path`` atomically (``path.tmp`` then rename); returns the file's sha256.

    Images are already compressed, so the Parquet pages use no compression for the image column
    and zstd for the rest; written deterministically (same records → same bytes).
    """
    with ShardWriter(path, row_group_frames) as w:
        for r in records:
            w.write(r)
        return w.close()
