"""Fingerprints: when may a shard of an earlier run be reused?

A shard's fingerprint is a dict of four digests, stored in its manifest entry::

    {"config": sha256(job config), "code": sha256(source of the modules that shape the output),
     "schema_version": 1, "inputs": sha256(size and mtime of every input file of the shard)}

A shard is reused only when its whole fingerprint is equal (and its file is still the one the
manifest lists): changing ``--box-margin`` changes ``config`` (every shard is redone); editing a
file of :data:`CODE_PACKAGES` changes ``code`` (every shard is redone); touching one input file
changes that shard's ``inputs`` only. Sizes and mtimes come from :func:`monojsg.storage.stat`, so
the same code serves local trees and object stores (where ``mtime`` is the object's last
modification).
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from monojsg import storage
from monojsg.schema import SCHEMA_VERSION

#: Packages whose source shapes the shards: a change to any of their ``.py`` files rebuilds every shard.
CODE_PACKAGES = ("monojsg.preprocessing", "monojsg.geometry", "monojsg.schema")
#: Parallel ``stat`` requests for remote inputs (one HEAD each on an object store).
REMOTE_STAT_THREADS = 32


def package_dirs(packages: Sequence[str] = CODE_PACKAGES) -> list[Path]:
    """The source folders of ``packages`` (as imported)."""
    out = []
    for name in packages:
        spec = importlib.util.find_spec(name)
        if spec is None or not spec.submodule_search_locations:
            raise ImportError(f"{name}: not a package")
        out.extend(Path(p) for p in spec.submodule_search_locations)
    return out


def code_digest(dirs: Sequence[str | Path] | None = None) -> str:
    """sha256 over the relative path and bytes of every ``.py`` file under ``dirs`` (default: :func:`package_dirs`)."""
    h = hashlib.sha256()
    for d in (package_dirs() if dirs is None else [Path(x) for x in dirs]):
        for p in sorted(d.rglob("*.py")):
            if "__pycache__" in p.parts:
                continue
            h.update(f"{d.name}/{p.relative_to(d).as_posix()}\0".encode())
            h.update(p.read_bytes())
            h.update(b"\0")
    return h.hexdigest()


def config_digest(config: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


def stat_inputs(uris: Sequence[str]) -> dict[str, tuple[int, int] | None]:
    """``uri -> (size, mtime_ns)`` (None for a missing file) through :func:`monojsg.storage.stat`."""
    uniq = list(dict.fromkeys(uris))

    def one(u: str):
        st = storage.stat(u)
        return None if st is None else (st.size, st.mtime_ns)

    if any(not storage.is_local(u) for u in uniq):
        with ThreadPoolExecutor(REMOTE_STAT_THREADS) as pool:
            return dict(zip(uniq, pool.map(one, uniq)))
    return {u: one(u) for u in uniq}


def inputs_digest(uris: Sequence[str], stats: dict[str, tuple[int, int] | None]) -> str:
    h = hashlib.sha256()
    for u in uris:
        st = stats.get(u)
        h.update(f"{u}\0{'-' if st is None else f'{st[0]}:{st[1]}'}\n".encode())
    return h.hexdigest()


def fingerprint(config_hash: str, code_hash: str, inputs_hash: str) -> dict[str, Any]:
    return {"config": config_hash, "code": code_hash, "schema_version": SCHEMA_VERSION, "inputs": inputs_hash}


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
        return "code changed (preprocessing, geometry or schema source)"
    if old.get("inputs") != new["inputs"]:
        return "input files changed (size or mtime)"
    return None
