"""The datasets over a shard directory: :class:`ShardStream` (training, streaming) and :class:`ShardFrames` (map-style).

:class:`ShardStream` yields the samples of one rank's part of the epoch (:mod:`monojsg.datasets.plan`):
in a ``DataLoader`` worker, the samples of the canonical partitions that worker owns, so each row
group is read and decoded by one process. The epoch, the canonical partition count and the
per-partition offsets an iteration resumes from live in a small shared-memory block, so that
persistent workers see :meth:`ShardStream.set_epoch` and a resume without being restarted; what
every worker reads (row groups, rows decoded, bytes, samples) is counted in another
(:meth:`ShardStream.read_counters`).

Per-sample randomness (flip, photometric jitter) uses ``rng(seed, epoch, frame)`` with ``frame`` the
flat frame index in manifest order, so augmentation does not depend on the topology either.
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
from .plan import MAX_PARTITIONS, EpochPlan, Topology, consumed, epoch_plan, rank_schedule, rng, worker_positions
from .source import RowGroupReader, ShardSource, shard_uri
from .targets import LOADER_COLUMNS, SampleError, TargetBuilder
from .transport import LoaderErrorItem

#: Errors of a frame's content that become a :class:`ShardError` naming the frame.
_SAMPLE_ERRORS = (SampleError, DataFormatError, ValueError, KeyError, IndexError)
#: Layout of the shared control block: epoch, canonical partition count (0: not chosen yet), resume
#: flag, then the resume offsets ``[MAX_PARTITIONS]``.
_EPOCH, _PARTS, _RESUME, _OFFSETS = 0, 1, 2, 3
#: Worker rows of the shared read counters (workers beyond are not counted) and their columns.
MAX_COUNTED_WORKERS = 64
COUNTERS = ("row_groups", "rows_decoded", "bytes_read", "samples")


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
        stream: :class:`StreamConfig` (partitions, block shuffle, read-ahead, cache, storage options);
            ``shuffle_row_groups`` / ``shuffle_buffer`` override its fields.
        rank, world_size: the DDP position; ``None`` reads ``torch.distributed`` (or ``0, 1``).
        equal_ranks: every rank yields the same number of batches (the last batches of the larger
            ranks are left out of the epoch); defaults to ``world_size > 1``.
        batch_size, drop_last, num_workers: how the rank's ``DataLoader`` batches (set by
            :class:`~monojsg.datasets.loader.ShardLoader`; a bare stream: 1, no drop, no workers).
        transform: ``(record, rng | None) -> sample``; defaults to a :class:`TargetBuilder`.
        normalize: samples carry the normalised ``float32`` image (the batch contract). With
            ``False`` (what ``build_loader`` uses) they carry the padded ``uint8`` image.

    Raises:
        ShardError at construction for a bad manifest, a missing shard file or a shard of another
        schema version (naming the file); during iteration for an unreadable row group or frame
        (naming the shard, row group and frame). ValueError at iteration when ``world_size ×
        workers`` does not divide the canonical partition count.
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
        if self.stream.canonical_partitions > MAX_PARTITIONS:
            raise ValueError(f"canonical_partitions {self.stream.canonical_partitions} exceeds {MAX_PARTITIONS}")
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
        self.batch_size, self.drop_last, self.num_workers = int(batch_size), bool(drop_last), 0
        self.columns = list(columns)
        self._transform = transform
        self.source = ShardSource(
            self.root,
            self.stream.storage_options,
            self.stream.cache_dir,
            self.stream.cache_bytes,
            open_files=self.stream.shuffle_row_groups + self.stream.read_ahead + 2,
            split=split,
            download_ahead=self.stream.download_ahead,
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
        # [epoch, C, resume?, offsets...]: shared with the workers (persistent ones read it at every iter()).
        self._control = torch.zeros(_OFFSETS + MAX_PARTITIONS, dtype=torch.int64).share_memory_()
        if self.stream.canonical_partitions:
            self._control[_PARTS] = self.stream.canonical_partitions
        self._counters = torch.zeros(MAX_COUNTED_WORKERS, len(COUNTERS), dtype=torch.int64).share_memory_()
        self._plan_cache: tuple[tuple[int, int], EpochPlan] | None = None
        self._yielded = 0  # samples of an in-process iteration (no loader)
        self._start: np.ndarray | None = None

    # -- plan -----------------------------------------------------------------------------
    @property
    def epoch(self) -> int:
        return int(self._control[_EPOCH])

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch (its sequence and augmentation); another epoch clears a pending resume."""
        if int(epoch) != self.epoch:
            self._control[_RESUME] = 0
        self._control[_EPOCH] = int(epoch)

    def configure(self, batch_size: int, drop_last: bool, num_workers: int = 0) -> None:
        """How the rank's ``DataLoader`` batches (:class:`~monojsg.datasets.loader.ShardLoader` calls it)."""
        self.batch_size, self.drop_last, self.num_workers = int(batch_size), bool(drop_last), int(num_workers)

    def topology(self, num_workers: int | None = None) -> Topology:
        n = self.num_workers if num_workers is None else int(num_workers)
        return Topology(self.world_size, n, self.batch_size, self.drop_last, self.equal_ranks)

    @property
    def partitions(self) -> int:
        """``C``, the canonical partition count: explicit (``canonical_partitions``), a resumed state's, or
        chosen now as ``shuffle_row_groups × ranks × workers`` (then kept for the run)."""
        c = int(self._control[_PARTS])
        if c == 0:
            c = min(MAX_PARTITIONS, self.stream.shuffle_row_groups * self.topology().processes)
            self._control[_PARTS] = c
        return c

    def plan(self, epoch: int | None = None) -> EpochPlan:
        """The epoch's :class:`~monojsg.datasets.plan.EpochPlan` (cached for the last epoch asked)."""
        e = self.epoch if epoch is None else int(epoch)
        key = (e, self.partitions)
        if self._plan_cache is None or self._plan_cache[0] != key:
            p = epoch_plan(self._rg_shard, self._rg_rows, self.seed, e, self.shuffle, key[1], self.stream.shuffle_buffer)
            self._plan_cache = (key, p)
        return self._plan_cache[1]

    def sequence(self, epoch: int | None = None) -> np.ndarray:
        """The epoch's global sequence ``[N]`` of flat frame indices."""
        return self.plan(epoch).sequence

    def set_resume(self, offsets: np.ndarray | None) -> None:
        """Per-partition offsets the next ``iter()`` continues the epoch from (``None``: its beginning)."""
        if offsets is None:
            self._control[_RESUME] = 0
            return
        off = np.asarray(offsets, np.int64)
        C = self.partitions
        sizes = self.plan().sizes
        if off.shape != (C,) or (off < 0).any() or (off > sizes).any():
            raise ValueError(f"cannot resume: offsets {off.tolist()[:8]}... do not fit the epoch's {C} partitions of "
                             f"{sizes.tolist()[:8]}... frames")  # fmt: skip
        self._control[_OFFSETS : _OFFSETS + C] = torch.from_numpy(off)
        self._control[_RESUME] = 1

    def resume_offsets(self) -> np.ndarray:
        """The offsets the next ``iter()`` starts from (zeros: the epoch's beginning)."""
        C = self.partitions
        if int(self._control[_RESUME]):
            return self._control[_OFFSETS : _OFFSETS + C].numpy().copy()
        return np.zeros(C, np.int64)

    def schedule(self, offsets: np.ndarray | None = None, num_workers: int | None = None) -> np.ndarray:
        """``[J, 3]`` this rank's batches ``(worker, lo, hi)`` from ``offsets`` (default: the pending resume)."""
        off = self.resume_offsets() if offsets is None else offsets
        return rank_schedule(self.plan(), off, self.topology(num_workers), self.rank)

    def consumed(self, offsets: np.ndarray, batches: int, num_workers: int | None = None) -> np.ndarray:
        """The offsets once every rank has consumed ``batches`` batches after ``offsets``."""
        return consumed(self.plan(), offsets, self.topology(num_workers), batches)

    def __len__(self) -> int:
        """Samples this rank yields in a whole epoch."""
        b = self.schedule(np.zeros(self.partitions, np.int64))
        return int((b[:, 2] - b[:, 1]).sum())

    def frame_shard(self) -> np.ndarray:
        """``[N]`` shard index of every flat frame."""
        return np.repeat(self._rg_shard, self._rg_rows)

    def frame_row_group(self) -> np.ndarray:
        """``[N]`` row-group index (manifest order, over all shards) of every flat frame."""
        return np.repeat(np.arange(len(self._rg_rows), dtype=np.int64), self._rg_rows)

    def row_group_bytes(self) -> np.ndarray:
        """``[G]`` compressed bytes of the loader's columns in every row group (what reading it fetches)."""
        out = np.zeros(len(self._rg_rows), np.int64)
        g = 0
        for meta in self.source.meta:
            for k in range(meta.num_row_groups):
                rg = meta.row_group(k)
                out[g] = sum(rg.column(c).total_compressed_size for c in range(rg.num_columns)
                             if rg.column(c).path_in_schema.split(".")[0] in self.columns)  # fmt: skip
                g += 1
        return out

    def close(self) -> None:
        """Close the shard files this process has open (an in-process iteration's; workers close theirs
        when they exit). The stream stays usable."""
        self.source.close()

    # -- counters -------------------------------------------------------------------------------
    def read_counters(self, workers: int | None = None) -> list[dict[str, int]]:
        """What each reading process of this rank read since the last :meth:`reset_counters`:
        ``row_groups``, ``rows_decoded``, ``bytes_read`` (through the file) and ``samples`` delivered
        (row 0 is the main process when there are no workers)."""
        n = max(1, self.num_workers if workers is None else int(workers))
        rows = self._counters[: min(n, MAX_COUNTED_WORKERS)].tolist()
        return [dict(zip(COUNTERS, r)) for r in rows]

    def reset_counters(self) -> None:
        self._counters.zero_()

    # -- state for in-process iteration ------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """The position of an in-process iteration (exact at batch boundaries; ``batch_size`` 1 by default)."""
        start = self._start if self._start is not None else self.resume_offsets()
        off = self.consumed(start, self._yielded // self.batch_size, num_workers=0)
        return {"epoch": self.epoch, "position": int(off.sum()), "offsets": off.tolist(), **self.sequence_key()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.check_sequence_key(state)
        self.set_epoch(int(state["epoch"]))
        self.set_resume(np.asarray(state["offsets"], np.int64))

    def sequence_key(self) -> dict[str, Any]:
        """What defines the epoch's sequence and partitions: a resumed state must match it."""
        return {
            "seed": self.seed,
            "num_frames": self.num_frames,
            "shuffle": self.shuffle,
            "canonical_partitions": self.partitions,
            "shuffle_buffer": self.stream.shuffle_buffer,
            "manifest_digest": self.source.digest,
        }

    def check_sequence_key(self, state: dict[str, Any]) -> None:
        """Refuse a state this stream cannot continue exactly; adopt its canonical partition count when
        this stream has not fixed one (:class:`ValueError` naming what differs)."""
        if "offsets" not in state:
            raise ValueError("cannot resume: the loader state has no per-partition 'offsets' (written by an older "
                             "monojsg whose plan read each row group in every process); start the epoch afresh")  # fmt: skip
        digest = state.get("manifest_digest")
        if digest is not None and digest != self.source.digest:
            raise ValueError(f"cannot resume: the state was taken on another shard set (manifest digest {digest}; "
                             f"{self.source.manifest_uri} has {self.source.digest}: the shard names or "
                             "checksums differ)")  # fmt: skip
        c = int(state.get("canonical_partitions", 0))
        if c and c != int(self._control[_PARTS]):
            if self.stream.canonical_partitions:
                raise ValueError(f"cannot resume: the state was taken with canonical_partitions={c}, this loader "
                                 f"has {self.stream.canonical_partitions}")  # fmt: skip
            if not 1 <= c <= MAX_PARTITIONS:
                raise ValueError(f"cannot resume: canonical_partitions={c} is not in [1, {MAX_PARTITIONS}]")
            self._control[_PARTS] = c  # the resumed run's partitions
        for k, v in self.sequence_key().items():
            if k in state and k != "manifest_digest" and state[k] != v:
                raise ValueError(f"cannot resume: the state was taken with {k}={state[k]!r}, this loader has {v!r}")

    # -- iteration ------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Any]:
        info = get_worker_info()
        n = 0 if info is None else info.num_workers
        w = 0 if info is None else info.id
        epoch = self.epoch
        offsets = self.resume_offsets()
        plan = self.plan(epoch)
        topo = self.topology(n)
        topo.check(plan.partitions)
        self.source.open_files = max(self.source.open_files, plan.partitions // topo.processes + self.stream.read_ahead + 2)
        frames = plan.sequence[worker_positions(plan, offsets, topo, self.rank, w)]
        if info is None:  # a bare in-process iteration resumes once, then starts epochs afresh
            self._start, self._yielded = offsets, 0
            self._control[_RESUME] = 0
        return self._generate(frames, epoch, w, in_worker=info is not None, held=-(-plan.partitions // topo.processes))

    def _generate(self, frames: np.ndarray, epoch: int, worker: int, in_worker: bool, held: int = 1) -> Iterator[Any]:
        transform = self._transform or _DefaultTransform(self.cfg, self.normalize)
        rg_of = np.searchsorted(self._rg_first, frames, side="right") - 1
        uniq, first_use, counts = np.unique(rg_of, return_index=True, return_counts=True)
        order = uniq[np.argsort(first_use, kind="stable")]
        remaining = dict(zip(uniq.tolist(), counts.tolist()))
        rows_of: dict[int, list[int]] = {}
        for g, f in zip(rg_of.tolist(), frames.tolist()):
            rows_of.setdefault(g, []).append(f - int(self._rg_first[g]))
        # with a cache, download ahead the shards of the row groups held at once plus the read-ahead
        reader = RowGroupReader(self.source, self.columns, self.stream.read_ahead, window=held + self.stream.read_ahead)
        reader.schedule([(int(self._rg_shard[g]), int(self._rg_index[g])) for g in order])
        loaded: dict[int, dict[int, FrameRecord]] = {}
        counters = self._counters[worker] if worker < MAX_COUNTED_WORKERS else None
        self.source.own_process()
        st = self.source.stats
        seen = [st.row_groups, st.rows, st.bytes]

        def count_reads() -> None:  # what the source read since the last call (the reader thread reads ahead)
            now = [st.row_groups, st.rows, st.bytes]
            if counters is not None:
                counters[:3] += torch.tensor([a - b for a, b in zip(now, seen)])
            seen[:] = now

        try:
            for f, g in zip(frames.tolist(), rg_of.tolist()):
                row = f - int(self._rg_first[g])
                try:
                    recs = loaded.get(g)
                    if recs is None:
                        recs = loaded[g] = self._read_rows(reader, g, rows_of.pop(g))
                        count_reads()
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
                if counters is not None:
                    counters[3] += 1
                yield sample
        finally:
            reader.close()
            count_reads()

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
    ``frames.index_of(frame_id)``, ``frames.frame_ids``. Shard files are opened on demand, a bounded
    number at once (:class:`monojsg.schema.ShardReader`); ``close()`` or a ``with`` block closes them.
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

    def close(self) -> None:
        self.reader.close()

    def __enter__(self) -> ShardFrames:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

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
