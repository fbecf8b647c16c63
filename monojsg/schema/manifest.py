"""``manifest.json``: the shard set's index (files, frame ids, checksums, skipped frames, config)."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from typing import Any

from monojsg import storage
from monojsg.schema.columns import MANIFEST_FORMAT, MANIFEST_NAME, SCHEMA_VERSION, ShardError


@dataclass
class ShardEntry:
    file: str
    frame_ids: list[str]
    num_rows: int
    sha256: str
    num_row_groups: int = 0
    #: File size in bytes (None in manifests written before it was recorded); readers check it.
    num_bytes: int | None = None
    #: digests of what the shard was made from (config, code, schema version, inputs); see
    #: ``monojsg.preprocessing.engine.fingerprint``. Empty in manifests of older runs.
    fingerprint: dict[str, Any] = field(default_factory=dict)


@dataclass
class Manifest:
    """``manifest.json`` next to the shards."""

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

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1, sort_keys=False)

    def write(self, out_dir: str | os.PathLike[str], storage_options: dict[str, Any] | None = None) -> str:
        """Write ``manifest.json`` into ``out_dir`` (a local folder or a URI); returns its path / URI.

        Locally atomic and durable (temporary file, fsync, rename, directory fsync); on an object
        store one PUT. The manifest is the commit point of a shard set: write it after the shards.
        """
        uri = storage.join(out_dir, MANIFEST_NAME)
        storage.write_text(uri, self.to_json(), storage_options)
        return uri

    @classmethod
    def read(cls, path_or_dir: str | os.PathLike[str], storage_options: dict[str, Any] | None = None) -> Manifest:
        """Read a manifest (the file or its folder, local or a URI); checks the format and schema version."""
        p = os.fspath(path_or_dir)
        if not p.rstrip("/").endswith(".json"):
            p = storage.join(p, MANIFEST_NAME)
        try:
            data = json.loads(storage.read_text(p, storage_options))
        except storage.StorageError as exc:
            if exc.errno == 2:
                raise ShardError(f"{p}: manifest not found (is this a 'monojsg preprocess' output folder?)") from None
            raise ShardError(f"{p}: manifest cannot be read ({exc})") from None
        except json.JSONDecodeError as exc:
            raise ShardError(f"{p}: manifest is not valid JSON ({exc})") from None
        if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
            fmt = data.get("format") if isinstance(data, dict) else None
            raise ShardError(f"{p}: not a monojsg manifest (format={fmt!r})")
        if data.get("schema_version") != SCHEMA_VERSION:
            raise ShardError(
                f"{p}: schema version {data.get('schema_version')} is not supported (expects {SCHEMA_VERSION})"
            )
        try:
            data["shards"] = [ShardEntry(**s) for s in data.get("shards", [])]
            return cls(**data)
        except TypeError as exc:
            raise ShardError(f"{p}: manifest has unexpected fields ({exc})") from None

    def shard_paths(self, root: str | os.PathLike[str]) -> list[str]:
        """The shards' paths (or URIs) under ``root``, in manifest order."""
        return [storage.join(root, s.file) for s in self.shards]
