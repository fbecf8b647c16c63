"""Fingerprints: when may a shard of an earlier run be reused?

A shard's fingerprint is a dict of digests, stored in its manifest entry (and in its own footer)::

    {"config": sha256(job config), "code": sha256(source of CODE_MODULES),
     "libraries": {"numpy": "2.4.6", "pyarrow": "26.0.1", "opencv-python-headless": "5.1.0.95"},
     "schema_version": 1,
     "inputs": sha256(path relative to the input root, size and mtime of every input file),
     "inputs_content": sha256(relative path and bytes of every input file)   # --fingerprint content only}

A shard is reused only when its fingerprint is equal (and its file is still the one the manifest
lists): changing ``--box-margin`` changes ``config``; editing a module of :data:`CODE_MODULES`
changes ``code``; a new numpy, pyarrow or OpenCV changes ``libraries`` (every shard is redone);
touching one input file changes that shard's ``inputs`` only.

**Location-free.** Inputs are named by their path relative to the job's input root (KITTI:
``--root-path``; Waymo: ``<split>/<component>/<segment>.parquet``, i.e. the segment and the
component), so a tree copied or synced elsewhere keeps its fingerprints as long as sizes and
mtimes are kept (``cp -a``, ``rsync -a``). Sizes and mtimes come from
:func:`monojsg.storage.stat` (an object store's mtime is the object's last modification, which a
copy changes; pyarrow does not expose ETags). For trees whose mtimes are not preserved,
``--fingerprint content`` hashes the bytes instead (``inputs_content``), which is what is compared
when both runs have it.

**Code.** :data:`CODE_MODULES` lists the modules whose source shapes the shards' bytes; the engine's
machinery, which decides only where and when they are written, is :data:`MACHINERY_MODULES`.
``tests/test_fingerprint.py`` walks the imports of the converters and fails when a module they
import is in neither list.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import json
import sys
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from monojsg import storage
from monojsg.schema import SCHEMA_VERSION

#: Modules whose source shapes the shards' bytes: a change to any of them rebuilds every shard.
CODE_MODULES = (
    "monojsg.geometry._backend",
    "monojsg.geometry.boxes",
    "monojsg.geometry.calibration",
    "monojsg.geometry.errors",
    "monojsg.geometry.flip",
    "monojsg.geometry.kitti",
    "monojsg.geometry.transforms",
    "monojsg.geometry.waymo",
    "monojsg.preprocessing.engine.tasks",
    "monojsg.preprocessing.kitti.pipeline",
    "monojsg.preprocessing.noc",
    "monojsg.preprocessing.waymo.frame",
    "monojsg.preprocessing.waymo.job",
    "monojsg.preprocessing.waymo.protobuf",
    "monojsg.preprocessing.waymo.range_image",
    "monojsg.preprocessing.waymo.tfrecord",
    "monojsg.preprocessing.waymo.v1",
    "monojsg.preprocessing.waymo.v2",
    "monojsg.schema.codec",
    "monojsg.schema.columns",
    "monojsg.schema.writer",
)
#: Modules the converters import that do not shape the bytes: where and when shards are written,
#: the manifest, I/O, the version string.
MACHINERY_MODULES = (
    "monojsg",
    "monojsg.preprocessing.engine.commit",
    "monojsg.preprocessing.engine.executors",
    "monojsg.preprocessing.engine.faults",
    "monojsg.preprocessing.engine.fingerprint",
    "monojsg.preprocessing.engine.job",
    "monojsg.preprocessing.engine.lease",
    "monojsg.schema.manifest",
    "monojsg.storage",
)
#: Distributions whose version shapes the output (numpy's arithmetic, pyarrow's Parquet encoder,
#: OpenCV's codecs).
LIBRARIES = ("numpy", "pyarrow", "opencv-python-headless")
#: Parallel ``stat`` / read requests for remote inputs (one HEAD or GET each on an object store).
REMOTE_STAT_THREADS = 32
FINGERPRINT_MODES = ("stat", "content")


def _package_dir(package: str) -> Path:
    mod = sys.modules.get(package)
    if mod is not None and getattr(mod, "__path__", None):
        return Path(next(iter(mod.__path__)))
    parent, _, leaf = package.rpartition(".")
    if not parent:
        spec = importlib.util.find_spec(package)
        if spec is None or not spec.submodule_search_locations:
            raise ImportError(f"{package}: not a package")
        return Path(next(iter(spec.submodule_search_locations)))
    return _package_dir(parent) / leaf


def module_files(modules: Sequence[str] = CODE_MODULES) -> list[tuple[str, Path]]:
    """``(module, source file)`` of each module, found without importing it (a KITTI job does not load
    the Waymo converter to fingerprint it)."""
    out = []
    for name in modules:
        mod = sys.modules.get(name)
        path = Path(mod.__file__) if mod is not None and getattr(mod, "__file__", None) else None
        if path is None:
            parent, _, leaf = name.rpartition(".")
            try:
                base = _package_dir(parent)
            except ImportError:
                base = None
            path = next((p for p in ((base / f"{leaf}.py"), (base / leaf / "__init__.py")) if p.is_file()),
                        None) if base is not None else None
        if path is None or path.suffix != ".py":
            raise ImportError(f"{name}: no Python source found")
        out.append((name, path))
    return out


def code_digest(files: Sequence[tuple[str, Path]] | None = None) -> str:
    """sha256 over the name and bytes of each module of :data:`CODE_MODULES` (default: :func:`module_files`)."""
    h = hashlib.sha256()
    for name, path in (module_files() if files is None else files):
        h.update(f"{name}\0".encode())
        h.update(Path(path).read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def library_versions() -> dict[str, str]:
    """Installed versions of :data:`LIBRARIES` (``"absent"`` for one that is not installed)."""
    out = {}
    for dist in LIBRARIES:
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = "absent"
    return out


def config_digest(config: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


def relative_name(uri: str, root: str | None) -> str:
    """``uri`` relative to ``root`` (with ``/``), or ``uri`` itself when it is not under it."""
    if not root:
        return uri
    base = storage.join(root, "x")[:-1]  # root with its separator, in the form join gives
    return uri[len(base):].replace("\\", "/") if uri.startswith(base) else uri


def _pool_map(fn, uris: list[str]) -> list:
    if any(not storage.is_local(u) for u in uris):
        with ThreadPoolExecutor(REMOTE_STAT_THREADS) as pool:
            return list(pool.map(fn, uris))
    return [fn(u) for u in uris]


def stat_inputs(uris: Sequence[str]) -> dict[str, tuple[int, int] | None]:
    """``uri -> (size, mtime_ns)`` (None for a missing file) through :func:`monojsg.storage.stat`."""
    uniq = list(dict.fromkeys(uris))

    def one(u: str):
        st = storage.stat(u)
        return None if st is None else (st.size, st.mtime_ns)

    return dict(zip(uniq, _pool_map(one, uniq)))


def hash_inputs(uris: Sequence[str]) -> dict[str, str | None]:
    """``uri -> sha256 of its bytes`` (None for a missing file): ``--fingerprint content``."""
    uniq = list(dict.fromkeys(uris))

    def one(u: str):
        h = hashlib.sha256()
        try:
            for b in storage.iter_chunks(u):
                h.update(b)
        except storage.StorageError as exc:
            if exc.errno == 2:
                return None
            raise
        return h.hexdigest()

    return dict(zip(uniq, _pool_map(one, uniq)))


def inputs_digest(uris: Sequence[str], values: dict[str, Any], root: str | None = None) -> str:
    """sha256 over each input's path relative to ``root`` and its value (``(size, mtime)`` or a content hash)."""
    h = hashlib.sha256()
    for u in uris:
        v = values.get(u)
        text = "-" if v is None else (f"{v[0]}:{v[1]}" if isinstance(v, tuple) else str(v))
        h.update(f"{relative_name(u, root)}\0{text}\n".encode())
    return h.hexdigest()


def fingerprint(config_hash: str, code_hash: str, inputs_hash: str, content_hash: str | None = None,
                libraries: dict[str, str] | None = None) -> dict[str, Any]:
    out = {"config": config_hash, "code": code_hash, "libraries": dict(libraries or library_versions()),
           "schema_version": SCHEMA_VERSION, "inputs": inputs_hash}
    if content_hash is not None:
        out["inputs_content"] = content_hash
    return out


def config_changes(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """``key: old -> new`` for every config value that differs."""
    keys = sorted(set(old) | set(new))
    return [f"{k}: {old.get(k, '<unset>')!r} -> {new.get(k, '<unset>')!r}" for k in keys if old.get(k) != new.get(k)]


def why_different(old: dict[str, Any] | None, new: dict[str, Any]) -> str | None:
    """Why an old fingerprint does not match ``new`` (None when it matches)."""
    if not old:
        return "no fingerprint in the previous manifest"
    if old.get("schema_version") != new["schema_version"]:
        return f"schema version changed ({old.get('schema_version')} -> {new['schema_version']})"
    if old.get("config") != new["config"]:
        return "config changed"
    if old.get("code") != new["code"]:
        return "code changed (the source of the modules that shape the shards)"
    if old.get("libraries") != new["libraries"]:
        was, now = old.get("libraries") or {}, new["libraries"]
        diff = [f"{k} {was.get(k, '<unknown>')} -> {now.get(k)}" for k in sorted(now) if was.get(k) != now.get(k)]
        return f"library versions changed ({', '.join(diff) or 'recorded by an older monojsg'})"
    if "inputs_content" in old and "inputs_content" in new:
        if old["inputs_content"] != new["inputs_content"]:
            return "input files changed (content)"
        return None
    if old.get("inputs") != new["inputs"]:
        return "input files changed (size or mtime)"
    return None
