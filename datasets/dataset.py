"""The datasets over a shard directory: :class:`ShardStream` (training, streaming) and :class:`ShardFrames` (map-style).

:class:`ShardStream` yields the samples of one rank's part of the epoch's global sequence
(:mod:`monojsg.datasets.plan`); in a ``DataLoader`` worker, the part of that worker. The epoch and
the position the epoch starts from live in a small shared-memory block, so that persistent
workers see :meth:`ShardStream.set_epoch` and a resume without being restarted.

Per-sample randomness (flip, jitter) uses ``rng(seed, epoch, frame)`` with ``frame`` the flat
frame index in manifest order, so augmentation does not depend on the topology either.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from monojsg.geometry import DataFormatError
from monojsg.schema import FrameRecord, ShardError, table_to_records

from .config import LoaderConfig, StreamConfig
from .plan import epoch_sequence, position_after, positions, rank_batches, rng, worker_batches
from .source import RowGroupReader, ShardSource, shard_uri
from .targets import LOADER_COLUMNS, SampleError, TargetBuilder
from .transport import LoaderErrorItem

#: Errors of a frame's content that become a :class:`ShardError` naming the frame.
_SAMPLE_ERRORS = (SampleError, DataFormatError, ValueError, KeyError, IndexError)


def dist_rank_world() -> tuple[int, int]:
    """``(rank, world_size)`` from ``torch.distributed`` if initialised, else ``(0, 1)``."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


class ShardStream(IterableDataset):
    """An ``IterableDataset`` over a shard directory (a manifest + Parquet shards), local or remote.

    ``split`` names the split when the directory holds several (``monojsg.schema.find_manifest``).

    Args:
        shard_dir: the output folder of ``monojsg preprocess`` (a path or a URI: ``s3://…``).
        cfg: loader config (``LoaderConfig()``, the KITTI setting, by default).
        shuffle: the mixed global sequence (training); else manifest order.
        seed: the seed of every random choice (sequence and augmentation).
        augment: flip / jitter per ``cfg`` (defaults to ``shuffle``).
        stream: :class:`StreamConfig` (lanes, block shuffle, read-ahead, cache, storage options);
            ``shuffle_row_groups`` / ``shuffle_buffer`` override its fields.
        rank, world_size: the DDP position; ``None`` reads ``torch.distributed`` (or ``0, 1``).
        equal_ranks: every rank yields the same number of samples (the tail of the epoch is cut to
            a multiple of the world size); defaults to ``world_size > 1``.
        batch_size, drop_last: the per-rank batch the sequence is split by (set by
            :class:`~monojsg.datasets.loader.ShardLoader`; 1 for a bare stream).
        transform: ``(record, rng | None) -> sample``; defaults to a :class:`TargetBuilder`.
        normalize: samples carry the normalised ``float32`` image (the batch contract). With
            ``False`` (what ``build_loader`` uses) they carry the padded ``uint8`` image.

    Raises:
        ShardError at construction for a bad manifest, a missing shard file or a shard of another
        schema version (naming the file); during iteration for an unreadable row group or frame
        (naming the shard, row group and frame).
    """

    def __init__(
        self,
        shard_dir: str | os.PathLike[str],
        cfg: LoaderConfig | None = None,
        *,
        shuffle: bool = True,
        seed: int = 0,
        augment: bool | None = None,
        stream: StreamConfig | None = None,
        shuffle_row_groups: int | None = None,
        shuffle_buffer: int | None = None,
        rank: int | None = None,
        world_size: int | None = None,
        equal_ranks: bool | None = None,
        batch_size: int = 1,
        drop_last: bool = False,
        transform: Callable[[FrameRecord, np.random.Generator | None], Any] | None = None,
        columns: tuple[str, ...] = LOADER_COLUMNS,
        normalize: bool = True,
        split: str | None = None,
    ) -> None:
        super().__init__()
        sc = stream or StreamConfig()
        over = {k: v for k, v in (("shuffle_row_groups", shuffle_row_groups), ("shuffle_buffer", shuffle_buffer)) if v is not None}
        self.stream = StreamConfig.from_dict({**sc.to_dict(), **over}) if over else sc
        self.normalize = bool(normalize)
        self.root = os.fspath(shard_dir)
        self.cfg = cfg or LoaderConfig()
        self.shuffle = bool(shuffle)
        self.seed = int(seed)
        self.augment = self.shuffle if augment is None else bool(augment)
        if rank is None or world_size is None:
            r, w = dist_rank_world()
            rank = r if rank is None else rank
            world_size = w if world_size is None else world_size
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not in [0, {world_size})")
        self.rank, self.world_size = int(rank), int(world_size)
        self.equal_ranks = self.world_size > 1 if equal_ranks is None else bool(equal_ranks)
        self.batch_size, self.drop_last = int(batch_size), bool(drop_last)
        self.columns = list(columns)
        self._transform = transform
        self.source = ShardSource(
            self.root,
            self.stream.storage_options,
            self.stream.cache_dir,
            self.stream.cache_bytes,
            open_files=self.stream.shuffle_row_groups + self.stream.read_ahead + 2,
            split=split,
        )
        self.manifest = self.source.manifest
        shard_of, rg_of, rows = [], [], []
        for si, meta in enumerate(self.source.meta):
            for g in range(meta.num_row_groups):
                shard_of.append(si)
                rg_of.append(g)
                rows.append(meta.row_group(g).num_rows)
        self._rg_shard = np.asarray(shard_of, np.int64)
        self._rg_index = np.asarray(rg_of, np.int64)
        self._rg_rows = np.asarray(rows, np.int64)
        self._rg_first = np.concatenate([[0], np.cumsum(self._rg_rows)[:-1]]).astype(np.int64)
        self.num_frames = int(self._rg_rows.sum())
        # [epoch, start position]: shared with the workers (persistent ones read it at every iter()).
        self._control = torch.zeros(2, dtype=torch.int64).share_memory_()
        self._sequence_cache: tuple[int, np.ndarray] | None = None
        self._yielded = 0  # samples of an in-process iteration (no loader)
        self._start = 0

    # -- plan -----------------------------------------------------------------------------
    @property
    def epoch(self) -> int:
        return int(self._control[0])

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch (its sequence and augmentation); another epoch clears a pending resume."""
        if int(epoch) != self.epoch:
            self._control[1] = 0
        self._control[0] = int(epoch)

    def set_start(self, position: int) -> None:
        """The global position the next ``iter()`` starts the epoch from (0: its beginning)."""
        if not 0 <= int(position) <= self.num_frames:
            raise ValueError(f"position {position} is not in [0, {self.num_frames}]")
        self._control[1] = int(position)

    @property
    def start(self) -> int:
        return int(self._control[1])

    def configure(self, batch_size: int, drop_last: bool) -> None:
        self.batch_size, self.drop_last = int(batch_size), bool(drop_last)

    def sequence(self, epoch: int | None = None) -> np.ndarray:
        """The epoch's global sequence ``[N]`` of flat frame indices (cached for the last epoch asked)."""
        e = self.epoch if epoch is None else int(epoch)
        if self._sequence_cache is None or self._sequence_cache[0] != e:
            seq = epoch_sequence(self._rg_shard, self._rg_rows, self.seed, e, self.shuffle,
                                 self.stream.shuffle_row_groups, self.stream.shuffle_buffer)  # fmt: skip
            self._sequence_cache = (e, seq)
        return self._sequence_cache[1]

    def batches(self, start: int | None = None) -> np.ndarray:
        """``[J, 2]`` position ranges of this rank's batches from ``start`` (default: the pending start)."""
        s = self.start if start is None else int(start)
        return rank_batches(self.num_frames, s, self.rank, self.world_size, self.batch_size, self.equal_ranks, self.drop_last)

    def position_after(self, start: int, consumed_batches: int) -> int:
        return position_after(self.num_frames, start, self.world_size, self.batch_size, consumed_batches)

    def __len__(self) -> int:
        """Samples this rank yields in a whole epoch."""
        b = self.batches(0)
        return int((b[:, 1] - b[:, 0]).sum())

    def frame_shard(self) -> np.ndarray:
        """``[N]`` shard index of every flat frame."""
        return np.repeat(self._rg_shard, self._rg_rows)

    # -- state for in-process iteration ------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """The position of an in-process iteration (exact at batch boundaries; ``batch_size`` 1 by default)."""
        pos = self.position_after(self._start, self._yielded // self.batch_size)
        return {"epoch": self.epoch, "position": pos, **self.sequence_key()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.check_sequence_key(state)
        self.set_epoch(int(state["epoch"]))
        self.set_start(int(state["position"]))

    def sequence_key(self) -> dict[str, Any]:
        """What defines the global sequence: a resumed state must match it."""
        return {
            "seed": self.seed,
            "num_frames": self.num_frames,
            "shuffle": self.shuffle,
            "shuffle_row_groups": self.stream.shuffle_row_groups,
            "shuffle_buffer": self.stream.shuffle_buffer,
        }

    def check_sequence_key(self, state: dict[str, Any]) -> None:
        if "position" not in state:
            raise ValueError("cannot resume: the loader state has no 'position' (written by an older monojsg "
                             "whose order depended on the topology); start the epoch afresh")  # fmt: skip
        for k, v in self.sequence_key().items():
            if k in state and state[k] != v:
                raise ValueError(f"cannot resume: the state was taken with {k}={state[k]!r}, this loader has {v!r}")

    # -- iteration ------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Any]:
        info = get_worker_info()
        n = 1 if info is None else info.num_workers
        w = 0 if info is None else info.id
        epoch, start = int(self._control[0]), int(self._control[1])
        mine = worker_batches(self.batches(start), w, n)
        frames = self.sequence(epoch)[positions(mine)]
        if info is None:  # a bare in-process iteration resumes once, then starts epochs afresh
            self._start, self._yielded = start, 0
            self._control[1] = 0
        return self._generate(frames, epoch, in_worker=info is not None)

    def _generate(self, frames: np.ndarray, epoch: int, in_worker: bool) -> Iterator[Any]:
        transform = self._transform or _DefaultTransform(self.cfg, self.normalize)
        rg_of = np.searchsorted(self._rg_first, frames, side="right") - 1
        uniq, first_use, counts = np.unique(rg_of, return_index=True, return_counts=True)
        order = uniq[np.argsort(first_use, kind="stable")]
        remaining = dict(zip(uniq.tolist(), counts.tolist()))
        rows_of: dict[int, list[int]] = {}
        for g, f in zip(rg_of.tolist(), frames.tolist()):
            rows_of.setdefault(g, []).append(f - int(self._rg_first[g]))
        reader = RowGroupReader(self.source, self.columns, self.stream.read_ahead)
        reader.schedule([(int(self._rg_shard[g]), int(self._rg_index[g])) for g in order])
        loaded: dict[int, dict[int, FrameRecord]] = {}
        try:
            for f, g in zip(frames.tolist(), rg_of.tolist()):
                row = f - int(self._rg_first[g])
                try:
                    recs = loaded.get(g)
                    if recs is None:
                        recs = loaded[g] = self._read_rows(reader, g, rows_of.pop(g))
                    rec = recs.pop(row)
                    remaining[g] -= 1
                    if remaining[g] == 0:
                        del loaded[g]
                    r = rng(self.seed, epoch, f) if self.augment else None
                    try:
                        sample = transform(rec, r)
                    except _SAMPLE_ERRORS as exc:
                        raise ShardError(f"{self._where(g, row)} frame {rec.frame_id!r}: {exc}") from None
                except ShardError as exc:
                    if in_worker:
                        yield LoaderErrorItem(str(exc))
                        return
                    raise
                if not in_worker:
                    self._yielded += 1
                yield sample
        finally:
            reader.close()

    def _where(self, g: int, row: int | None = None) -> str:
        uri = self.source.files[int(self._rg_shard[g])].uri
        s = f"{uri} (row group {int(self._rg_index[g])}"
        return s + (f", row {row})" if row is not None else ")")

    def _read_rows(self, reader: RowGroupReader, g: int, rows: list[int]) -> dict[int, FrameRecord]:
        """The records of ``rows`` of row group ``g`` (the rows this worker uses), by row."""
        key = (int(self._rg_shard[g]), int(self._rg_index[g]))
        try:
            table = reader.get(key)
            uniq = sorted(set(rows))
            recs = table_to_records(table.take(uniq))
            return dict(zip(uniq, recs))
        except ShardError:
            raise
        except Exception as exc:  # corrupt pages, truncated file, bad nested data
            raise ShardError(f"{self._where(g)}: cannot read the row group ({type(exc).__name__}: {exc})") from None


class _DefaultTransform:
    """``TargetBuilder`` adapted to the stream's ``(record, rng)`` call."""

    def __init__(self, cfg: LoaderConfig, normalize: bool = True) -> None:
        self.builder = TargetBuilder(cfg, normalize=normalize)

    def __call__(self, record: FrameRecord, rng: np.random.Generator | None) -> dict[str, Any]:
        return self.builder(record, rng=rng)


# --- map-style access ----------------------------------------------------------------------------


class ShardFrames(torch.utils.data.Dataset):
    """Map-style dataset over a shard directory (evaluation, visualisation).

    ``frames[i]`` → the sample dict of the batch contract (no augmentation unless ``augment``:
    then flip / jitter use ``rng(seed, 0, i)``). ``frames.record(i)`` the raw :class:`FrameRecord`,
    ``frames.index_of(frame_id)``, ``frames.frame_ids``.
    """

    def __init__(self, shard_dir: str | os.PathLike[str], cfg: LoaderConfig | None = None, *, augment: bool = False,
                 seed: int = 0, storage_options: dict[str, Any] | None = None, split: str | None = None) -> None:
        from monojsg.schema import ShardReader

        self.root = os.fspath(shard_dir)
        self.cfg = cfg or LoaderConfig()
        self.builder = TargetBuilder(self.cfg)
        self.augment = augment
        self.seed = seed
        try:
            self.reader = ShardReader(self.root, columns=LOADER_COLUMNS, storage_options=storage_options, split=split)
        except FileNotFoundError as exc:
            raise ShardError(f"{exc.filename}: shard file is missing") from None
        self._ends = np.cumsum([s.num_rows for s in self.reader.manifest.shards])

    @property
    def frame_ids(self) -> list[str]:
        return self.reader.frame_ids

    def __len__(self) -> int:
        return len(self.reader)

    def _shard_path(self, i: int) -> str:
        si = int(np.searchsorted(self._ends, i, side="right"))
        return shard_uri(self.root, self.reader.manifest.shards[si].file)

    def record(self, i: int) -> FrameRecord:
        try:
            return self.reader[i]
        except (ShardError, IndexError):
            raise
        except Exception as exc:
            raise ShardError(f"{self._shard_path(i)} row {i}: cannot read ({type(exc).__name__}: {exc})") from None

    def index_of(self, frame_id: str) -> int:
        try:
            return self.reader.frame_ids.index(frame_id)
        except ValueError:
            raise KeyError(f"frame {frame_id!r} is not in {self.root}") from None

    def __getitem__(self, i: int) -> dict[str, Any]:
        if i < 0:
            i += len(self)
        rec = self.record(i)
        r = rng(self.seed, 0, i) if self.augment else None
        try:
            return self.builder(rec, rng=r)
        except _SAMPLE_ERRORS as exc:
            raise ShardError(f"{self._shard_path(i)} frame {rec.frame_id!r}: {exc}") from None
