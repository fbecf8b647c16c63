"""A local cache of remote shard files, bounded in bytes, shared by every worker and rank of a machine.

Files are keyed by the manifest's sha256 (content addressed: a re-written shard has a new key) and
stored as ``<key>.parquet`` in ``cache_dir``. Concurrency (several workers and ranks on one
machine, processes only, POSIX):

- one process downloads a file, the others wait on its per-file lock (``fcntl.flock`` on
  ``<key>.lock``) and then find it in place;
- the download goes to ``<key>.<pid>.part``, is hashed while it streams and checked against the
  manifest's sha256 (once per cached file: a hit is not re-hashed), fsynced and renamed onto
  ``<key>.parquet`` (atomic), so a reader never sees a partial file;
- space is reserved under the directory lock (``cache.lock``) before downloading: the ``.part``
  file is extended to the full size, the least recently used ``.parquet`` files (by mtime; a hit
  touches its file) are deleted until the sum of all files fits ``max_bytes``. A deleted file stays
  readable by the processes that have it open (POSIX unlink), and a process that finds its file
  gone fetches it again. ``.part`` files of dead processes are removed.

A file larger than ``max_bytes`` is not cached (the caller streams it).
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from monojsg import storage
from monojsg.schema import ShardError

#: Chunk of a streamed download (bytes).
DOWNLOAD_CHUNK = 1 << 22


@contextmanager
def _flock(path: Path):
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except OSError as exc:
        return exc.errno == errno.EPERM
    return True


class ShardCache:
    """``cache_dir`` holding at most ``max_bytes`` of shard files (LRU).

    ``get(uri, sha256, size)`` → the local path of a verified copy, or ``None`` when the file is
    larger than the whole cache. ``downloaded_bytes`` counts what this process fetched.
    """

    def __init__(self, cache_dir: str | os.PathLike[str], max_bytes: int, storage_options: dict[str, Any] | None = None) -> None:
        if max_bytes <= 0:
            raise ValueError(f"cache_bytes must be positive, got {max_bytes}")
        self.dir = Path(cache_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.max_bytes = int(max_bytes)
        self.storage_options = dict(storage_options or {})
        self.downloaded_bytes = 0

    def __getstate__(self) -> dict[str, Any]:  # a worker counts its own downloads
        return {**self.__dict__, "downloaded_bytes": 0}

    @staticmethod
    def key(uri: str, sha256: str, size: int) -> str:
        if sha256:
            return sha256[:40]
        return hashlib.sha256(f"{uri}|{size}".encode()).hexdigest()[:40]

    def path(self, uri: str, sha256: str, size: int) -> Path:
        return self.dir / f"{self.key(uri, sha256, size)}.parquet"

    def get(self, uri: str, sha256: str, size: int) -> Path | None:
        """A verified local copy of ``uri`` (downloaded on a miss), or ``None`` if it cannot fit."""
        if size > self.max_bytes:
            return None
        final = self.path(uri, sha256, size)
        if self._touch(final):
            return final
        with _flock(final.with_suffix(".lock")):
            if self._touch(final):
                return final
            part = final.with_name(f"{final.stem}.{os.getpid()}.part")
            self._reserve(part, size)
            try:
                self._download(uri, sha256, size, part)
                os.replace(part, final)
            except BaseException:
                part.unlink(missing_ok=True)
                raise
            storage.fsync_dir(self.dir)
        return final

    def _touch(self, path: Path) -> bool:
        try:
            os.utime(path)
            return True
        except FileNotFoundError:
            return False

    def _reserve(self, part: Path, size: int) -> None:
        """Make room for ``size`` bytes (LRU eviction) and claim it with ``part`` (under the directory lock)."""
        with _flock(self.dir / "cache.lock"):
            entries, used = [], 0
            for p in self.dir.iterdir():
                if p.suffix == ".part":
                    pid = p.stem.rsplit(".", 1)[-1]
                    if pid.isdigit() and not _alive(int(pid)):
                        p.unlink(missing_ok=True)
                        continue
                elif p.suffix != ".parquet":
                    continue
                try:
                    st = p.stat()
                except FileNotFoundError:
                    continue
                used += st.st_size
                if p.suffix == ".parquet":
                    entries.append((st.st_mtime_ns, st.st_size, p))
            entries.sort()
            for _, sz, p in entries:
                if used + size <= self.max_bytes:
                    break
                p.unlink(missing_ok=True)
                used -= sz
            with open(part, "wb") as f:
                f.truncate(size)

    def _download(self, uri: str, sha256: str, size: int, part: Path) -> None:
        h = hashlib.sha256()
        n = 0
        try:
            with open(part, "r+b") as f:
                for chunk in storage.iter_chunks(uri, DOWNLOAD_CHUNK, self.storage_options):
                    h.update(chunk)
                    f.write(chunk)
                    n += len(chunk)
                f.truncate(n)
                f.flush()
                os.fsync(f.fileno())
        except storage.StorageError as exc:
            raise ShardError(f"{uri}: cannot download into the cache {self.dir} ({exc})") from None
        self.downloaded_bytes += n
        if n != size:
            raise ShardError(f"{uri}: downloaded {n} bytes, the shard has {size}")
        if sha256 and h.hexdigest() != sha256:
            raise ShardError(f"{uri}: sha256 {h.hexdigest()} does not match the manifest's {sha256}")

    def used_bytes(self) -> int:
        """Bytes held by the cache directory now (complete files and reservations)."""
        total = 0
        for p in self.dir.iterdir():
            if p.suffix in (".parquet", ".part"):
                try:
                    total += p.stat().st_size
                except FileNotFoundError:
                    pass
        return total
