"""The training loader: :class:`ShardLoader` (``DataLoader`` with a topology-free resume) and :func:`build_loader`.

Resume: the state is the epoch and, for each canonical partition, how many samples of its stream
the run has consumed (derived from the number of batches every rank has consumed: in DDP the same
on every rank, so rank 0's state covers all). A state taken with any ``(world_size, num_workers,
batch_size)`` resumes with any other whose ``world_size × workers`` divides the canonical partition
count: each process continues its partitions after their offsets (:mod:`monojsg.datasets.plan`).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from monojsg.schema import ShardError

from .config import LoaderConfig, StreamConfig
from .dataset import ShardStream
from .targets import finish_batch
from .transport import LoaderErrorItem, PackedBatch, packed_collate

#: Version of :meth:`ShardLoader.state_dict` (3: per-partition offsets of canonical partitions; 2, a
#: global position of a sequence every process read from, is refused).
STATE_FORMAT = 3


class ShardLoader(DataLoader):
    """A ``DataLoader`` over a :class:`ShardStream` that resumes mid-epoch exactly, on any topology.

    ``state_dict()`` holds the epoch, the per-partition offsets consumed and their sum ``position``
    (plus what defines the sequence, checked on load: seed, partitions, the manifest's digest; the
    topology it was taken with is informational). ``load_state_dict(state)`` makes the next
    ``iter()`` continue the epoch from there, with this loader's world size, workers and batch size
    (``world_size × workers`` must divide the canonical partition count). ``set_epoch(e)`` before
    each epoch, as with ``DistributedSampler``. Workers are persistent by default
    (``persistent_workers``): the epoch and the resume offsets reach them through shared memory.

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
        persistent_workers: bool = True,
        **kwargs: Any,
    ) -> None:
        kwargs.setdefault("collate_fn", packed_collate)
        dataset.configure(batch_size, drop_last, num_workers)
        super().__init__(dataset, batch_size=batch_size, num_workers=num_workers, drop_last=drop_last,
                         persistent_workers=bool(persistent_workers and num_workers > 0), **kwargs)  # fmt: skip
        self.device = None if device is None else torch.device(device)
        self.normalize = bool(normalize)
        self._start: np.ndarray | None = None
        self._consumed = 0
        self._pending: np.ndarray | None = None

    def set_epoch(self, epoch: int) -> None:
        if int(epoch) != self.dataset.epoch:
            self._pending = None
        self.dataset.set_epoch(epoch)

    def __len__(self) -> int:
        """Batches of this rank in a whole epoch."""
        return len(self.dataset.schedule(np.zeros(self.dataset.partitions, np.int64)))

    def offsets(self) -> np.ndarray:
        """``[C]`` samples of each canonical partition consumed so far this epoch (by every rank together)."""
        if self._pending is not None:
            return self._pending
        if self._start is None:
            return np.zeros(self.dataset.partitions, np.int64)
        return self.dataset.consumed(self._start, self._consumed)

    def position(self) -> int:
        """Samples of the epoch consumed so far (by every rank together)."""
        return int(self.offsets().sum())

    def state_dict(self) -> dict[str, Any]:
        ds = self.dataset
        off = self.offsets()
        return {
            "format": STATE_FORMAT,
            "epoch": ds.epoch,
            "position": int(off.sum()),
            "offsets": off.tolist(),
            **ds.sequence_key(),
            # the topology it was taken with (not required to match)
            "batch_size": self.batch_size,
            "world_size": ds.world_size,
            "num_workers": self.num_workers,
            "drop_last": self.drop_last,
            "equal_ranks": ds.equal_ranks,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        ds = self.dataset
        ds.check_sequence_key(state)
        ds.set_epoch(int(state["epoch"]))
        off = np.asarray(state["offsets"], np.int64)
        ds.set_resume(off)  # checks the offsets against the epoch's partitions
        ds.topology().check(ds.partitions)
        self._pending = off

    def __iter__(self) -> Iterator[Any]:
        ds = self.dataset
        ds.topology().check(ds.partitions)  # before any worker starts
        start = self._pending if self._pending is not None else np.zeros(ds.partitions, np.int64)
        self._pending = None
        ds.set_resume(start)  # workers read it when they start this iteration
        it = super().__iter__()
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

    def _batches(self, it: Iterator[Any], start: np.ndarray) -> Iterator[Any]:
        self._start, self._consumed = start, 0
        for batch in it:
            if isinstance(batch, LoaderErrorItem):
                raise ShardError(batch.message)
            self._consumed += 1
            yield self._finish(batch)
        self._start, self._consumed = None, 0


def build_loader(
    shard_dir: str | os.PathLike[str],
    cfg: LoaderConfig | None = None,
    batch_size: int = 8,
    num_workers: int = 2,
    shuffle: bool = True,
    seed: int = 0,
    *,
    stream: StreamConfig | None = None,
    drop_last: bool | None = None,
    pin_memory: bool | None = None,
    rank: int | None = None,
    world_size: int | None = None,
    equal_ranks: bool | None = None,
    shuffle_row_groups: int | None = None,
    shuffle_buffer: int | None = None,
    augment: bool | None = None,
    prefetch_factor: int | None = None,
    device: str | torch.device | None = None,
    normalize: bool = True,
    split: str | None = None,
) -> ShardLoader:
    """A :class:`ShardLoader` over :class:`ShardStream` (rank / world size from ``torch.distributed``).

    ``drop_last`` defaults to ``shuffle`` (training); ``pin_memory`` to ``torch.cuda.is_available()``.
    Images travel from the workers as ``uint8`` (a quarter of the bytes) and are normalised per
    batch in the main process, or on ``device`` when given (the batch is moved there first,
    non-blocking from pinned memory, so a GPU does the arithmetic).
    """
    sc = stream or StreamConfig()
    drop = shuffle if drop_last is None else drop_last
    ds = ShardStream(
        shard_dir,
        cfg,
        shuffle=shuffle,
        seed=seed,
        augment=augment,
        stream=sc,
        shuffle_row_groups=shuffle_row_groups,
        shuffle_buffer=shuffle_buffer,
        rank=rank,
        world_size=world_size,
        equal_ranks=equal_ranks,
        batch_size=batch_size,
        drop_last=drop,
        normalize=False,
        split=split,
    )
    kwargs: dict[str, Any] = {}
    if num_workers > 0 and prefetch_factor is not None:
        kwargs["prefetch_factor"] = prefetch_factor
    return ShardLoader(
        ds,
        batch_size=batch_size,
        num_workers=num_workers,
        drop_last=drop,
        pin_memory=torch.cuda.is_available() if pin_memory is None else pin_memory,
        device=device,
        normalize=normalize,
        persistent_workers=sc.persistent_workers,
        **kwargs,
    )
