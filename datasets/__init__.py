"""Streaming shard loader (``monojsg.datasets``): the training input of the detector and refinement.

- :class:`LoaderConfig`: input size, target resolution, object filters, augmentation switches.
- :class:`TargetBuilder`: one :class:`monojsg.schema.FrameRecord` → one sample of the batch contract.
- :mod:`~monojsg.datasets.plan`: the epoch's canonical partitions, their global sequence, and which
  process (rank × worker) owns which partition.
- :class:`ShardStream`: ``IterableDataset`` over row groups, local or remote (:class:`ShardSource`,
  :class:`ShardCache`); :class:`ShardFrames`: map-style access for evaluation and visualisation.
- :func:`collate` (:mod:`~monojsg.datasets.transport`), :class:`ShardLoader` (exact mid-epoch
  resume on any topology), :func:`build_loader`; :class:`StreamConfig` (shuffle, cache, workers).

The batch contract and the resume protocol are documented in ``docs/loader.md``.
"""

from .cache import ShardCache
from .config import (
    DEFAULT_CLASSES,
    DEFAULT_DEPTH_RANGE,
    DEFAULT_FLIP_PROB,
    DEFAULT_MAX_OBJECTS,
    DEFAULT_MIN_BOX_HEIGHT,
    DEFAULT_MIN_VISIBLE_PIXELS,
    DEFAULT_READ_AHEAD,
    DEFAULT_SHUFFLE_BUFFER,
    DEFAULT_SHUFFLE_ROW_GROUPS,
    KITTI_INPUT_SIZE,
    OUTPUT_STRIDE,
    WAYMO_INPUT_SIZE,
    LoaderConfig,
    StreamConfig,
)
from .dataset import ShardFrames, ShardStream
from .loader import ShardLoader, build_loader
from .plan import (
    EpochPlan,
    Topology,
    consumed,
    distinct_per_batch,
    epoch_plan,
    max_open,
    rank_correlation,
    rank_schedule,
    worker_positions,
)
from .source import ShardSource
from .targets import (
    LOADER_COLUMNS,
    FrameView,
    SampleError,
    TargetBuilder,
    content_size,
    decode_image,
    finish_batch,
    gaussian_radius,
    normalize_batch,
)
from .transport import PackedBatch, collate, packed_collate

__all__ = [name for name in dir() if not name.startswith("_")]
