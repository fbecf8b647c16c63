"""The commit protocol of one (dataset, split): replace, never delete first (``docs/engine.md``).

Files of one (dataset, split) in an output folder, for a job with id ``J``::

    manifest-kitti-train.json            the committed shard set: the only thing readers read
    manifest-kitti-train.lease           who is writing it now (:mod:`.lease`)
    manifest-kitti-train.journal         the shards this job has finished so far (not read by readers)
    kitti-train-00003-<J>.parquet        a shard written by job J (never written by any other job)
    kitti-train-00003-<J>.parquet.<uuid>.tmp   a shard being written (local folders only)

A shard goes *planned → writing* (its temporary, or an upload in progress) *→ written* (its final
name, unlisted) *→ journaled* (listed in the journal) *→ committed* (listed in the manifest) *→
superseded* (a later commit lists its successor) *→ deleted*. A job goes *lease taken → previous
read → temporaries removed → journal started → running (shards journaled) → lease checked →
manifest committed → journal removed → superseded removed → lease released*; each arrow is a
:func:`~.faults.checkpoint`.

Until its commit a job changes nothing a reader sees: the manifest is rewritten once, at the end,
atomically (an atomic rename locally, one PUT on an object store), and only then are the files it
superseded deleted. A failed or killed job leaves the previous manifest and every file it lists as
they were, plus its own journal, whose shards ``--resume`` reuses. What the job deletes is limited
to files of its own planned shards (their keys): superseded ones after the commit, and at the start
temporaries of dead jobs (the lease guarantees nobody else writes them).

Previous state: a missing manifest is a first run; an unreadable one (permission, I/O error, a
503) is an error that names it and changes nothing; a corrupt one (not JSON) is refused with the way
to recover: ``--rebuild-manifest`` rebuilds it from the shards' own footers (each shard records its
key, fingerprint and skipped frames, and the checksum of its data, :data:`~monojsg.schema.SHARD_INFO_KEY`).
"""

from __future__ import annotations

import hashlib
import json
import re
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from monojsg import storage
from monojsg.schema import (
    MANIFEST_NAME,
    Manifest,
    ManifestCorrupt,
    ShardEntry,
    ShardError,
    manifest_name,
    read_shard_info,
)

from .faults import checkpoint
from .tasks import JobError

#: A journal rewrite that took t seconds is not repeated within COMMIT_SPACING × t (≤ ~5 % of wall time).
COMMIT_SPACING = 20.0
JOURNAL_FORMAT = "monojsg-journal"
#: ``<stem>-<12 hex job id>.parquet`` and its temporaries ``….parquet.<hex>.tmp``.
WRITTEN = re.compile(r"^(?P<stem>.+)-(?P<job>[0-9a-f]{12})\.parquet(?P<tmp>\.[0-9a-z\-]+\.tmp)?$")
LEGACY_TMP = re.compile(r"^(?P<stem>.+)\.parquet(?P<tmp>(\.[0-9a-z\-]+)?\.tmp)$")


class PreviousStateError(JobError):
    """The previous manifest or journal exists but cannot be used; nothing was changed."""


def _name(uri: str) -> str:
    return uri.replace("\\", "/").rsplit("/", 1)[-1]


@dataclass
class Journal:
    """What a job has finished so far: entries and skipped records by task key."""

    job_id: str
    entries: dict[str, ShardEntry] = field(default_factory=dict)
    skipped: dict[str, list[dict[str, Any]]] = field(default_factory=dict)

    def to_json(self, dataset: str, split: str) -> str:
        return json.dumps({"format": JOURNAL_FORMAT, "job_id": self.job_id, "dataset": dataset, "split": split,
                           "entries": [asdict(e) for e in self.entries.values()], "skipped": self.skipped}, indent=1)

    @classmethod
    def parse(cls, text: str, uri: str) -> Journal:
        try:
            d = json.loads(text)
            if d.get("format") != JOURNAL_FORMAT:
                raise ValueError(f"format {d.get('format')!r}")
            entries = [ShardEntry(**e) for e in d.get("entries", [])]
            return cls(str(d.get("job_id")), {e.task_key: e for e in entries},
                       {k: list(v) for k, v in d.get("skipped", {}).items()})
        except (ValueError, TypeError, AttributeError) as exc:
            raise ManifestCorrupt(f"{uri}: journal is not valid ({exc})") from None


@dataclass
class Previous:
    """What earlier runs left: the committed manifest (None: none), a journal of a job that did not commit."""

    manifest: Manifest | None
    journal: Journal | None = None
    legacy_uri: str | None = None  # a single ``manifest.json`` of this (dataset, split), from before per-split manifests
    rebuilt: bool = False

    def entry(self, key: str) -> tuple[ShardEntry | None, list[dict[str, Any]], str] | None:
        """Candidates for ``key``: the journal's (newer) first, then the manifest's; ``(entry, skipped, where)``."""
        if self.journal is not None and (key in self.journal.entries or key in self.journal.skipped):
            return self.journal.entries.get(key), self.journal.skipped.get(key, []), "journal"
        if self.manifest is not None:
            e = next((s for s in self.manifest.shards if s.task_key == key), None)
            sk = [s for s in self.manifest.skipped if _skip_key(s) == key]
            if e is not None or sk:
                return e, sk, "manifest"
        return None


def _skip_key(record: dict[str, Any]) -> str:
    return str(record.get("shard"))


class Committer:
    """The commit protocol of one job (see the module docstring).

    Args:
        out_dir: output folder or URI.
        dataset, split, config, code_version: written to the manifest.
        job_id: this job's id (12 hex digits; in the names of the files it writes).
        order: the planned shards' keys in output order.
        partial: the plan is a subset (``--segments``): entries of other keys in the previous manifest are kept.
    """

    def __init__(self, out_dir: str, dataset: str, split: str, config: dict[str, Any], code_version: str,
                 job_id: str, order: Sequence[str], partial: bool = False) -> None:
        self.out_dir = out_dir
        self.dataset, self.split = dataset, split
        self.config, self.code_version = dict(config), code_version
        self.job_id = job_id
        self.order = list(order)
        self.partial = partial
        self.manifest_uri = storage.join(out_dir, manifest_name(dataset, split))
        stem = self.manifest_uri[: -len(".json")]
        self.lease_uri = f"{stem}.lease"
        self.journal_uri = f"{stem}.journal"
        self.journal = Journal(job_id)
        self.previous = Previous(None)
        self.manifest_version: str | None = None
        self.commit_s = 0.0
        self.commits = 0
        self._last_cost = 0.0
        self._last_at = 0.0
        self._dirty = False

    # -- previous state -------------------------------------------------------------------------
    def _read(self, uri: str) -> tuple[str, str] | None:
        try:
            got = storage.read_versioned(uri)
        except OSError as exc:
            raise PreviousStateError(f"{uri}: cannot be read ({exc}); nothing was changed — fix the access "
                                     "and run again") from None
        if got is None:
            return None
        try:
            return got[0].decode("utf-8"), got[1]
        except UnicodeDecodeError:
            return got[0].decode("utf-8", "replace"), got[1]

    def read_previous(self, rebuild: bool = False, keys: Iterable[str] = ()) -> Previous:
        """The previous manifest and journal (see the module docstring); ``rebuild``: a corrupt manifest is
        rebuilt from the footers of the files of ``keys``."""
        prev = Previous(None)
        got = self._read(self.manifest_uri)
        if got is not None:
            try:
                prev.manifest = Manifest.parse(got[0], self.manifest_uri)
                self.manifest_version = got[1]
            except ManifestCorrupt as exc:
                if not rebuild:
                    raise PreviousStateError(
                        f"{exc}; nothing was changed. Rerun with --rebuild-manifest to rebuild it from the shards' "
                        "own footers (each records its key, fingerprint and a checksum of its data)") from None
                self.manifest_version = got[1]
                prev.manifest, prev.rebuilt = self.rebuild_from_footers(keys), True
            except ShardError as exc:
                raise PreviousStateError(f"{exc}; nothing was changed") from None
        else:
            legacy = storage.join(self.out_dir, MANIFEST_NAME)
            lg = self._read(legacy)
            if lg is not None:
                try:
                    m = Manifest.parse(lg[0], legacy)
                except ShardError as exc:
                    raise PreviousStateError(f"{exc}; nothing was changed (move it away if it is not this "
                                             f"{self.dataset}/{self.split}'s)") from None
                if (m.dataset, m.split) == (self.dataset, self.split):
                    prev.manifest, prev.legacy_uri = m, legacy
        j = self._read(self.journal_uri)
        if j is not None:
            try:
                prev.journal = Journal.parse(j[0], self.journal_uri)
            except ManifestCorrupt:
                prev.journal = None  # its shards are unlisted anywhere: they are redone and removed at the commit
        self.previous = prev
        checkpoint("previous_read")
        return prev

    def rebuild_from_footers(self, keys: Iterable[str]) -> Manifest:
        """A manifest of the files of ``keys`` whose footer checksum holds (the newest per key by name order
        when several)."""
        import pyarrow.parquet as pq

        want = set(keys)
        m = Manifest(dataset=self.dataset, split=self.split, config=dict(self.config), code_version=self.code_version)
        found: dict[str, ShardEntry] = {}
        skipped: dict[str, list[dict[str, Any]]] = {}
        for uri in storage.list_files(self.out_dir):
            w = WRITTEN.match(_name(uri))
            if w is None or w.group("tmp") or f"{w.group('stem')}.parquet" not in want:
                continue
            data = storage.read_bytes(uri)
            try:
                with storage.open_input(uri) as f:
                    pf = pq.ParquetFile(f)
                    info = read_shard_info(pf, len(data))
                    fids = pf.read(columns=["frame_id"]).column(0).to_pylist() if info else []
                    rgs = pf.metadata.num_row_groups
            except (OSError, ValueError):
                continue
            if not info or hashlib.sha256(data[: info["data_bytes"]]).hexdigest() != info.get("data_sha256"):
                continue
            key = info["key"]
            found[key] = ShardEntry(file=_name(uri), frame_ids=fids, num_rows=len(fids),
                                    sha256=hashlib.sha256(data).hexdigest(), num_row_groups=rgs, num_bytes=len(data),
                                    fingerprint=dict(info.get("fingerprint") or {}), key=key)
            skipped[key] = list(info.get("skipped") or [])
        order = [k for k in self.order if k in found] + sorted(set(found) - set(self.order))
        m.shards = [found[k] for k in order]
        m.skipped = [s for k in order for s in skipped[k]]
        return m

    # -- the run --------------------------------------------------------------------------------
    def our_files(self) -> list[tuple[str, str, bool]]:
        """``(uri, key, is temporary)`` of the files in the folder that belong to this (dataset, split)'s shards."""
        keys = set(self.order)
        prev = self.previous
        if prev.manifest is not None:
            keys |= {e.task_key for e in prev.manifest.shards}
        if prev.journal is not None:
            keys |= set(prev.journal.entries)
        out = []
        for uri in storage.list_files(self.out_dir):
            name = _name(uri)
            w = WRITTEN.match(name)
            if w is not None and f"{w.group('stem')}.parquet" in keys:
                out.append((uri, f"{w.group('stem')}.parquet", bool(w.group("tmp"))))
                continue
            if name in keys:  # a shard of the time before per-run file names
                out.append((uri, name, False))
                continue
            t = LEGACY_TMP.match(name)
            if t is not None and f"{t.group('stem')}.parquet" in keys:
                out.append((uri, f"{t.group('stem')}.parquet", True))
        return out

    def remove_temporaries(self) -> list[str]:
        """Delete the temporaries of this split's shards left by dead jobs (the lease is ours: nobody writes them)."""
        stem = _name(self.manifest_uri)[: -len("json")]  # manifest-kitti-train.: its manifest's, journal's, lease's
        deleted = []
        for uri, _key, tmp in self.our_files():
            if tmp:
                storage.delete(uri)
                deleted.append(_name(uri))
        for uri in storage.list_files(self.out_dir, suffix=".tmp"):
            if _name(uri).startswith(stem):
                storage.delete(uri)
                deleted.append(_name(uri))
        checkpoint("temporaries_removed")
        return deleted

    def start(self, reused: dict[str, tuple[ShardEntry | None, list[dict[str, Any]]]]) -> None:
        """Begin this job's journal with the shards it reuses."""
        for key, (entry, skipped) in reused.items():
            if entry is not None:
                self.journal.entries[key] = entry
            self.journal.skipped[key] = list(skipped)
        self._dirty = True
        self._write_journal()
        checkpoint("journal_started")

    def add(self, key: str, entry: ShardEntry | None, skipped: list[dict[str, Any]], commit: bool = True) -> None:
        """Record a finished shard; the journal is rewritten at most as often as COMMIT_SPACING allows."""
        if entry is not None:
            self.journal.entries[key] = entry
        else:
            self.journal.entries.pop(key, None)
        self.journal.skipped[key] = list(skipped)
        self._dirty = True
        if commit:
            self.flush(force=False)

    def _write_journal(self) -> None:
        t0 = time.perf_counter()
        storage.write_bytes(self.journal_uri, self.journal.to_json(self.dataset, self.split).encode(),
                            tmp_tag=f"{self.job_id}-")
        t1 = time.perf_counter()
        self._last_cost, self._last_at = t1 - t0, t1
        self.commit_s += t1 - t0
        self.commits += 1
        self._dirty = False

    def flush(self, force: bool = True) -> None:
        """Rewrite the journal if anything changed (``force=False``: unless the last rewrite was too recent)."""
        if not self._dirty:
            return
        if force or time.perf_counter() - self._last_at >= COMMIT_SPACING * self._last_cost:
            self._write_journal()
            checkpoint("shard_journaled")

    def draft(self) -> Manifest:
        """The manifest this job commits: its plan's shards in order (plus, for a partial plan, the rest of the old one)."""
        m = Manifest(dataset=self.dataset, split=self.split, config=dict(self.config), code_version=self.code_version)
        order = list(self.order)
        old = self.previous.manifest
        kept: dict[str, ShardEntry] = {}
        kept_skips: dict[str, list[dict[str, Any]]] = {}
        if self.partial and old is not None:
            planned = set(order)
            kept = {e.task_key: e for e in old.shards if e.task_key not in planned}
            for s in old.skipped:
                if _skip_key(s) not in planned:
                    kept_skips.setdefault(_skip_key(s), []).append(s)
            order = sorted(planned | set(kept) | set(kept_skips))
        entries = {**kept, **self.journal.entries}
        skips = {**kept_skips, **self.journal.skipped}
        m.shards = [entries[k] for k in order if k in entries]
        m.skipped = [s for k in order for s in skips.get(k, [])]
        return m

    def unjournaled_files(self, keys: Iterable[str]) -> list[str]:
        """Files this job wrote for ``keys`` that its journal does not list (cut short, or finished unheard)."""
        listed = {e.file for e in self.journal.entries.values()}
        mine = set(keys)
        out = []
        for uri, key, _tmp in self.our_files():
            w = WRITTEN.match(_name(uri))
            if key in mine and w is not None and w.group("job") == self.job_id and _name(uri) not in listed:
                out.append(uri)
        return out

    def commit(self, manifest: Manifest, check_lease) -> Manifest:
        """Commit ``manifest`` (the lease checked first), then remove the journal and what it superseded."""
        check_lease()
        checkpoint("lease_checked")
        t0 = time.perf_counter()
        data = manifest.to_json().encode("utf-8")
        if self.manifest_version is None:
            v = storage.put_if_absent(self.manifest_uri, data)
        else:
            v = storage.put_if_match(self.manifest_uri, data, self.manifest_version)
        if v is None:
            raise JobError(f"{self.manifest_uri}: changed since this job read it (another job committed meanwhile); "
                           "nothing was committed by this job — rerun with --resume")
        self.manifest_version = v
        self.commit_s += time.perf_counter() - t0
        self.commits += 1
        checkpoint("manifest_committed")
        storage.delete(self.journal_uri)
        checkpoint("journal_removed")
        self.remove_superseded(manifest)
        checkpoint("superseded_removed")
        return manifest

    def remove_superseded(self, manifest: Manifest) -> list[str]:
        """After a commit: delete the files of this split's shards that ``manifest`` does not list, and a
        legacy ``manifest.json`` it replaced."""
        listed = {e.file for e in manifest.shards}
        deleted = []
        for uri, _key, _tmp in self.our_files():
            if _name(uri) not in listed:
                storage.delete(uri)
                deleted.append(_name(uri))
        if self.previous.legacy_uri is not None:
            storage.delete(self.previous.legacy_uri)
            deleted.append(MANIFEST_NAME)
        self.deleted_after_commit = deleted
        return deleted
