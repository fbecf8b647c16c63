"""Shard files for the loader: local paths or URIs (``s3://``, ``gs://``, … through :mod:`monojsg.storage`),
optionally through a local :class:`~monojsg.datasets.cache.ShardCache`, with read-ahead of row groups.

:class:`ShardSource` reads the manifest and every shard's Parquet footer once (in the process that
builds the dataset), so a bad dataset fails before any worker starts and no worker fetches a footer
again: workers open files with the footer they inherited. Per process it keeps a few files open
(LRU). :class:`RowGroupReader` reads row groups in a background thread, ``read_ahead`` of them ahead
of the one the worker needs now (pyarrow releases the GIL while it reads and decompresses).
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from collections.abc import Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from monojsg import storage
from monojsg.schema import Manifest, ShardError, check_schema_version, find_manifest, shard_folder

from .cache import ShardCache
from .config import DEFAULT_READ_AHEAD


def shard_uri(root: str, file: str) -> str:
    """Where a manifest entry's file lives: ``file`` itself when absolute (or a URI), else under ``root``."""
    if "://" in file or os.path.isabs(file):
        return file
    return storage.join(root, file)


#: Threads reading the footers of remote shards at construction.
FOOTER_THREADS = 16
#: Parquet's trailer: 4-byte little-endian footer length + the magic.
_PARQUET_MAGIC = b"PAR1"


def read_footer(f: pa.NativeFile, size: int) -> pq.FileMetaData:
    """The footer of a Parquet file in two exact range reads (trailer, then metadata).

    ``pq.read_metadata`` on a remote file reads a speculative 64 KiB tail, more than a small
    shard's footer; on an object store every byte is a transferred byte.
    """
    if size < 12:
        raise ValueError(f"{size} bytes is too small for a Parquet file")
    trailer = f.read_at(8, size - 8)
    if trailer[4:] != _PARQUET_MAGIC:
        raise ValueError("no Parquet magic at the end of the file")
    n = int.from_bytes(trailer[:4], "little")
    if n + 12 > size:
        raise ValueError(f"footer length {n} exceeds the file size {size}")
    footer = f.read_at(n, size - 8 - n)
    return pq.read_metadata(pa.BufferReader(_PARQUET_MAGIC + footer + trailer))


@dataclass(frozen=True)
class ShardFile:
    uri: str
    sha256: str
    size: int
    local: bool


class ShardSource:
    """The shard files of a manifest, their footers, and per-process open handles.

    Args:
        root: shard directory (local path or URI).
        storage_options: passed to :func:`monojsg.storage.resolve`.
        cache_dir, cache_bytes: a local cache for remote shards (``None``: stream them).
        open_files: files kept open per process.
        split: the split's manifest, in a folder that holds several (:func:`~monojsg.schema.find_manifest`).
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        storage_options: dict[str, Any] | None = None,
        cache_dir: str | os.PathLike[str] | None = None,
        cache_bytes: int = 0,
        open_files: int = 8,
        split: str | None = None,
    ) -> None:
        self.storage_options = dict(storage_options or {})
        self.manifest_uri = find_manifest(root, split, storage_options=self.storage_options)
        self.root = shard_folder(root)
        self.manifest = Manifest.read(self.manifest_uri, self.storage_options)
        self.open_files = max(1, int(open_files))
        self.files: list[ShardFile] = []
        self.meta: list[pq.FileMetaData] = []
        remote = any(not storage.is_local(shard_uri(self.root, e.file)) for e in self.manifest.shards)
        if remote and len(self.manifest.shards) > 1:  # footers of an object store: latency-bound, in parallel
            with ThreadPoolExecutor(max_workers=FOOTER_THREADS, thread_name_prefix="monojsg-footer") as pool:
                probed = list(pool.map(self._probe, self.manifest.shards))
        else:
            probed = [self._probe(e) for e in self.manifest.shards]
        for f, meta in probed:
            self.files.append(f)
            self.meta.append(meta)
        self.cache = None
        if cache_dir is not None and any(not f.local for f in self.files):
            self.cache = ShardCache(cache_dir, cache_bytes, self.storage_options)
        self._open: OrderedDict[int, pq.ParquetFile] = OrderedDict()
        self._pid = os.getpid()

    def _probe(self, entry: Any) -> tuple[ShardFile, pq.FileMetaData]:
        """One manifest entry's file: size (checked against ``num_bytes``), footer, schema version, rows."""
        uri = shard_uri(self.root, entry.file)
        try:
            with storage.open_input(uri, self.storage_options) as f:
                size = f.size()
                if entry.num_bytes is not None and size != entry.num_bytes:
                    raise ShardError(f"{uri}: {size} bytes, the manifest says {entry.num_bytes}; "
                                     "the shard was changed or truncated")  # fmt: skip
                meta = read_footer(f, size)
        except storage.StorageError as exc:
            if getattr(exc, "errno", None) == 2:
                raise ShardError(f"{uri}: shard file listed in {self.manifest_uri} is missing") from None
            raise ShardError(f"{uri}: cannot read ({exc})") from None
        except (OSError, pa.ArrowInvalid, ValueError) as exc:
            raise ShardError(f"{uri}: not a readable Parquet file ({exc})") from None
        check_schema_version(uri, meta.schema.to_arrow_schema())
        if meta.num_rows != entry.num_rows:
            raise ShardError(f"{uri}: {meta.num_rows} rows, the manifest says {entry.num_rows}")
        return ShardFile(uri, entry.sha256, size, storage.is_local(uri)), meta

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_open": OrderedDict()}

    def __len__(self) -> int:
        return len(self.files)

    def open(self, si: int) -> pq.ParquetFile:
        """Shard ``si`` as a ``ParquetFile`` (its footer from construction; cached copy when configured)."""
        if self._pid != os.getpid():  # a forked worker: handles of the parent are not ours
            self._open = OrderedDict()
            self._pid = os.getpid()
        pf = self._open.get(si)
        if pf is not None:
            self._open.move_to_end(si)
            return pf
        f = self.files[si]
        for attempt in range(3):
            try:
                if f.local:
                    path = storage.local_path(f.uri)
                    if not path.exists():
                        raise ShardError(f"{f.uri}: shard file is missing")
                    pf = pq.ParquetFile(path, metadata=self.meta[si])
                else:
                    local = self.cache.get(f.uri, f.sha256, f.size) if self.cache is not None else None
                    if local is not None:
                        pf = pq.ParquetFile(local, metadata=self.meta[si])
                    else:
                        pf = pq.ParquetFile(storage.open_input(f.uri, self.storage_options), metadata=self.meta[si], pre_buffer=True)
                break
            except FileNotFoundError:  # evicted from the cache between get and open: fetch again
                if attempt == 2:
                    raise ShardError(f"{f.uri}: the cached copy keeps disappearing (cache too small?)") from None
            except storage.StorageError as exc:
                raise ShardError(f"{f.uri}: cannot open ({exc})") from None
        self._open[si] = pf
        while len(self._open) > self.open_files:
            self._open.popitem(last=False)
        return pf

    def read_row_group(self, si: int, g: int, columns: Iterable[str]) -> pa.Table:
        pf = self.open(si)
        cols = [c for c in columns if c in pf.schema_arrow.names]
        return pf.read_row_group(g, columns=cols)

    def summary(self) -> dict[str, Any]:
        return {"root": self.root, "shards": len(self.files), "bytes": sum(f.size for f in self.files),
                "remote": any(not f.local for f in self.files), "cache": None if self.cache is None else str(self.cache.dir)}

    def __repr__(self) -> str:
        return f"ShardSource({json.dumps(self.summary())})"


class RowGroupReader:
    """Reads row groups of a :class:`ShardSource` in one background thread, ``depth`` ahead.

    ``schedule(keys)`` gives the order in which ``(shard, row_group)`` keys will be needed;
    ``get(key)`` returns the table (waiting for it if it is still being read) and keeps up to
    ``depth`` later ones in flight. One thread does every read, so the source's handles are used
    by one thread only.
    """

    def __init__(self, source: ShardSource, columns: Iterable[str], depth: int = DEFAULT_READ_AHEAD) -> None:
        self.source = source
        self.columns = list(columns)
        self.depth = max(0, int(depth))
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="monojsg-read")
        self._futures: dict[tuple[int, int], Future] = {}
        self._order: list[tuple[int, int]] = []
        self._next = 0

    def schedule(self, keys: list[tuple[int, int]]) -> None:
        self._order = list(keys)
        self._next = 0

    def _submit(self, key: tuple[int, int]) -> Future:
        fut = self._futures.get(key)
        if fut is None:
            fut = self._futures[key] = self._pool.submit(self.source.read_row_group, key[0], key[1], self.columns)
        return fut

    def get(self, key: tuple[int, int]) -> pa.Table:
        """The table of ``key`` — the next key of the schedule — and the next ``depth`` keys put in flight."""
        fut = self._submit(key)
        if self._next < len(self._order) and self._order[self._next] == key:
            self._next += 1
        for k in self._order[self._next : self._next + self.depth]:
            self._submit(k)
        try:
            return fut.result()
        finally:
            self._futures.pop(key, None)

    def close(self) -> None:
        for f in self._futures.values():
            f.cancel()
        self._futures.clear()
        self._pool.shutdown(wait=True)
