"""Shard files for the loader: local paths or URIs (``s3://``, ``gs://``, … through :mod:`monojsg.storage`),
optionally through a local :class:`~monojsg.datasets.cache.ShardCache`, with read-ahead of row groups.

:class:`ShardSource` reads the manifest and every shard's Parquet footer once (in the process that
builds the dataset), so a bad dataset fails before any worker starts and no worker fetches a footer
again: workers open files with the footer they inherited. Per process it keeps a bounded number of
files open (LRU; an evicted file is closed, :meth:`ShardSource.close` closes the rest), counts what it
reads (:class:`ReadStats`: row groups, rows decoded, bytes read through the file), and with a cache
downloads the shards the next row groups need ahead of time, several at once (``prefetch``).
:class:`RowGroupReader` reads row groups in a background thread, ``read_ahead`` of them ahead of the
one the worker needs now (pyarrow releases the GIL while it decompresses).
"""

from __future__ import annotations

import json
import os
import threading
from collections import OrderedDict
from collections.abc import Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from monojsg import storage
from monojsg.schema import Manifest, ShardError, check_schema_version, find_manifest, shard_folder

from .cache import ShardCache
from .config import DEFAULT_DOWNLOAD_AHEAD, DEFAULT_READ_AHEAD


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


@dataclass
class ReadStats:
    """What one process read: row groups, rows decoded (every row of each row group read, as Arrow
    decodes them), and bytes read from the shard files (counted by :class:`~monojsg.storage.CountingFile`)."""

    row_groups: int = 0
    rows: int = 0
    bytes: int = 0


def manifest_digest(manifest: Manifest) -> str:
    """The identity of a shard set: sha256 over every entry's file name, sha256 and row count, in order."""
    import hashlib

    h = hashlib.sha256()
    for e in manifest.shards:
        h.update(f"{e.file}\x00{e.sha256}\x00{e.num_rows}\n".encode())
    return h.hexdigest()[:32]


class ShardSource:
    """The shard files of a manifest, their footers, and per-process open handles.

    Args:
        root: shard directory (local path or URI).
        storage_options: passed to :func:`monojsg.storage.resolve`.
        cache_dir, cache_bytes: a local cache for remote shards (``None``: stream them).
        open_files: files kept open per process.
        split: the split's manifest, in a folder that holds several (:func:`~monojsg.schema.find_manifest`).
        open_files: files kept open per process (LRU; an evicted file is closed).
        download_ahead: with a cache, shards downloaded ahead of need at once (:meth:`prefetch`).
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        storage_options: dict[str, Any] | None = None,
        cache_dir: str | os.PathLike[str] | None = None,
        cache_bytes: int = 0,
        open_files: int = 8,
        split: str | None = None,
        download_ahead: int = DEFAULT_DOWNLOAD_AHEAD,
    ) -> None:
        self.storage_options = dict(storage_options or {})
        self.manifest_uri = find_manifest(root, split, storage_options=self.storage_options)
        self.root = shard_folder(root)
        self.manifest = Manifest.read(self.manifest_uri, self.storage_options)
        self.open_files = max(1, int(open_files))
        self.download_ahead = max(1, int(download_ahead))
        self.digest = manifest_digest(self.manifest)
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
        self._reset_process_state()

    def _reset_process_state(self) -> None:
        """Handles, counters and downloads are per process (a forked or spawned worker starts afresh)."""
        self._open: OrderedDict[int, pq.ParquetFile] = OrderedDict()
        self._pid = os.getpid()
        self.stats = ReadStats()
        self._downloads: dict[int, Future] = {}
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()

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

    def own_process(self) -> None:
        """Drop what belongs to another process (a forked worker inherits its parent's handles)."""
        if self._pid != os.getpid():
            self._reset_process_state()

    def __getstate__(self) -> dict[str, Any]:
        skip = ("_open", "_pid", "stats", "_downloads", "_pool", "_lock")
        return {k: v for k, v in self.__dict__.items() if k not in skip}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._reset_process_state()

    def __len__(self) -> int:
        return len(self.files)

    def open(self, si: int) -> pq.ParquetFile:
        """Shard ``si`` as a ``ParquetFile`` (its footer from construction; cached copy when configured).

        Reads go through a :class:`~monojsg.storage.CountingFile` (``stats.bytes``); at most ``open_files`` files stay
        open (the least recently used is closed).
        """
        self.own_process()
        pf = self._open.get(si)
        if pf is not None:
            self._open.move_to_end(si)
            return pf
        f = self.files[si]
        for attempt in range(3):
            raw = None
            try:
                if f.local:
                    path = storage.local_path(f.uri)
                    if not path.exists():
                        raise ShardError(f"{f.uri}: shard file is missing")
                    raw = open(path, "rb")  # noqa: SIM115 (closed with the ParquetFile, below)
                    pre_buffer = False
                else:
                    local = self._cached(si)
                    raw = open(local, "rb") if local is not None else storage.open_input(f.uri, self.storage_options)  # noqa: SIM115
                    pre_buffer = local is None
                pf = pq.ParquetFile(pa.PythonFile(storage.CountingFile(raw, self.stats), mode="r"), metadata=self.meta[si],
                                    pre_buffer=pre_buffer)  # fmt: skip
                break
            except FileNotFoundError:  # evicted from the cache between get and open: fetch again
                if raw is not None:
                    raw.close()
                if attempt == 2:
                    raise ShardError(f"{f.uri}: the cached copy keeps disappearing (cache too small?)") from None
            except storage.StorageError as exc:
                raise ShardError(f"{f.uri}: cannot open ({exc})") from None
        self._open[si] = pf
        while len(self._open) > self.open_files:
            self._open.popitem(last=False)[1].close()
        return pf

    def _cached(self, si: int) -> Path | None:
        """The local copy of remote shard ``si`` (waiting for its prefetch, or downloading it now); ``None``
        without a cache or when the shard does not fit in it."""
        if self.cache is None:
            return None
        with self._lock:
            fut = self._downloads.pop(si, None)
        if fut is not None:
            try:
                return fut.result()
            except FileNotFoundError:
                pass  # fall through: fetch it here
        f = self.files[si]
        return self.cache.get(f.uri, f.sha256, f.size)

    def prefetch(self, shards: Iterable[int]) -> None:
        """Start downloading ``shards`` into the cache (no-op without a cache or for local shards),
        ``download_ahead`` at a time in background threads; :meth:`open` waits for them."""
        if self.cache is None:
            return
        self.own_process()
        with self._lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=self.download_ahead, thread_name_prefix="monojsg-fetch")
            for si in shards:
                f = self.files[si]
                if f.local or si in self._downloads or si in self._open:
                    continue
                self._downloads[si] = self._pool.submit(self.cache.get, f.uri, f.sha256, f.size)

    def close(self) -> None:
        """Close every open file and stop the downloads not started yet (the source can be used again)."""
        if self._pid != os.getpid():
            self._reset_process_state()
            return
        while self._open:
            self._open.popitem(last=False)[1].close()
        with self._lock:
            pool, self._pool = self._pool, None
            for fut in self._downloads.values():
                fut.cancel()
            self._downloads.clear()
        if pool is not None:
            pool.shutdown(wait=True)

    def __enter__(self) -> ShardSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def read_row_group(self, si: int, g: int, columns: Iterable[str]) -> pa.Table:
        """Row group ``g`` of shard ``si``, projected to ``columns`` (those present); counted in ``stats``."""
        pf = self.open(si)
        cols = [c for c in columns if c in pf.schema_arrow.names]
        table = pf.read_row_group(g, columns=cols)
        self.stats.row_groups += 1
        self.stats.rows += table.num_rows
        return table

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
    by one thread only. With a cache, the shards of the next ``window`` keys are downloaded ahead
    (:meth:`ShardSource.prefetch`: queued in order of need, ``source.download_ahead`` at once) — a
    worker that interleaves ``k`` row groups needs all their shards for its first batch, so the window
    should cover them (``ShardStream`` gives ``k + depth``).
    """

    def __init__(self, source: ShardSource, columns: Iterable[str], depth: int = DEFAULT_READ_AHEAD,
                 window: int | None = None) -> None:
        self.source = source
        self.columns = list(columns)
        self.depth = max(0, int(depth))
        self.window = max(1, self.depth + 1 if window is None else int(window))
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="monojsg-read")
        self._futures: dict[tuple[int, int], Future] = {}
        self._order: list[tuple[int, int]] = []
        self._next = 0

    def schedule(self, keys: list[tuple[int, int]]) -> None:
        self._order = list(keys)
        self._next = 0
        self._prefetch()

    def _prefetch(self) -> None:
        if self.source.cache is None:
            return
        want = dict.fromkeys(si for si, _ in self._order[self._next : self._next + self.window])
        self.source.prefetch(want)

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
        self._prefetch()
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
