"""The manifest commit protocol: ``manifest.json`` is the only commit point of a shard set.

Object stores have no rename, so a shard is written under its final name and becomes part of
the output only when a manifest that lists it (with its checksum and fingerprint) is written:

1. :meth:`ManifestCommitter.begin` writes a manifest listing only the shards being reused, then
   deletes every other file of this job in the folder (shards the manifest no longer lists, those
   about to be redone, ``.tmp`` leftovers of a killed run). From then on a listed shard's file is
   never written again by this run, so a reader (or a later resume) can trust what is listed.
2. :meth:`ManifestCommitter.add` records each finished shard and rewrites the manifest — at most
   as often as keeps the rewrites to a small share of the wall time (a rewrite that took ``t``
   seconds is not repeated within ``COMMIT_SPACING × t``); :meth:`flush` forces it.
3. :meth:`ManifestCommitter.finish` writes the final manifest with the summary.

A killed job therefore leaves a manifest that lists only complete shards; at worst a shard that
finished just before the kill is unlisted and is redone by ``--resume``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

from monojsg import storage
from monojsg.schema import MANIFEST_NAME, Manifest, ShardEntry, ShardError

#: A manifest rewrite that took t seconds is not repeated within COMMIT_SPACING × t (≤ ~5 % of wall time).
COMMIT_SPACING = 20.0


def read_manifest(out_dir: str) -> Manifest | None:
    """The manifest in ``out_dir``, or None when there is none or it is unreadable / of another version."""
    if not storage.exists(storage.join(out_dir, MANIFEST_NAME)):
        return None
    try:
        return Manifest.read(out_dir)
    except (ShardError, TypeError, KeyError, OSError):
        return None


class ManifestCommitter:
    """Keeps the shard set of one job and commits it to ``out_dir/manifest.json`` (see the module docstring).

    Args:
        out_dir: output folder or URI.
        order: planned shard files in output order (the manifest lists shards in this order).
        prefix: file-name prefix of this job's shards (``kitti-train-``): files with it that the
            manifest does not list are deleted by :meth:`begin`.
    """

    def __init__(self, out_dir: str, dataset: str, split: str, config: dict[str, Any], code_version: str,
                 order: Sequence[str], prefix: str) -> None:
        self.out_dir = out_dir
        self.manifest = Manifest(dataset=dataset, split=split, config=dict(config), code_version=code_version)
        self.order = list(order)
        self.prefix = prefix
        self.entries: dict[str, ShardEntry] = {}
        self.skipped: dict[str, list[dict[str, Any]]] = {}
        self.commit_s = 0.0
        self.commits = 0
        self._last_cost = 0.0
        self._last_at = 0.0
        self._dirty = False

    def add(self, file: str, entry: ShardEntry | None, skipped: list[dict[str, Any]], commit: bool = True) -> None:
        if entry is not None:
            self.entries[file] = entry
        else:
            self.entries.pop(file, None)
        self.skipped[file] = list(skipped)
        self._dirty = True
        if commit:
            self.flush(force=False)

    def _write(self) -> None:
        t0 = time.perf_counter()
        self.manifest.shards = [self.entries[f] for f in self.order if f in self.entries]
        self.manifest.skipped = [s for f in self.order for s in self.skipped.get(f, [])]
        self.manifest.write(self.out_dir)
        t1 = time.perf_counter()
        self._last_cost, self._last_at = t1 - t0, t1
        self.commit_s += t1 - t0
        self.commits += 1
        self._dirty = False

    def flush(self, force: bool = True) -> None:
        """Rewrite the manifest if anything changed (``force=False``: unless the last rewrite was too recent)."""
        if not self._dirty:
            return
        if force or time.perf_counter() - self._last_at >= COMMIT_SPACING * self._last_cost:
            self._write()

    def begin(self, old: Manifest | None) -> list[str]:
        """Commit the reused shards only, then delete this job's other files; returns the deleted names."""
        self._dirty = True
        self._write()
        keep = set(self.entries) | {MANIFEST_NAME}
        listed = {s.file for s in old.shards} if old is not None else set()
        planned = set(self.order)
        deleted = []
        for uri in storage.list_files(self.out_dir):
            name = uri.rstrip("/").rsplit("/", 1)[-1]
            if "/" in name or "\\" in name:
                continue
            base = name[: -len(".tmp")] if name.endswith(".tmp") else name
            ours = base in listed or base in planned or (base.startswith(self.prefix) and base.endswith(".parquet"))
            if ours and name not in keep:
                storage.delete(uri)
                deleted.append(name)
        return deleted

    def finish(self, summary: dict[str, Any] | None = None) -> Manifest:
        if summary is not None:
            self.manifest.summary = summary
        self._dirty = True
        self._write()
        return self.manifest
