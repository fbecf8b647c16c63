"""Streaming over shard row groups: DDP / worker splitting, bounded shuffle, exact mid-epoch resume.

The epoch plan is a pure function of ``(seed, epoch)`` and the topology ``(world_size, num_workers)``:

1. the row groups of all shards are permuted with ``rng(seed, epoch)`` (kept in manifest order
   when not shuffling) and their rows laid end to end: the epoch's *global sequence* of
   ``N`` positions;
2. rank ``r`` takes the contiguous slice ``[r·N/W, (r+1)·N/W)`` (with ``equal_ranks``, every rank
   takes ``⌊N/W⌋`` and the ``N mod W`` last positions are dropped for that epoch, so DDP ranks
   step in lockstep);
3. worker ``w`` of ``n`` takes the ``w``-th contiguous sub-slice of its rank's slice, so a worker
   touches only the row groups of its slice (≤ 2 partially);
4. each worker shuffles its positions with a bounded buffer (``shuffle_buffer`` positions,
   ``rng(seed, epoch, rank, worker)``). Only integers are shuffled; a row group is read when
   one of its rows is first emitted and released when its last row has been, so memory is
   bounded by the row groups the buffer spans, whatever the dataset size.

Per-sample randomness (flip, jitter) uses ``rng(seed, epoch, frame)`` with ``frame`` the flat
frame index in manifest order, so augmentation does not depend on the topology either.

Resume: :class:`ShardLoader` counts the batches it has handed out. The position of every worker is
re-derived from that one number: a ``DataLoader`` over an ``IterableDataset`` takes batches from
its workers round-robin, skipping the exhausted ones, and each worker's batch count is known from
the plan; simulating that cycle gives how many batches of each worker were consumed and which
worker is next. On resume, worker ``j`` plays the role ("logical worker") ``(next + j) mod n``
and skips its consumed samples without reading them, so the remaining sequence is identical.
"""

from __future__ import annotations

import math
import os
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info
from torch.utils.data._utils.collate import default_collate

from monojsg.geometry import DataFormatError
from monojsg.schema import FrameRecord, Manifest, ShardError, check_schema_version, table_to_records

from .config import LoaderConfig
from .targets import LOADER_COLUMNS, SampleError, TargetBuilder, finish_batch

#: Positions held by each worker's shuffle buffer (≈ 2–3 KITTI row groups of 16 frames live at once).
DEFAULT_SHUFFLE_BUFFER = 32
#: Row-group files kept open per worker.
_OPEN_FILES = 4
#: Last word of the buffer-shuffle generator's key ``(seed, epoch, rank, logical, _BUFFER_SALT)``.
#: ``SeedSequence`` ignores trailing zero words (``[s, e, 0, 0]`` seeds exactly like ``[s, e]``), so
#: without a non-zero last word rank 0's first logical pass would draw the very numbers of the
#: row-group permutation ``(seed, epoch)``. Any non-zero 32-bit value separates the streams; this
#: one is arbitrary (the fast-inverse-square-root constant, a recognisable word) and is kept because
#: changing it would change every shuffle order (``tests/test_loader_seeds.py`` checks the
#: separation).
_BUFFER_SALT = 0x5F3759DF


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng([int(k) & 0xFFFFFFFF for k in key])


def dist_rank_world() -> tuple[int, int]:
    """``(rank, world_size)`` from ``torch.distributed`` if initialised, else ``(0, 1)``."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


# --- the pure epoch plan -------------------------------------------------------------------------


def row_group_order(num_row_groups: int, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    """The epoch's row-group order ``[G]`` (a permutation of ``range(G)``)."""
    if not shuffle:
        return np.arange(num_row_groups, dtype=np.int64)
    return _rng(seed, epoch).permutation(num_row_groups).astype(np.int64)


def rank_slice(total: int, rank: int, world_size: int, equal_ranks: bool) -> tuple[int, int]:
    """Positions ``[lo, hi)`` of the global sequence that ``rank`` reads."""
    if equal_ranks:
        n = total // world_size
        return rank * n, (rank + 1) * n
    return rank * total // world_size, (rank + 1) * total // world_size


def worker_slice(lo: int, hi: int, worker: int, num_workers: int) -> tuple[int, int]:
    """The ``worker``-th of ``num_workers`` contiguous sub-slices of ``[lo, hi)``."""
    n = hi - lo
    return lo + worker * n // num_workers, lo + (worker + 1) * n // num_workers


def buffered_shuffle(lo: int, hi: int, size: int, rng: np.random.Generator) -> Iterator[int]:
    """Positions ``lo..hi-1`` through a shuffle buffer of ``size`` (webdataset / tf.data style)."""
    if size <= 1:
        yield from range(lo, hi)
        return
    buf: list[int] = []
    draws = iter(())
    for x in range(lo, hi):
        if len(buf) < size:
            buf.append(x)
            continue
        j = next(draws, None)
        if j is None:
            draws = iter(rng.integers(0, size, size=256).tolist())
            j = next(draws)
        yield buf[j]
        buf[j] = x
    rng.shuffle(buf)
    yield from buf


def simulate_round_robin(batches_per_worker: list[int], consumed: int) -> tuple[list[int], int]:
    """What ``consumed`` batches of a multi-worker ``DataLoader`` took from each worker.

    The loader cycles over workers ``0..n-1``, skipping those with no batch left. Returns the
    batches taken per worker and the worker the next batch comes from.
    """
    n = len(batches_per_worker)
    taken = [0] * n
    total = sum(batches_per_worker)
    if consumed > total:
        raise ValueError(f"state says {consumed} batches were consumed, but the epoch has {total}")
    w = 0
    for _ in range(consumed):
        while taken[w] >= batches_per_worker[w]:
            w = (w + 1) % n
        taken[w] += 1
        w = (w + 1) % n
    if consumed < total:
        while taken[w] >= batches_per_worker[w]:
            w = (w + 1) % n
    return taken, w


@dataclass(frozen=True)
class LoaderErrorItem:
    """Sent from a worker instead of a sample: the main process raises it as a clean :class:`ShardError`."""

    message: str


# --- the streaming dataset ------------------------------------------------------------------------


class ShardStream(IterableDataset):
    """An ``IterableDataset`` over a shard directory (``manifest.json`` + Parquet shards).

    Args:
        shard_dir: the output folder of ``monojsg preprocess``.
        cfg: loader config (``LoaderConfig()``, the KITTI setting, by default).
        shuffle: permute row groups and shuffle within a buffer (training); else manifest order.
        seed: the seed of every random choice (plan and augmentation).
        augment: flip / jitter per ``cfg`` (defaults to ``shuffle``).
        shuffle_buffer: buffer size in samples.
        rank, world_size: the DDP position; ``None`` reads ``torch.distributed`` (or ``0, 1``).
        equal_ranks: every rank yields the same number of samples (drops ``N mod W`` per epoch);
            defaults to ``world_size > 1``.
        transform: ``(record, rng | None) -> sample``; defaults to a :class:`TargetBuilder`.
        normalize: samples carry the normalised ``float32`` image (the batch contract). With
            ``False`` (what :func:`build_loader` uses) they carry the padded ``uint8`` image and
            :class:`ShardLoader` normalises each batch in the main process or on ``device``.

    Raises:
        ShardError at construction for a bad manifest, a missing shard file or a shard of another
        schema version (naming the file); during iteration for an unreadable row group or frame
        (naming the shard, row group and frame).
    """

    def __init__(
        self,
        shard_dir: str | Path,
        cfg: LoaderConfig | None = None,
        *,
        shuffle: bool = True,
        seed: int = 0,
        augment: bool | None = None,
        shuffle_buffer: int = DEFAULT_SHUFFLE_BUFFER,
        rank: int | None = None,
        world_size: int | None = None,
        equal_ranks: bool | None = None,
        transform: Callable[[FrameRecord, np.random.Generator | None], Any] | None = None,
        columns: tuple[str, ...] = LOADER_COLUMNS,
        normalize: bool = True,
    ) -> None:
        super().__init__()
        self.normalize = bool(normalize)
        self.root = Path(shard_dir)
        self.manifest = Manifest.read(self.root)
        self.cfg = cfg or LoaderConfig()
        self.shuffle = bool(shuffle)
        self.seed = int(seed)
        self.augment = self.shuffle if augment is None else bool(augment)
        self.shuffle_buffer = int(shuffle_buffer) if self.shuffle else 0
        if rank is None or world_size is None:
            r, w = dist_rank_world()
            rank = r if rank is None else rank
            world_size = w if world_size is None else world_size
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not in [0, {world_size})")
        self.rank, self.world_size = int(rank), int(world_size)
        self.equal_ranks = self.world_size > 1 if equal_ranks is None else bool(equal_ranks)
        self.columns = list(columns)
        self._transform = transform
        self.epoch = 0
        self._paths = [str(p) for p in self.manifest.shard_paths(self.root)]
        shard_of, rg_of, rows = [], [], []
        for si, (entry, path) in enumerate(zip(self.manifest.shards, self._paths)):
            if not os.path.exists(path):
                raise ShardError(f"{path}: shard file listed in {self.root / 'manifest.json'} is missing")
            try:
                meta = pq.read_metadata(path)
            except (OSError, pa.ArrowInvalid) as exc:
                raise ShardError(f"{path}: not a readable Parquet file ({exc})") from None
            check_schema_version(path, meta.schema.to_arrow_schema())
            if meta.num_rows != entry.num_rows:
                raise ShardError(f"{path}: {meta.num_rows} rows, the manifest says {entry.num_rows}")
            for g in range(meta.num_row_groups):
                shard_of.append(si)
                rg_of.append(g)
                rows.append(meta.row_group(g).num_rows)
        self._rg_shard = np.asarray(shard_of, np.int64)
        self._rg_index = np.asarray(rg_of, np.int64)
        self._rg_rows = np.asarray(rows, np.int64)
        self._rg_first = np.concatenate([[0], np.cumsum(self._rg_rows)[:-1]]).astype(np.int64)
        self.num_frames = int(self._rg_rows.sum())
        self._resume: dict[str, Any] | None = None
        self._yielded = 0  # samples yielded by an in-process iteration (num_workers = 0 without a loader)

    # -- plan -----------------------------------------------------------------------------
    def set_epoch(self, epoch: int) -> None:
        """Select the epoch (the permutation and augmentation stream); clears a pending resume."""
        if int(epoch) != self.epoch:
            self._resume = None
        self.epoch = int(epoch)

    def rank_range(self) -> tuple[int, int]:
        return rank_slice(self.num_frames, self.rank, self.world_size, self.equal_ranks)

    def __len__(self) -> int:
        """Samples this rank yields per epoch."""
        lo, hi = self.rank_range()
        return hi - lo

    def worker_counts(self, num_workers: int) -> list[int]:
        """Samples per (logical) worker of this rank for ``num_workers`` (0 counts as 1)."""
        lo, hi = self.rank_range()
        n = max(1, num_workers)
        return [b - a for a, b in (worker_slice(lo, hi, w, n) for w in range(n))]

    def set_resume(self, num_workers: int, skip: list[int], rotation: int) -> None:
        """Resume the current epoch: logical worker ``l`` skips ``skip[l]`` samples; physical worker
        ``j`` plays logical worker ``(rotation + j) mod n``. Used by :class:`ShardLoader`."""
        self._resume = {"num_workers": max(1, num_workers), "skip": list(skip), "rotation": int(rotation)}

    # -- state for in-process iteration ------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Samples consumed by an in-process iteration (``num_workers=0``, no loader)."""
        return {"epoch": self.epoch, "seed": self.seed, "samples_consumed": self._yielded, **self._topology()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._check_topology(state)
        self.epoch = int(state["epoch"])
        self.set_resume(1, [int(state["samples_consumed"])], 0)

    def _topology(self) -> dict[str, Any]:
        return {
            "world_size": self.world_size,
            "num_frames": self.num_frames,
            "shuffle": self.shuffle,
            "equal_ranks": self.equal_ranks,
            "shuffle_buffer": self.shuffle_buffer,
        }

    def _check_topology(self, state: dict[str, Any]) -> None:
        for k, v in self._topology().items():
            if k in state and state[k] != v:
                raise ValueError(f"cannot resume: the state was taken with {k}={state[k]!r}, this loader has {v!r}")
        if "seed" in state and state["seed"] != self.seed:
            raise ValueError(f"cannot resume: the state was taken with seed={state['seed']}, this loader has {self.seed}")

    # -- iteration ------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Any]:
        info = get_worker_info()
        n = 1 if info is None else info.num_workers
        phys = 0 if info is None else info.id
        resume = self._resume
        skip, rotation = 0, 0
        if resume is not None:
            if resume["num_workers"] != n:
                raise ValueError(f"resume state is for {resume['num_workers']} workers, this loader has {n}")
            rotation = resume["rotation"]
            logical = (rotation + phys) % n
            skip = resume["skip"][logical]
        logical = (rotation + phys) % n
        if info is None:
            self._resume = None
            self._yielded = skip
        lo, hi = worker_slice(*self.rank_range(), logical, n)
        order = row_group_order(len(self._rg_rows), self.seed, self.epoch, self.shuffle)
        return self._generate(order, lo, hi, logical, skip, in_worker=info is not None)

    def _generate(self, order: np.ndarray, lo: int, hi: int, logical: int, skip: int, in_worker: bool) -> Iterator[Any]:
        ends = np.cumsum(self._rg_rows[order])
        starts = ends - self._rg_rows[order]
        positions = buffered_shuffle(lo, hi, self.shuffle_buffer, _rng(self.seed, self.epoch, self.rank, logical, _BUFFER_SALT))
        transform = self._transform or _DefaultTransform(self.cfg, self.normalize)
        # k (index into ``order``) → [first row used, rows used, records or None, rows still to emit]
        cache: dict[int, list[Any]] = {}
        files: OrderedDict[int, pq.ParquetFile] = OrderedDict()
        emitted = 0
        for g in positions:
            k = int(np.searchsorted(ends, g, side="right"))
            rg = int(order[k])
            row = int(g - starts[k])
            entry = cache.get(k)
            if entry is None:
                a, b = max(lo, int(starts[k])), min(hi, int(ends[k]))
                entry = cache[k] = [a - int(starts[k]), b - a, None, b - a]
            if emitted >= skip:
                try:
                    if entry[2] is None:
                        entry[2] = self._read_rows(rg, entry[0], entry[1], files)
                    rec = entry[2][row - entry[0]]
                    frame = int(self._rg_first[rg] + row)
                    rng = _rng(self.seed, self.epoch, frame) if self.augment else None
                    try:
                        sample = transform(rec, rng)
                    except (SampleError, DataFormatError, ValueError, KeyError, IndexError) as exc:
                        raise ShardError(f"{self._where(rg, row)} frame {rec.frame_id!r}: {exc}") from None
                except ShardError as exc:
                    if in_worker:
                        yield LoaderErrorItem(str(exc))
                        return
                    raise
            entry[3] -= 1
            if entry[3] == 0:
                del cache[k]
            emitted += 1
            if emitted > skip:
                if not in_worker:
                    self._yielded = emitted
                yield sample

    def _where(self, rg: int, row: int | None = None) -> str:
        path = self._paths[int(self._rg_shard[rg])]
        s = f"{path} (row group {int(self._rg_index[rg])}"
        return s + (f", row {row})" if row is not None else ")")

    def _read_rows(self, rg: int, first: int, count: int, files: OrderedDict) -> list[FrameRecord]:
        """Rows ``first .. first+count-1`` of row group ``rg`` as records (the rows this worker uses)."""
        si = int(self._rg_shard[rg])
        try:
            pf = files.get(si)
            if pf is None:
                path = self._paths[si]
                if not os.path.exists(path):
                    raise ShardError(f"{path}: shard file is missing")
                pf = pq.ParquetFile(path)
                files[si] = pf
                while len(files) > _OPEN_FILES:
                    files.popitem(last=False)
            cols = [c for c in self.columns if c in pf.schema_arrow.names]
            table = pf.read_row_group(int(self._rg_index[rg]), columns=cols)
            return table_to_records(table.slice(first, count))
        except ShardError:
            raise
        except Exception as exc:  # corrupt pages, truncated file, bad nested data
            raise ShardError(f"{self._where(rg)}: cannot read the row group ({type(exc).__name__}: {exc})") from None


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

    def __init__(self, shard_dir: str | Path, cfg: LoaderConfig | None = None, *, augment: bool = False, seed: int = 0) -> None:
        from monojsg.schema import ShardReader

        self.root = Path(shard_dir)
        self.cfg = cfg or LoaderConfig()
        self.builder = TargetBuilder(self.cfg)
        self.augment = augment
        self.seed = seed
        try:
            self.reader = ShardReader(self.root, columns=LOADER_COLUMNS)
        except FileNotFoundError as exc:
            raise ShardError(f"{exc.filename}: shard file is missing") from None
        self._ends = np.cumsum([s.num_rows for s in self.reader.manifest.shards])

    @property
    def frame_ids(self) -> list[str]:
        return self.reader.frame_ids

    def __len__(self) -> int:
        return len(self.reader)

    def _shard_path(self, i: int) -> Path:
        si = int(np.searchsorted(self._ends, i, side="right"))
        return self.root / self.reader.manifest.shards[si].file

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
        rng = _rng(self.seed, 0, i) if self.augment else None
        try:
            return self.builder(rec, rng=rng)
        except (SampleError, DataFormatError, ValueError, KeyError, IndexError) as exc:
            raise ShardError(f"{self._shard_path(i)} frame {rec.frame_id!r}: {exc}") from None


# --- collation and the loader ------------------------------------------------------------------


def collate(samples: list[Any]) -> Any:
    """Stack samples of the batch contract (every per-object field is already padded to ``K``).

    In a worker the stacked tensors are allocated in shared memory (``default_collate``), and
    ``frame_id`` becomes a ``list[str]``. Samples in transport form (a :class:`TargetBuilder` with
    ``normalize=False``) stay so: :class:`ShardLoader` finishes each batch
    (:func:`~monojsg.datasets.targets.finish_batch`). An error item from a worker is passed
    through so that :class:`ShardLoader` raises it in the main process.
    """
    for s in samples:
        if isinstance(s, LoaderErrorItem):
            return s
    return default_collate(samples)


_ALIGN = 64  # byte alignment of each field in a packed batch


@dataclass
class PackedBatch:
    """A collated batch in **one** shared-memory buffer, as a worker sends it.

    Each tensor a worker returns is its own shared-memory segment with its own file descriptor to
    pass and map; a batch of the contract has ~25. Packing them into one ``uint8`` buffer (fields
    at aligned offsets, unpacked in the main process as zero-copy views) measured ~2× faster
    transfer on KITTI-sized batches. ``pin_memory()`` pins the single buffer.
    """

    buffer: torch.Tensor
    layout: list[tuple[str, torch.dtype, tuple[int, ...], int]]
    other: dict[str, Any]

    def pin_memory(self) -> PackedBatch:
        return PackedBatch(self.buffer.pin_memory(), self.layout, self.other)

    def unpack(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name, dtype, shape, off in self.layout:
            n = math.prod(shape) * torch.empty(0, dtype=dtype).element_size()
            out[name] = self.buffer[off : off + n].view(dtype).view(shape)
        out.update(self.other)
        return out


def packed_collate(samples: list[Any]) -> Any:
    """:func:`collate` into one shared-memory buffer (:class:`PackedBatch`) when run in a worker."""
    for s in samples:
        if isinstance(s, LoaderErrorItem):
            return s
    first = samples[0]
    if get_worker_info() is None or not isinstance(first, dict):
        return collate(samples)
    layout, other, off = [], {}, 0
    for k, v in first.items():
        if torch.is_tensor(v):
            shape = (len(samples), *v.shape)
            layout.append((k, v.dtype, shape, off))
            off += -(-math.prod(shape) * v.element_size() // _ALIGN) * _ALIGN
        else:
            other[k] = default_collate([s[k] for s in samples])
    elem = torch.empty(0, dtype=torch.uint8)
    buffer = elem.new(elem._typed_storage()._new_shared(max(off, 1), device=elem.device)).resize_(max(off, 1))
    batch = PackedBatch(buffer, layout, other)
    views = batch.unpack()
    for k, *_ in layout:
        torch.stack([s[k] for s in samples], out=views[k])
    return batch


class ShardLoader(DataLoader):
    """A ``DataLoader`` over a :class:`ShardStream` that can resume mid-epoch exactly.

    ``state_dict()`` holds the epoch and the number of batches this rank has consumed (plus the
    topology, checked on load). ``load_state_dict(state)`` makes the next ``iter()`` continue the
    epoch where the state was taken. ``set_epoch(e)`` before each epoch, as with
    ``DistributedSampler``. In DDP every rank consumes the same number of batches, so the state of
    rank 0 resumes every rank. Workers are not persistent (the resume point travels with the
    dataset copy each worker gets).

    ``device``: move every batch there (non-blocking from pinned memory) before normalising, so a
    GPU does the arithmetic. ``normalize=False`` leaves the batch in transport form (``uint8``
    image, narrow slot maps) to the caller: ``finish_batch(batch, cfg)`` on its device.
    """

    def __init__(
        self,
        dataset: ShardStream,
        batch_size: int,
        num_workers: int = 0,
        *,
        drop_last: bool = False,
        device: str | torch.device | None = None,
        normalize: bool = True,
        **kwargs: Any,
    ) -> None:
        kwargs.setdefault("collate_fn", packed_collate)
        kwargs["persistent_workers"] = False
        super().__init__(dataset, batch_size=batch_size, num_workers=num_workers, drop_last=drop_last, **kwargs)
        self.device = None if device is None else torch.device(device)
        self.normalize = bool(normalize)
        self._consumed = 0
        self._pending: int | None = None

    def set_epoch(self, epoch: int) -> None:
        if int(epoch) != self.dataset.epoch:
            self._pending = None
        self.dataset.set_epoch(epoch)

    def batches_per_worker(self) -> list[int]:
        b = self.batch_size
        counts = self.dataset.worker_counts(self.num_workers)
        return [c // b if self.drop_last else math.ceil(c / b) for c in counts]

    def __len__(self) -> int:
        """Exact batches per epoch (each worker batches its own samples)."""
        return sum(self.batches_per_worker())

    def state_dict(self) -> dict[str, Any]:
        return {
            "epoch": self.dataset.epoch,
            "seed": self.dataset.seed,
            "batches_consumed": self._consumed,
            "batch_size": self.batch_size,
            "num_workers": self.num_workers,
            "drop_last": self.drop_last,
            **self.dataset._topology(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for k in ("batch_size", "num_workers", "drop_last"):
            if state[k] != getattr(self, k):
                raise ValueError(f"cannot resume: the state was taken with {k}={state[k]!r}, this loader has {getattr(self, k)!r}")
        self.dataset._check_topology(state)
        self.dataset.set_epoch(int(state["epoch"]))
        self._pending = int(state["batches_consumed"])

    def __iter__(self) -> Iterator[Any]:
        start = self._pending or 0
        self._pending = None
        if start:
            per_worker = self.batches_per_worker()
            taken, nxt = simulate_round_robin(per_worker, start)
            self.dataset.set_resume(self.num_workers, [t * self.batch_size for t in taken], nxt)
        else:
            self.dataset._resume = None
        it = super().__iter__()  # workers take their copy of the dataset (and resume point) here
        self.dataset._resume = None
        return self._batches(it, start)

    def _finish(self, batch: Any) -> Any:
        """Move the batch to ``device`` (if given; non-blocking from pinned memory), then normalise a
        ``uint8`` image batch there: the batch contract's ``float32`` ImageNet-normalised image."""
        if isinstance(batch, PackedBatch):
            batch = batch.unpack()
        if not isinstance(batch, dict):
            return batch
        if self.device is not None:
            nb = self.pin_memory and self.device.type == "cuda"
            batch = {k: (v.to(self.device, non_blocking=nb) if torch.is_tensor(v) else v) for k, v in batch.items()}
        if self.normalize:
            batch = finish_batch(batch, self.dataset.cfg)
        return batch

    def _batches(self, it: Iterator[Any], start: int) -> Iterator[Any]:
        self._consumed = start
        for batch in it:
            if isinstance(batch, LoaderErrorItem):
                raise ShardError(batch.message)
            self._consumed += 1
            yield self._finish(batch)
        self._consumed = 0


def build_loader(
    shard_dir: str | Path,
    cfg: LoaderConfig | None = None,
    batch_size: int = 8,
    num_workers: int = 2,
    shuffle: bool = True,
    seed: int = 0,
    *,
    drop_last: bool | None = None,
    pin_memory: bool | None = None,
    rank: int | None = None,
    world_size: int | None = None,
    shuffle_buffer: int = DEFAULT_SHUFFLE_BUFFER,
    augment: bool | None = None,
    prefetch_factor: int | None = None,
    device: str | torch.device | None = None,
    normalize: bool = True,
) -> ShardLoader:
    """A :class:`ShardLoader` over :class:`ShardStream` (rank / world size from ``torch.distributed``).

    ``drop_last`` defaults to ``shuffle`` (training); ``pin_memory`` to ``torch.cuda.is_available()``.
    Images travel from the workers as ``uint8`` (a quarter of the bytes) and are normalised per
    batch in the main process, or on ``device`` when given (the batch is moved there first,
    non-blocking from pinned memory, so a GPU does the arithmetic).
    """
    ds = ShardStream(
        shard_dir,
        cfg,
        shuffle=shuffle,
        seed=seed,
        augment=augment,
        shuffle_buffer=shuffle_buffer,
        rank=rank,
        world_size=world_size,
        normalize=False,
    )
    kwargs: dict[str, Any] = {}
    if num_workers > 0 and prefetch_factor is not None:
        kwargs["prefetch_factor"] = prefetch_factor
    return ShardLoader(
        ds,
        batch_size=batch_size,
        num_workers=num_workers,
        drop_last=shuffle if drop_last is None else drop_last,
        pin_memory=torch.cuda.is_available() if pin_memory is None else pin_memory,
        device=device,
        normalize=normalize,
        **kwargs,
    )
