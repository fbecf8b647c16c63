"""Writing shards, locally or to an object store: :class:`ShardWriter` (streamed row groups) and :func:`write_shard`."""

from __future__ import annotations

import hashlib
import io
import json
import os
import uuid
from collections.abc import Sequence
from typing import Any

import pyarrow.parquet as pq

from monojsg import storage
from monojsg.schema.codec import records_to_table
from monojsg.schema.columns import COLUMNS, DEFAULT_ROW_GROUP_FRAMES, FrameRecord, ShardError, arrow_schema

#: Parquet key-value metadata key of what a shard says about itself (JSON): what the job passed
#: (its key, job id, fingerprint, skipped frames) plus ``data_sha256`` / ``data_bytes``, the sha256
#: and length of every byte before the footer. A manifest can be rebuilt from these (``docs/engine.md``).
SHARD_INFO_KEY = b"monojsg.shard"


def sha256_file(path: str | os.PathLike[str], chunk: int = 1 << 22, storage_options: dict[str, Any] | None = None) -> str:
    """sha256 of a local file or an object-store URI."""
    h = hashlib.sha256()
    for b in storage.iter_chunks(path, chunk, storage_options):
        h.update(b)
    return h.hexdigest()


_COMPRESSION = {name: ("none" if name == "image" else "zstd") for name in COLUMNS}


class _HashingSink(io.RawIOBase):
    """A write-only file object that forwards to ``inner`` and hashes every byte on the way.

    The Parquet writer streams through it, so the shard's sha256 is known when the file is closed
    without reading it back (locally or from an object store).
    """

    def __init__(self, inner: Any) -> None:
        super().__init__()
        self.inner = inner
        self.sha = hashlib.sha256()
        self.pos = 0

    def writable(self) -> bool:
        return True

    def write(self, b: Any) -> int:
        mv = memoryview(b)
        self.inner.write(mv)
        self.sha.update(mv)
        self.pos += mv.nbytes
        return mv.nbytes

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        self.inner.flush()


class ShardWriter:
    """Stream frames into one shard, one row group at a time; atomic and deterministic.

    Frames are buffered up to ``row_group_frames`` and written as one row group, so memory stays
    bounded by a row group whatever the shard size. ``path`` is a local path or an object-store URI
    (:mod:`monojsg.storage`):

    - **local**: the file is written under a temporary name unique to this writer
      (``path.<uuid>.tmp``), fsynced, renamed onto ``path`` by :meth:`close`, and the directory fsynced;
    - **object store** (no rename): the object is written under its final key by one (multipart)
      upload. Nothing trusts it until a manifest lists it with its checksum, which the job writes
      last; :meth:`abort` deletes the partial object.

    :meth:`close` returns the sha256 of the final bytes, computed while they are written. Use as a
    context manager; leaving the block with an exception aborts. :func:`write_shard` is this
    writer applied to a list, so both give the same bytes.

    ``info`` (JSON-able) is stored in the footer under :data:`SHARD_INFO_KEY`, with the data's
    checksum added at :meth:`close` (:func:`read_shard_info` reads it back).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        row_group_frames: int = DEFAULT_ROW_GROUP_FRAMES,
        storage_options: dict[str, Any] | None = None,
        info: dict[str, Any] | None = None,
    ) -> None:
        self.uri = os.fspath(path)
        self.local = storage.is_local(self.uri)
        self.path = storage.local_path(self.uri) if self.local else None
        self.tmp = self.path.with_name(f"{self.path.name}.{uuid.uuid4().hex[:12]}.tmp") if self.path is not None else None
        self.info = info
        self.storage_options = storage_options
        self.row_group_frames = max(1, int(row_group_frames))
        self.num_rows = 0
        self.num_row_groups = 0
        self.num_bytes = 0  # the file's size, known after close()
        self.frame_ids: list[str] = []
        self._buffer: list[FrameRecord] = []
        self._writer: pq.ParquetWriter | None = None
        self._raw: Any = None
        self._sink: _HashingSink | None = None
        self._closed = False

    def _open(self) -> pq.ParquetWriter:
        if self._writer is None:
            if self.tmp is not None:
                self.tmp.parent.mkdir(parents=True, exist_ok=True)
                self._raw = open(self.tmp, "wb")  # noqa: SIM115 - closed in close()/abort()
            else:
                self._raw = storage.open_output(self.uri, self.storage_options)
            self._sink = _HashingSink(self._raw)
            self._writer = pq.ParquetWriter(
                self._sink,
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
        """Flush and commit the file (local: fsync + rename + directory fsync); returns its sha256."""
        if self._closed:
            raise ShardError(f"{self.uri}: writer already closed")
        self._flush()
        writer = self._open()
        if self.info is not None:
            assert self._sink is not None
            meta = {**self.info, "data_sha256": self._sink.sha.hexdigest(), "data_bytes": self._sink.pos}
            writer.add_key_value_metadata({SHARD_INFO_KEY.decode(): json.dumps(meta, sort_keys=True)})
        writer.close()  # a shard without frames is a valid 0-row file
        assert self._sink is not None
        digest = self._sink.sha.hexdigest()
        self.num_bytes = self._sink.pos
        try:
            if self.tmp is not None and self.path is not None:
                self._raw.flush()
                os.fsync(self._raw.fileno())
                self._raw.close()
                self.tmp.replace(self.path)
                storage.fsync_dir(self.path.parent)
            else:
                self._raw.close()  # completes the upload
        except OSError as exc:
            self.abort()
            raise ShardError(f"{self.uri}: could not write the shard ({exc})") from None
        self._closed = True
        return digest

    def abort(self) -> None:
        """Drop what was written: the temporary file locally, the partial object remotely."""
        if self._writer is not None:
            try:
                self._writer.close()
            except Exception:  # noqa: BLE001 - best effort on an error path
                pass
        if self._raw is not None:
            try:
                self._raw.close()
            except Exception:  # noqa: BLE001
                pass
        if self.tmp is not None:
            self.tmp.unlink(missing_ok=True)
        elif self._raw is not None:
            try:
                storage.delete(self.uri, self.storage_options)
            except OSError:
                pass
        self._closed = True

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and not self._closed:
            self.abort()


def read_shard_info(pf: pq.ParquetFile, size: int) -> dict[str, Any] | None:
    """What a shard says about itself (:data:`SHARD_INFO_KEY`), or None when it has nothing (older shards).

    ``size`` is the file's length: ``data_bytes`` must equal the offset of its footer, so that the
    data's checksum can be checked by reading ``data_bytes`` bytes.
    """
    raw = (pf.metadata.metadata or {}).get(SHARD_INFO_KEY)
    if raw is None:
        return None
    try:
        info = json.loads(raw)
    except json.JSONDecodeError:
        return None
    footer = size - 8 - pf.metadata.serialized_size
    return info if isinstance(info, dict) and info.get("data_bytes") == footer else None


def write_shard(
    path: str | os.PathLike[str],
    records: Sequence[FrameRecord],
    row_group_frames: int = DEFAULT_ROW_GROUP_FRAMES,
    storage_options: dict[str, Any] | None = None,
) -> str:
    """Write records to ``path`` atomically (``path.tmp`` then rename); returns the file's sha256.

    Images are already compressed, so the Parquet pages use no compression for the image column
    and zstd for the rest; written deterministically (same records → same bytes).
    """
    with ShardWriter(path, row_group_frames, storage_options) as w:
        for r in records:
            w.write(r)
        return w.close()
