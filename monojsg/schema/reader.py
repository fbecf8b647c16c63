"""Reading shards: the version check, :func:`opened_shard` and :class:`ShardReader` (random access for
evaluation and viz). Every reader closes what it opens: ``opened_shard`` is a context manager, and a
``ShardReader`` keeps at most ``open_files`` shards open (LRU) and closes them on :meth:`ShardReader.close`."""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from monojsg import storage
from monojsg.schema.codec import table_to_records
from monojsg.schema.columns import SCHEMA_VERSION, SCHEMA_VERSION_KEY, FrameRecord, ShardError
from monojsg.schema.manifest import Manifest, shard_folder


def check_schema_version(path: str | os.PathLike[str], schema: pa.Schema | None = None, storage_options: dict[str, Any] | None = None) -> None:
    """Raise :class:`ShardError` unless ``path`` (local or a URI) is a shard of version :data:`SCHEMA_VERSION`."""
    if schema is None:
        with opened_shard(path, storage_options, check_version=False) as pf:
            schema = pf.schema_arrow
    meta = schema.metadata or {}
    version = meta.get(SCHEMA_VERSION_KEY)
    if version is None:
        raise ShardError(f"{path}: no '{SCHEMA_VERSION_KEY.decode()}' in the Parquet metadata; not a monojsg shard")
    if version.decode() != str(SCHEMA_VERSION):
        raise ShardError(
            f"{path}: shard schema version {version.decode()} is not supported by this monojsg "
            f"(expects {SCHEMA_VERSION}); re-run 'monojsg preprocess' or upgrade monojsg"
        )


def open_shard(
    path: str | os.PathLike[str],
    storage_options: dict[str, Any] | None = None,
    check_version: bool = True,
    expected_bytes: int | None = None,
    listed: bool = False,
) -> pq.ParquetFile:
    """Open one shard (local or a URI) for reading, with clear errors naming it.

    Checks the schema version, and the file size against ``expected_bytes`` (the manifest's
    ``num_bytes``) when given: a truncated or replaced object is refused before any row is read.
    ``listed``: the shard comes from a manifest, so a missing file is reported as such.
    The caller owns the file: ``pf.close(force=True)`` closes it (or use :func:`opened_shard`).
    """
    uri = os.fspath(path)
    try:
        f = storage.open_input(uri, storage_options)
    except storage.StorageError as exc:
        if exc.errno == 2:
            missing = "shard file listed in the manifest is missing" if listed else "shard file not found"
            raise ShardError(f"{uri}: {missing}") from None
        raise ShardError(f"{uri}: shard cannot be opened ({exc})") from None
    try:
        if expected_bytes is not None:
            size = f.size()
            if size != expected_bytes:
                raise ShardError(f"{uri}: {size} bytes, the manifest says {expected_bytes}; the shard was changed or truncated")
        try:
            pf = pq.ParquetFile(f)
        except (OSError, pa.ArrowInvalid) as exc:
            raise ShardError(f"{uri}: not a readable Parquet file ({exc})") from None
        if check_version:
            check_schema_version(uri, pf.schema_arrow)
    except BaseException:
        f.close()
        raise
    return pf


@contextmanager
def opened_shard(path: str | os.PathLike[str], storage_options: dict[str, Any] | None = None, **kwargs: Any) -> Iterator[pq.ParquetFile]:
    """:func:`open_shard` as a context manager: the file is closed when the block ends."""
    pf = open_shard(path, storage_options, **kwargs)
    try:
        yield pf
    finally:
        pf.close(force=True)


class ShardReader:
    """Map-style random access to the frames of a shard directory (for evaluation and viz).

    ``len(reader)``, ``reader[i]`` → :class:`FrameRecord`, ``reader.by_frame_id(fid)``, and
    ``reader.frame_ids``. Row groups are read on demand (one cached), optionally projecting
    ``columns``. Every shard is opened once at construction (footer, size and version checked) and
    closed again; later reads reopen it with the footer kept, at most ``open_files`` at once (LRU).
    ``close()`` (or a ``with`` block) closes what is open. ``split`` picks the manifest of a folder
    that holds several (:func:`find_manifest`).
    """

    def __init__(
        self, root: str | os.PathLike[str], columns: Iterable[str] | None = None, storage_options: dict[str, Any] | None = None,
        open_files: int = 8,
        split: str | None = None,
    ) -> None:
        self.manifest = Manifest.read(root, storage_options, split=split)
        self.root = shard_folder(root)
        self.storage_options = storage_options
        self.columns = None if columns is None else list(dict.fromkeys(["frame_id", *columns]))
        self.open_files = max(1, int(open_files))
        self._index: list[tuple[int, int, int]] = []  # (shard, row group, row in group)
        self._meta: list[pq.FileMetaData] = []
        self._open: OrderedDict[int, pq.ParquetFile] = OrderedDict()
        self.frame_ids: list[str] = []
        for si, entry in enumerate(self.manifest.shards):
            with opened_shard(self._uri(si), self.storage_options, expected_bytes=entry.num_bytes, listed=True) as pf:
                meta = pf.metadata
            self._meta.append(meta)
            row = 0
            for rg in range(meta.num_row_groups):
                n = meta.row_group(rg).num_rows
                self._index.extend((si, rg, j) for j in range(n))
                row += n
            if row != entry.num_rows:
                raise ShardError(f"{self._uri(si)}: {row} rows, manifest says {entry.num_rows}")
            self.frame_ids.extend(entry.frame_ids)
        self._by_id = {fid: i for i, fid in enumerate(self.frame_ids)}
        self._cache: tuple[tuple[int, int], list[FrameRecord]] | None = None

    def _uri(self, si: int) -> str:
        return storage.join(self.root, self.manifest.shards[si].file)

    def _file(self, si: int) -> pq.ParquetFile:
        pf = self._open.get(si)
        if pf is not None:
            self._open.move_to_end(si)
            return pf
        try:
            f = storage.open_input(self._uri(si), self.storage_options)
        except storage.StorageError as exc:
            raise ShardError(f"{self._uri(si)}: shard cannot be opened ({exc})") from None
        pf = self._open[si] = pq.ParquetFile(f, metadata=self._meta[si])
        while len(self._open) > self.open_files:
            self._open.popitem(last=False)[1].close(force=True)
        return pf

    def close(self) -> None:
        """Close the open shard files (the reader stays usable: later reads reopen them)."""
        while self._open:
            self._open.popitem(last=False)[1].close(force=True)

    def __enter__(self) -> ShardReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, i: int) -> FrameRecord:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        si, rg, j = self._index[i]
        if self._cache is None or self._cache[0] != (si, rg):
            table = self._file(si).read_row_group(rg, columns=self.columns)
            self._cache = ((si, rg), table_to_records(table))
        return self._cache[1][j]

    def by_frame_id(self, frame_id: str) -> FrameRecord:
        if frame_id not in self._by_id:
            raise KeyError(f"frame {frame_id!r} is not in {self.root}")
        return self[self._by_id[frame_id]]
