"""Storage: local paths and object-store URIs (``s3://``, ``gs://``, …) through :mod:`pyarrow.fs`.

Everything in monojsg that reads or writes a dataset tree, shards or a manifest goes through this
module, so every command accepts a local path or a URI alike::

    fs, path = resolve("s3://bucket/kitti/shards")        # (pyarrow FileSystem, fs-native path)
    data = read_bytes(join("s3://bucket/kitti", "training/calib/000000.txt"))
    write_bytes("s3://bucket/out/manifest.json", payload)  # one PUT: atomic on an object store

Schemes:

- a plain path or ``file://`` → :class:`pyarrow.fs.LocalFileSystem`;
- ``s3://`` → :class:`pyarrow.fs.S3FileSystem`; ``gs://`` / ``gcs://`` → :class:`pyarrow.fs.GcsFileSystem`;
- any other scheme fsspec knows (``memory://``, ``az://`` with adlfs, …) → fsspec through
  :class:`pyarrow.fs.FSSpecHandler`.

Credentials come from the standard environment (``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``,
``AWS_SESSION_TOKEN``, ``AWS_DEFAULT_REGION``/``AWS_REGION``, ``AWS_ENDPOINT_URL[_S3]`` for an
S3-compatible server; ``GOOGLE_APPLICATION_CREDENTIALS`` …) or from ``storage_options`` (the CLI's
``--storage-options``: JSON or ``key=value,key=value``), passed to the file-system constructor.
For S3, ``endpoint_url`` is accepted as an alias of pyarrow's ``endpoint_override``. A command's
``--storage-options`` become the process default through :func:`set_default_options`, which
stores them in the environment variable ``MONOJSG_STORAGE_OPTIONS`` (JSON) so that worker
processes (multiprocessing pools, a local Ray instance; a remote Ray cluster gets it through the
job's ``runtime_env``) use the same ones without any plumbing; an explicit ``storage_options``
argument always wins.

Atomicity. Local writes go to a temporary name unique to the write (``<name>.<tag><uuid>.tmp``),
are fsynced, renamed onto the final name, and the directory is fsynced, so a power cut never leaves
a partial file under the final name and two writers never share a temporary file. Object
stores have no rename but a PUT is atomic: :func:`write_bytes` writes the final key directly and a
reader never sees a partial object. Callers that stream (the shard writer) use
:func:`open_output` on the final key for remote URIs and on a temporary name locally
(:func:`is_local`), and commit a set of files by writing its manifest last.

Conditional writes (the preprocessing lease, ``docs/engine.md``): :func:`put_if_absent` and
:func:`put_if_match` create a file only if it does not exist / replace it only if it is still the
version read. Locally ``O_CREAT|O_EXCL`` (atomic) and a version check before an atomic rename; on
S3 a conditional PUT (``If-None-Match: *`` / ``If-Match: <ETag>``, through boto3 when installed:
``pip install 'monojsg[s3]'``), atomic on the server; elsewhere (GCS, fsspec schemes, S3 without
boto3) a best effort: check, write, read back (:func:`conditional_writes`).

File systems are cached per process (keyed by scheme, bucket-free options), so workers that
receive a URI string build one client each and reuse it.
"""

from __future__ import annotations

import errno as _errno
import io
import json
import os
import threading
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pyarrow as pa
import pyarrow.fs as pafs

__all__ = [
    "CountingFile",
    "FileStat",
    "StorageError",
    "OPTIONS_ENV",
    "default_options",
    "delete",
    "exists",
    "fsync_dir",
    "is_local",
    "join",
    "list_files",
    "local_path",
    "makedirs",
    "open_input",
    "open_output",
    "parse_storage_options",
    "read_bytes",
    "read_text",
    "resolve",
    "set_default_options",
    "stat",
    "write_bytes",
    "write_text",
    "conditional_writes",
    "put_if_absent",
    "put_if_match",
    "read_versioned",
    "temp_name",
]

#: Schemes pyarrow serves natively (no fsspec needed).
_S3_SCHEMES = ("s3",)
_GCS_SCHEMES = ("gs", "gcs")
#: ``storage_options`` aliases (fsspec / boto spelling → pyarrow's).
_S3_ALIASES = {"endpoint_url": "endpoint_override", "key": "access_key", "secret": "secret_key", "token": "session_token"}


class StorageError(OSError):
    """A path or URI cannot be read or written; the message names it."""


@dataclass(frozen=True)
class FileStat:
    """Size and modification time of one file (``mtime_ns`` 0 where a store reports none)."""

    size: int
    mtime_ns: int


def _scheme(uri: str | os.PathLike[str]) -> str:
    s = os.fspath(uri)
    if "://" not in s:
        return ""
    return urlsplit(s).scheme.lower()


def is_local(uri: str | os.PathLike[str]) -> bool:
    """True for a plain path or a ``file://`` URI."""
    return _scheme(uri) in ("", "file")


def local_path(uri: str | os.PathLike[str]) -> Path:
    """The local :class:`~pathlib.Path` of a plain path or ``file://`` URI (``StorageError`` otherwise)."""
    s = os.fspath(uri)
    scheme = _scheme(s)
    if scheme == "":
        return Path(s)
    if scheme == "file":
        return Path(urlsplit(s).path)
    raise StorageError(f"{s}: not a local path")


def join(base: str | os.PathLike[str], *parts: str) -> str:
    """Join path components onto a local path or a URI with ``/`` (no normalisation of the base)."""
    s = os.fspath(base)
    if is_local(s) and _scheme(s) == "":
        return os.fspath(Path(s).joinpath(*parts))
    out = s.rstrip("/")
    for p in parts:
        p = os.fspath(p).strip("/")
        if p:
            out = f"{out}/{p}"
    return out


def parse_storage_options(text: str | dict[str, Any] | None) -> dict[str, Any]:
    """``--storage-options`` → dict: a JSON object, or ``key=value[,key=value…]`` (values are strings)."""
    if text is None or text == "":
        return {}
    if isinstance(text, dict):
        return dict(text)
    t = text.strip()
    if t.startswith("{"):
        try:
            value = json.loads(t)
        except json.JSONDecodeError as exc:
            raise ValueError(f"--storage-options is not valid JSON ({exc})") from None
        if not isinstance(value, dict):
            raise ValueError("--storage-options must be a JSON object")
        return value
    out: dict[str, Any] = {}
    for item in t.split(","):
        if not item.strip():
            continue
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--storage-options: expected key=value, got {item!r}")
        out[key.strip()] = value.strip()
    return out


#: Environment variable holding the process-wide default storage options (JSON object).
OPTIONS_ENV = "MONOJSG_STORAGE_OPTIONS"


def set_default_options(options: str | dict[str, Any] | None) -> dict[str, Any]:
    """Make ``options`` (``--storage-options`` text or a dict) the default of this process and its children."""
    opts = parse_storage_options(options)
    if opts:
        os.environ[OPTIONS_ENV] = json.dumps(opts, sort_keys=True)
    else:
        os.environ.pop(OPTIONS_ENV, None)
    return opts


def default_options() -> dict[str, Any]:
    """The process-wide default storage options (``{}`` when none were set)."""
    text = os.environ.get(OPTIONS_ENV)
    if not text:
        return {}
    try:
        return parse_storage_options(text)
    except ValueError as exc:
        raise StorageError(f"${OPTIONS_ENV}: {exc}") from None


_cache: dict[tuple[str, str], pafs.FileSystem] = {}
_cache_lock = threading.Lock()
_clients: dict[str, Any] = {}  # boto3 S3 clients of the conditional writes, per options


def _env_endpoint() -> str | None:
    return os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL") or None


def _s3(options: dict[str, Any]) -> pafs.FileSystem:
    opts = {_S3_ALIASES.get(k, k): v for k, v in options.items()}
    endpoint = opts.pop("endpoint_override", None) or _env_endpoint()
    if endpoint:
        parts = urlsplit(endpoint if "://" in endpoint else f"https://{endpoint}")
        opts["endpoint_override"] = parts.netloc
        opts.setdefault("scheme", parts.scheme or "https")
    region = opts.pop("region", None) or os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION")
    if region:
        opts["region"] = region
    for k in ("connect_timeout", "request_timeout"):
        if k in opts:
            opts[k] = float(opts[k])
    if "allow_bucket_creation" in opts:
        opts["allow_bucket_creation"] = str(opts["allow_bucket_creation"]).lower() in ("1", "true", "yes")
    return pafs.S3FileSystem(**opts)


def _filesystem(scheme: str, options: dict[str, Any]) -> pafs.FileSystem:
    key = (scheme, json.dumps(options, sort_keys=True, default=str) + "|" + str(_env_endpoint()))
    with _cache_lock:
        fs = _cache.get(key)
        if fs is not None:
            return fs
        if scheme in ("", "file"):
            fs = pafs.LocalFileSystem()
        elif scheme in _S3_SCHEMES:
            fs = _s3(options)
        elif scheme in _GCS_SCHEMES:
            fs = pafs.GcsFileSystem(**options)
        else:
            try:
                import fsspec
            except ImportError:  # pragma: no cover - fsspec is a dependency
                raise StorageError(f"{scheme}://: unknown scheme and fsspec is not installed") from None
            try:
                impl = fsspec.filesystem(scheme, **options)
            except (ImportError, ValueError) as exc:
                raise StorageError(f"{scheme}://: no file system for this scheme ({exc})") from None
            fs = pafs.PyFileSystem(pafs.FSSpecHandler(impl))
        _cache[key] = fs
        return fs


def resolve(uri: str | os.PathLike[str], storage_options: dict[str, Any] | None = None) -> tuple[pafs.FileSystem, str]:
    """``(filesystem, path)`` for a local path or a URI; ``path`` is what that file system expects."""
    s = os.fspath(uri)
    scheme = _scheme(s)
    opts = default_options() if storage_options is None else dict(storage_options)
    fs = _filesystem(scheme, {} if scheme in ("", "file") else opts)
    if scheme in ("", "file"):
        return fs, os.fspath(local_path(s).absolute())
    parts = urlsplit(s)
    if scheme in _S3_SCHEMES + _GCS_SCHEMES:
        return fs, f"{parts.netloc}{parts.path}".rstrip("/")
    return fs, s.split("://", 1)[1].rstrip("/") if parts.netloc or parts.path else s


def _wrap(uri: str | os.PathLike[str], exc: BaseException) -> StorageError:
    if isinstance(exc, FileNotFoundError):
        err: StorageError = StorageError(f"{os.fspath(uri)}: not found")
        err.errno = 2
        return err
    return StorageError(f"{os.fspath(uri)}: {exc}")


def stat(uri: str | os.PathLike[str], storage_options: dict[str, Any] | None = None) -> FileStat | None:
    """Size and mtime of a file, or None when there is none (a directory counts as none)."""
    fs, path = resolve(uri, storage_options)
    try:
        info = fs.get_file_info(path)
    except (OSError, pa.ArrowException) as exc:
        raise _wrap(uri, exc) from None
    if info.type != pafs.FileType.File:
        return None
    mtime = info.mtime_ns if info.mtime_ns is not None else 0
    return FileStat(size=int(info.size or 0), mtime_ns=int(mtime))


def exists(uri: str | os.PathLike[str], storage_options: dict[str, Any] | None = None) -> bool:
    """True when a file or a directory (a non-empty prefix, for object stores) is there."""
    fs, path = resolve(uri, storage_options)
    try:
        return fs.get_file_info(path).type != pafs.FileType.NotFound
    except (OSError, pa.ArrowException) as exc:
        raise _wrap(uri, exc) from None


def list_files(
    uri: str | os.PathLike[str], suffix: str | None = None, recursive: bool = False, storage_options: dict[str, Any] | None = None
) -> list[str]:
    """Sorted URIs (or local paths) of the files in a directory, optionally ending in ``suffix``."""
    fs, path = resolve(uri, storage_options)
    try:
        infos = fs.get_file_info(pafs.FileSelector(path, allow_not_found=True, recursive=recursive))
    except (OSError, pa.ArrowException) as exc:
        raise _wrap(uri, exc) from None
    base = os.fspath(uri).rstrip("/")
    out = []
    for info in infos:
        if info.type != pafs.FileType.File or (suffix and not info.path.endswith(suffix)):
            continue
        rel = info.path[len(path) :].lstrip("/")
        out.append(join(base, *rel.split("/")))
    return sorted(out)


def makedirs(uri: str | os.PathLike[str], storage_options: dict[str, Any] | None = None) -> None:
    """Create a directory (local) — a no-op on object stores, where prefixes need no creation."""
    if is_local(uri):
        local_path(uri).mkdir(parents=True, exist_ok=True)


def open_input(uri: str | os.PathLike[str], storage_options: dict[str, Any] | None = None) -> pa.NativeFile:
    """A random-access readable file (for :class:`pyarrow.parquet.ParquetFile`)."""
    fs, path = resolve(uri, storage_options)
    try:
        return fs.open_input_file(path)
    except (OSError, pa.ArrowException) as exc:
        raise _wrap(uri, exc) from None


def open_output(uri: str | os.PathLike[str], storage_options: dict[str, Any] | None = None) -> pa.NativeFile:
    """A writable stream at ``uri`` (parent directories are created locally). Not atomic by itself."""
    fs, path = resolve(uri, storage_options)
    if is_local(uri):
        local_path(uri).parent.mkdir(parents=True, exist_ok=True)
    try:
        return fs.open_output_stream(path)
    except (OSError, pa.ArrowException) as exc:
        raise _wrap(uri, exc) from None


class CountingFile(io.RawIOBase):
    """A read-only file over ``raw`` (a :func:`open_input` file) that adds the bytes read through it to
    ``stats.bytes`` (any object with an int ``bytes`` attribute), and closes ``raw``: what a reader asked of a
    store (the loader's read counters, the Waymo reader's bytes per converted frame)."""

    def __init__(self, raw: Any, stats: Any) -> None:
        super().__init__()
        self.raw, self.stats = raw, stats

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = 0) -> int:
        return self.raw.seek(offset, whence)

    def tell(self) -> int:
        return self.raw.tell()

    def read(self, n: int = -1) -> bytes:
        data = self.raw.read(n)
        self.stats.bytes += len(data)
        return data

    def readinto(self, b: Any) -> int:
        data = self.read(len(b))
        b[: len(data)] = data
        return len(data)

    def close(self) -> None:
        if not self.closed:
            self.raw.close()
        super().close()


def read_bytes(uri: str | os.PathLike[str], storage_options: dict[str, Any] | None = None) -> bytes:
    """The whole file; ``StorageError`` (errno 2 when missing) naming it otherwise."""
    if is_local(uri):
        try:
            return local_path(uri).read_bytes()
        except OSError as exc:
            raise _wrap(uri, exc) from None
    fs, path = resolve(uri, storage_options)
    try:
        with fs.open_input_stream(path) as f:
            return f.read()
    except (OSError, pa.ArrowException) as exc:
        raise _wrap(uri, exc) from None


def read_text(uri: str | os.PathLike[str], storage_options: dict[str, Any] | None = None) -> str:
    data = read_bytes(uri, storage_options)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise StorageError(f"{os.fspath(uri)}: not a UTF-8 text file") from None


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """fsync a local directory so a rename inside it is durable (no-op where unsupported)."""
    try:
        fd = os.open(os.fspath(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def temp_name(name: str, tag: str = "") -> str:
    """A temporary file name for ``name`` unique to this write: ``<name>.<tag><uuid>.tmp``."""
    return f"{name}.{tag}{uuid.uuid4().hex[:12]}.tmp"


def write_bytes(uri: str | os.PathLike[str], data: bytes, storage_options: dict[str, Any] | None = None,
                tmp_tag: str = "") -> None:
    """Write a whole file atomically: local unique temporary (:func:`temp_name`, ``tmp_tag`` in it) + fsync +
    rename + directory fsync; remote one PUT."""
    if is_local(uri):
        path = local_path(uri)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(temp_name(path.name, tmp_tag))
        try:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise _wrap(uri, exc) from None
        fsync_dir(path.parent)
        return
    with open_output(uri, storage_options) as f:
        f.write(data)


def write_text(uri: str | os.PathLike[str], text: str, storage_options: dict[str, Any] | None = None) -> None:
    write_bytes(uri, text.encode("utf-8"), storage_options)


def delete(uri: str | os.PathLike[str], storage_options: dict[str, Any] | None = None, missing_ok: bool = True) -> None:
    """Delete one file."""
    fs, path = resolve(uri, storage_options)
    try:
        fs.delete_file(path)
    except FileNotFoundError:
        if not missing_ok:
            raise _wrap(uri, FileNotFoundError()) from None
    except (OSError, pa.ArrowException) as exc:
        if missing_ok and stat(uri, storage_options) is None:
            return
        raise _wrap(uri, exc) from None


def iter_chunks(uri: str | os.PathLike[str], chunk: int = 1 << 22, storage_options: dict[str, Any] | None = None) -> Iterator[bytes]:
    """The file's bytes in chunks (for checksums without holding the file)."""
    fs, path = resolve(uri, storage_options)
    try:
        with fs.open_input_stream(path) as f:
            while True:
                b = f.read(chunk)
                if not b:
                    return
                yield b
    except (OSError, pa.ArrowException) as exc:
        raise _wrap(uri, exc) from None


# --- conditional writes ---------------------------------------------------------------------------


def _boto3_client(uri: str, storage_options: dict[str, Any] | None):
    """A boto3 S3 client configured like :func:`_s3` (endpoint, credentials, region), or None without boto3."""
    try:
        import boto3
    except ImportError:
        return None
    opts = {_S3_ALIASES.get(k, k): v for k, v in (default_options() if storage_options is None else storage_options).items()}
    endpoint = opts.get("endpoint_override") or _env_endpoint()
    if endpoint and "://" not in endpoint:
        endpoint = f"{opts.get('scheme', 'https')}://{endpoint}"
    key = json.dumps(opts, sort_keys=True, default=str) + "|" + str(endpoint)
    with _cache_lock:
        client = _clients.get(key)
        if client is None:
            kw: dict[str, Any] = {"endpoint_url": endpoint or None,
                                  "region_name": opts.get("region") or os.environ.get("AWS_REGION")
                                  or os.environ.get("AWS_DEFAULT_REGION") or None}
            for ours, theirs in (("access_key", "aws_access_key_id"), ("secret_key", "aws_secret_access_key"),
                                 ("session_token", "aws_session_token")):
                if opts.get(ours):
                    kw[theirs] = opts[ours]
            client = boto3.session.Session().client("s3", **kw)
            _clients[key] = client
    return client


def conditional_writes(uri: str | os.PathLike[str]) -> str:
    """How :func:`put_if_absent` / :func:`put_if_match` work at ``uri``: ``"atomic"`` or ``"best effort"``."""
    scheme = _scheme(uri)
    if scheme in ("", "file"):
        return "atomic"
    if scheme in _S3_SCHEMES:
        try:
            import boto3  # noqa: F401
        except ImportError:
            return "best effort"
        return "atomic"
    return "best effort"


def _bucket_key(uri: str) -> tuple[str, str]:
    parts = urlsplit(os.fspath(uri))
    return parts.netloc, parts.path.lstrip("/")


def _local_version(path: Path) -> str | None:
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return f"{st.st_ino}:{st.st_mtime_ns}:{st.st_size}"


def read_versioned(uri: str | os.PathLike[str], storage_options: dict[str, Any] | None = None) -> tuple[bytes, str] | None:
    """``(bytes, version)`` of a file, or None when there is none; ``version`` is what :func:`put_if_match` takes
    (an ETag on S3, inode + mtime + size locally, the bytes' hash elsewhere)."""
    s = os.fspath(uri)
    if is_local(s):
        path = local_path(s)
        try:
            version = _local_version(path)
            data = path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise _wrap(s, exc) from None
        return (data, version) if version is not None else None
    if _scheme(s) in _S3_SCHEMES:
        client = _boto3_client(s, storage_options)
        if client is not None:
            from botocore.exceptions import ClientError

            bucket, key = _bucket_key(s)
            try:
                r = client.get_object(Bucket=bucket, Key=key)
                return r["Body"].read(), r["ETag"]
            except ClientError as exc:
                if exc.response.get("Error", {}).get("Code") in ("NoSuchKey", "404"):
                    return None
                raise _wrap(s, exc) from None
    import hashlib

    try:
        data = read_bytes(s, storage_options)
    except StorageError as exc:
        if exc.errno == 2:
            return None
        raise
    return data, hashlib.sha256(data).hexdigest()


def _s3_put(uri: str, data: bytes, storage_options: dict[str, Any] | None, **cond: str) -> str | None:
    from botocore.exceptions import ClientError

    client = _boto3_client(uri, storage_options)
    bucket, key = _bucket_key(uri)
    try:
        return client.put_object(Bucket=bucket, Key=key, Body=data, **cond)["ETag"]
    except ClientError as exc:
        code = exc.response.get("Error", {}).get("Code")
        status = exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode")
        if code in ("PreconditionFailed", "ConditionalRequestConflict") or status in (409, 412):
            return None
        raise _wrap(uri, exc) from None


def put_if_absent(uri: str | os.PathLike[str], data: bytes, storage_options: dict[str, Any] | None = None) -> str | None:
    """Create ``uri`` with ``data`` only if it does not exist; its version, or None when it exists already.

    Atomic locally (the complete bytes under a unique temporary name, then ``link``, which fails
    like ``O_CREAT|O_EXCL`` when the name exists) and on S3 with boto3 (``If-None-Match: *``); elsewhere a best
    effort (see :func:`conditional_writes`).
    """
    s = os.fspath(uri)
    if is_local(s):
        path = local_path(s)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(temp_name(path.name, "new-"))
        try:  # the complete bytes under a unique name, then one atomic link (O_EXCL semantics)
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            try:
                os.write(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
            os.link(tmp, path)
        except FileExistsError:
            return None
        except OSError as exc:
            raise _wrap(s, exc) from None
        finally:
            tmp.unlink(missing_ok=True)
        fsync_dir(path.parent)
        return _local_version(path)
    if _scheme(s) in _S3_SCHEMES and _boto3_client(s, storage_options) is not None:
        return _s3_put(s, data, storage_options, IfNoneMatch="*")
    if stat(s, storage_options) is not None:
        return None
    write_bytes(s, data, storage_options)
    got = read_versioned(s, storage_options)
    return got[1] if got is not None and got[0] == data else None


def put_if_match(uri: str | os.PathLike[str], data: bytes, version: str,
                 storage_options: dict[str, Any] | None = None) -> str | None:
    """Replace ``uri`` with ``data`` only if it is still at ``version`` (from :func:`read_versioned` or a put);
    its new version, or None when it changed (or vanished) meanwhile.

    On S3 with boto3 atomic (``If-Match``). Locally the version is checked, then the new bytes are
    renamed over the file: atomic for readers, with a window of microseconds between check and
    rename (``docs/engine.md``); elsewhere check, write, read back.
    """
    s = os.fspath(uri)
    if is_local(s):
        path = local_path(s)
        tmp = path.with_name(temp_name(path.name, "cas-"))
        try:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            if _local_version(path) != version:
                tmp.unlink(missing_ok=True)
                return None
            os.replace(tmp, path)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            if exc.errno == _errno.ENOENT:
                return None
            raise _wrap(s, exc) from None
        fsync_dir(path.parent)
        return _local_version(path)
    if _scheme(s) in _S3_SCHEMES and _boto3_client(s, storage_options) is not None:
        return _s3_put(s, data, storage_options, IfMatch=version)
    got = read_versioned(s, storage_options)
    if got is None or got[1] != version:
        return None
    write_bytes(s, data, storage_options)
    got = read_versioned(s, storage_options)
    return got[1] if got is not None and got[0] == data else None
