"""Reading shards: the version check and :class:`ShardReader` (random access for evaluation and viz)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from monojsg.schema.codec import table_to_records
from monojsg.schema.columns import SCHEMA_VERSION, SCHEMA_VERSION_KEY, FrameRecord, ShardError
from monojsg.schema.manifest import Manifest


def check_schema_version(path: str | Path, schema: pa.Schema | None = None) -> None:
    """Raise :class:`ShardError` unless ``path`` is a shard of version :data:`SCHEMA_VERSION`."""
    try:
        schema = schema if schema is not None else pq.read_schema(path)
    except FileNotFoundError:
        raise ShardError(f"{path}: shard file not found") from None
    except (OSError, pa.ArrowInvalid) as exc:
        raise ShardError(f"{path}: not a readable Parquet file ({exc})") from None
    meta = schema.metadata or {}
    version = meta.get(SCHEMA_VERSION_KEY)
    if version is None:
        raise ShardError(f"{path}: no '{SCHEMA_VERSION_KEY.decode()}' in the Parquet metadata; not a monojsg shard")
    if version.decode() != str(SCHEMA_VERSION):
        raise ShardError(
            f"{path}: shard schema version {version.decode()} is not supported by this monojsg "
            f"(expects {SCHEMA_VERSION}); re-run 'monojsg preprocess' or upgrade monojsg"
        )

class ShardReader:
    """Map-style random access to the frames of a shard directory (for evaluation and viz).

    ``len(reader)``, ``reader[i]`` → :class:`FrameRecord`, ``reader.by_frame_id(fid)``, and
    ``reader.frame_ids``. Row groups are read on demand (one cached), optionally projecting
    ``columns``.
    """

    def __init__(self, root: str | Path, columns: Iterable[str] | None = None) -> None:
        self.root = Path(root)
        self.manifest = Manifest.read(self.root)
        self.columns = None if columns is None else list(dict.fromkeys(["frame_id", *columns]))
        self._index: list[tuple[int, int, int]] = []  # (shard, row group, row in group)
        self._files: list[pq.ParquetFile | None] = [None] * len(self.manifest.shards)
        self.frame_ids: list[str] = []
        for si, entry in enumerate(self.manifest.shards):
            pf = self._file(si)
            row = 0
            for rg in range(pf.metadata.num_row_groups):
                n = pf.metadata.row_group(rg).num_rows
                self._index.extend((si, rg, j) for j in range(n))
                row += n
            if row != entry.num_rows:
                raise ShardError(f"{self.root / entry.file}: {row} rows, manifest says {entry.num_rows}")
            self.frame_ids.extend(entry.frame_ids)
        self._by_id = {fid: i for i, fid in enumerate(self.frame_ids)}
        self._cache: tuple[tuple[int, int], list[FrameRecord]] | None = None

    def _file(self, si: int) -> pq.ParquetFile:
        pf = self._files[si]
        if pf is None:
            path = self.root / self.manifest.shards[si].file
            if not path.exists():
                raise ShardError(f"{path}: shard file listed in the manifest is missing")
            check_schema_version(path)
            pf = pq.ParquetFile(path)
            self._files[si] = pf
        return pf

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, i: int) -> FrameRecord:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        si, rg, j = self._index[i]
        if self._cache is None or self._cache[0] != (si, rg):
            table = self._file(si).read_row_group(rg, columns=self.columns)
            self._cache = ((si, rg), table_to_records(table))
        return self._cache[1][j]

    def by_frame_id(self, frame_id: str) -> FrameRecord:
        if frame_id not in self._by_id:
            raise KeyError(f"frame {frame_id!r} is not in {self.root}")
        return self[self._by_id[frame_id]]
