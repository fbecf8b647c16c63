"""``manifest.json``: the shard set's index (files, frame ids, checksums, skipped frames, config)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from monojsg.schema.columns import MANIFEST_FORMAT, MANIFEST_NAME, SCHEMA_VERSION, ShardError


@dataclass
class ShardEntry:
    file: str
    frame_ids: list[str]
    num_rows: int
    sha256: str
    num_row_groups: int = 0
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

    def write(self, out_dir: str | Path) -> Path:
        """Write ``manifest.json`` atomically."""
        path = Path(out_dir) / MANIFEST_NAME
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(self.to_json())
        tmp.replace(path)
        return path

    @classmethod
    def read(cls, path_or_dir: str | Path) -> Manifest:
        """Read a manifest (the file or its directory); checks the format and schema version."""
        p = Path(path_or_dir)
        if p.is_dir():
            p = p / MANIFEST_NAME
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError:
            raise ShardError(f"{p}: manifest not found (is this a 'monojsg preprocess' output folder?)") from None
        except json.JSONDecodeError as exc:
            raise ShardError(f"{p}: manifest is not valid JSON ({exc})") from None
        if data.get("format") != MANIFEST_FORMAT:
            raise ShardError(f"{p}: not a monojsg manifest (format={data.get('format')!r})")
        if data.get("schema_version") != SCHEMA_VERSION:
            raise ShardError(
                f"{p}: schema version {data.get('schema_version')} is not supported (expects {SCHEMA_VERSION})"
            )
        data["shards"] = [ShardEntry(**s) for s in data.get("shards", [])]
        return cls(**data)

    def shard_paths(self, root: str | Path) -> list[Path]:
        return [Path(root) / s.file for s in self.shards]
