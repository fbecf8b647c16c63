"""The manifest: a shard set's index (files, frame ids, checksums, skipped frames, config), one per (dataset, split).

Any number of datasets and splits share an output folder: each (dataset, split) has its own
``manifest-<dataset>-<split>.json`` (:func:`manifest_name`). Readers take the folder and the split
through one resolver, :func:`find_manifest` (also behind :meth:`Manifest.read`): with one manifest
in the folder the split may be omitted; with several, an unknown or missing split is an error that
lists the splits present. A folder written before per-split manifests (one ``manifest.json``) still
reads.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import asdict, dataclass, field
from typing import Any

from monojsg import storage
from monojsg.schema.columns import MANIFEST_FORMAT, MANIFEST_NAME, SCHEMA_VERSION, ShardError

#: ``manifest-<dataset>-<split>.json``; the dataset name has no ``-``, the split is :func:`safe_name`'d.
MANIFEST_PATTERN = re.compile(r"^manifest-([A-Za-z0-9_]+)-([A-Za-z0-9_\-]+)\.json$")


class ManifestNotFound(ShardError):
    """No manifest (of that split) in the folder; the message lists what is there."""


class ManifestUnreadable(ShardError):
    """The manifest exists but cannot be read (permission, I/O error, a 503 from a bucket)."""


class ManifestCorrupt(ShardError):
    """The manifest was read but is not valid JSON or not a monojsg manifest."""


def safe_name(name: str) -> str:
    """``name`` with every character outside ``[A-Za-z0-9_-]`` replaced by ``_`` (file-name part of a split)."""
    return re.sub(r"[^A-Za-z0-9_\-]+", "_", name) or "split"


def manifest_name(dataset: str, split: str) -> str:
    """The manifest file of one (dataset, split): ``manifest-kitti-train.json``."""
    return f"manifest-{safe_name(dataset).replace('-', '_')}-{safe_name(split)}.json"


def list_manifests(root: str | os.PathLike[str], storage_options: dict[str, Any] | None = None
                   ) -> list[tuple[str, str, str]]:
    """``(dataset, split, uri)`` of every manifest in ``root`` (a legacy ``manifest.json`` is read for its names)."""
    r = os.fspath(root)
    out = []
    for uri in storage.list_files(r, suffix=".json", storage_options=storage_options):
        name = uri.replace("\\", "/").rsplit("/", 1)[-1]
        m = MANIFEST_PATTERN.match(name)
        if m:
            out.append((m.group(1), m.group(2), uri))
        elif name == MANIFEST_NAME:
            try:
                data = json.loads(storage.read_text(uri, storage_options))
                out.append((str(data.get("dataset")), str(data.get("split")), uri))
            except (storage.StorageError, json.JSONDecodeError, AttributeError):
                out.append(("?", "?", uri))
    return out


def shard_folder(root: str | os.PathLike[str]) -> str:
    """The folder of a shard set given as its folder or as its manifest file (shards are named relative to it)."""
    r = os.fspath(root)
    if not r.rstrip("/").endswith(".json"):
        return r
    return os.path.dirname(r) if storage.is_local(r) else r.rstrip("/").rsplit("/", 1)[0]


def find_manifest(root: str | os.PathLike[str], split: str | None = None, dataset: str | None = None,
                  storage_options: dict[str, Any] | None = None) -> str:
    """The manifest URI of ``split`` (and ``dataset``) in the folder ``root`` — the one resolver of every reader.

    ``root`` may also be a manifest file itself. ``split=None`` is accepted when the folder holds one
    manifest (of ``dataset``). Raises :class:`ManifestNotFound` naming the folder and listing the
    (dataset, split) pairs present when there is no match or the choice is ambiguous.
    """
    r = os.fspath(root)
    if r.rstrip("/").endswith(".json"):
        return r
    try:
        found = list_manifests(r, storage_options)
    except storage.StorageError as exc:
        raise ManifestUnreadable(f"{r}: cannot list the folder ({exc})") from None
    present = ", ".join(f"{d}/{s}" for d, s, _ in found)
    cands = [f for f in found if (dataset is None or f[0] == dataset)
             and (split is None or f[1] in (split, safe_name(split)))]
    if len(cands) > 1:  # a legacy manifest.json of the same split as a new one: the new one wins
        new = [c for c in cands if not c[2].endswith("/" + MANIFEST_NAME) and not c[2].endswith(os.sep + MANIFEST_NAME)]
        cands = new if len(new) == 1 else cands
    if len(cands) == 1:
        return cands[0][2]
    if not found:
        raise ManifestNotFound(f"{r}: manifest not found (is this a 'monojsg preprocess' output folder?)")
    what = " ".join(x for x in (f"dataset {dataset!r}" if dataset else "", f"split {split!r}" if split else "") if x)
    if not cands:
        raise ManifestNotFound(f"{r}: no manifest of {what} here; splits present (dataset/split): {present}")
    raise ManifestNotFound(f"{r}: holds several splits ({present}); name one (--split NAME"
                           + (", --dataset NAME" if len({d for d, _, _ in cands}) > 1 else "") + ")")


@dataclass
class ShardEntry:
    file: str  # the file written (relative to the folder): ``<key stem>-<job id>.parquet``
    frame_ids: list[str]
    num_rows: int
    sha256: str
    num_row_groups: int = 0
    #: File size in bytes (None in manifests written before it was recorded); readers check it.
    num_bytes: int | None = None
    #: digests of what the shard was made from (config, code, schema version, inputs); see
    #: ``monojsg.preprocessing.engine.fingerprint``. Empty in manifests of older runs.
    fingerprint: dict[str, Any] = field(default_factory=dict)
    #: the planned shard this file holds (``kitti-train-00003.parquet``), stable across runs; manifests
    #: written before per-run file names have none (the file name is the key there)
    key: str = ""

    @property
    def task_key(self) -> str:
        return self.key or self.file


@dataclass
class Manifest:
    """The manifest of one (dataset, split), next to the shards (:func:`manifest_name`)."""

    dataset: str
    split: str
    config: dict[str, Any]
    code_version: str
    shards: list[ShardEntry] = field(default_factory=list)
    skipped: list[dict[str, Any]] = field(default_factory=list)
    schema_version: int = SCHEMA_VERSION
    format: str = MANIFEST_FORMAT
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return sum(s.num_rows for s in self.shards)

    @property
    def file_name(self) -> str:
        """This manifest's file name in its folder (:func:`manifest_name`)."""
        return manifest_name(self.dataset, self.split)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1, sort_keys=False)

    def write(self, out_dir: str | os.PathLike[str], storage_options: dict[str, Any] | None = None,
              tmp_tag: str = "") -> str:
        """Write the manifest into ``out_dir`` (a local folder or a URI) as :attr:`file_name`; returns its URI.

        Locally atomic and durable (unique temporary file, fsync, rename, directory fsync); on an
        object store one PUT. The manifest is the commit point of a shard set: write it after the shards.
        """
        uri = storage.join(out_dir, self.file_name)
        storage.write_bytes(uri, self.to_json().encode("utf-8"), storage_options, tmp_tag=tmp_tag)
        return uri

    @classmethod
    def parse(cls, text: str, uri: str) -> Manifest:
        """A manifest from its JSON text; :class:`ManifestCorrupt` naming ``uri`` for anything else."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ManifestCorrupt(f"{uri}: manifest is not valid JSON ({exc})") from None
        if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
            fmt = data.get("format") if isinstance(data, dict) else None
            raise ManifestCorrupt(f"{uri}: not a monojsg manifest (format={fmt!r})")
        if data.get("schema_version") != SCHEMA_VERSION:
            raise ShardError(
                f"{uri}: schema version {data.get('schema_version')} is not supported (expects {SCHEMA_VERSION})"
            )
        try:
            data["shards"] = [ShardEntry(**s) for s in data.get("shards", [])]
            return cls(**data)
        except TypeError as exc:
            raise ManifestCorrupt(f"{uri}: manifest has unexpected fields ({exc})") from None

    @classmethod
    def read(cls, path_or_dir: str | os.PathLike[str], storage_options: dict[str, Any] | None = None,
             split: str | None = None, dataset: str | None = None) -> Manifest:
        """Read the manifest of ``split`` in a folder (or a manifest file), local or a URI (:func:`find_manifest`).

        Checks the format and schema version. Raises :class:`ManifestNotFound`,
        :class:`ManifestUnreadable` (an I/O error: permission, a 503) or :class:`ManifestCorrupt`,
        each a :class:`ShardError` naming the file.
        """
        p = find_manifest(path_or_dir, split, dataset, storage_options)
        try:
            text = storage.read_text(p, storage_options)
        except storage.StorageError as exc:
            if exc.errno == 2:
                raise ManifestNotFound(f"{p}: manifest not found (is this a 'monojsg preprocess' output folder?)") from None
            raise ManifestUnreadable(f"{p}: manifest cannot be read ({exc})") from None
        return cls.parse(text, p)

    def shard_paths(self, root: str | os.PathLike[str]) -> list[str]:
        """The shards' paths (or URIs) under ``root``, in manifest order."""
        return [storage.join(root, s.file) for s in self.shards]
