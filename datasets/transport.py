"""The transport from workers to the main process: collation, one shared-memory buffer per batch, error items.

Workers send samples in *transport form* (``TargetBuilder(normalize=False)``: ``uint8`` image,
narrow slot maps); each worker batch is packed into one shared-memory buffer (:class:`PackedBatch`)
and :class:`~monojsg.datasets.loader.ShardLoader` turns it into the batch contract
(:func:`~monojsg.datasets.targets.finish_batch`). A worker that hits a bad frame sends a
:class:`LoaderErrorItem` instead of a traceback.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch.utils.data import get_worker_info
from torch.utils.data._utils.collate import default_collate


@dataclass(frozen=True)
class LoaderErrorItem:
    """Sent from a worker instead of a sample: the main process raises it as a clean :class:`ShardError`."""

    message: str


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
