"""Configuration of the shard loader: input geometry, target resolution and object filters.

Every default is a named constant with its source, so that a config file only has to state what
differs from the paper's KITTI setting.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

#: Output stride of the detector heads (CenterNet / MonoDLE, DLA-34 at 1/4 resolution).
OUTPUT_STRIDE = 4
#: KITTI input size ``(H, W)``: images padded right / bottom to 1280×384 (MonoJSG paper, §4.1).
KITTI_INPUT_SIZE = (384, 1280)
#: Waymo input size ``(H, W)``: the 1920×1280 front camera resized to 960×640 (MonoJSG paper, §4.1).
WAYMO_INPUT_SIZE = (640, 960)
#: Maximum objects per image in the padded per-object targets (batch contract; MonoDLE uses 50).
DEFAULT_MAX_OBJECTS = 50
#: Classes of the heatmap, in channel order (KITTI benchmark classes; batch contract C = 3).
DEFAULT_CLASSES = ("Car", "Pedestrian", "Cyclist")
#: Camera-z range (m) of the gravity centre of a trained object; the official MonoJSG code drops
#: objects outside (1, 75) m (``CenterNet3DHead`` target generation).
DEFAULT_DEPTH_RANGE = (1.0, 75.0)
#: Objects whose 2D box is lower than this in the *input* image (px) are dropped: a degenerate
#: box gives no usable size target or Gaussian radius.
DEFAULT_MIN_BOX_HEIGHT = 2.0
#: Minimum area (original px) of an object's visible mask. 0 keeps fully occluded objects, as
#: KITTI labels them and MonoDLE trains on them (lidar-derived masks are empty for far objects).
DEFAULT_MIN_VISIBLE_PIXELS = 0
#: Horizontal flip probability (MonoJSG paper, §4.1: flip is the only augmentation).
DEFAULT_FLIP_PROB = 0.5
#: CenterNet Gaussian radius rule: minimum IoU of a box displaced by the radius (CornerNet, 0.7).
DEFAULT_MIN_OVERLAP = 0.7
#: ImageNet RGB mean / std (torchvision's normalisation of ImageNet-pretrained backbones).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: Photometric jitter ranges (relative), used only when ``photometric=True`` (MonoRUn's
#: ``PhotoMetricDistortion``-style brightness / contrast / saturation).
PHOTOMETRIC_RANGE = 0.2


@dataclass(frozen=True)
class LoaderConfig:
    """How a shard frame becomes a training sample (see ``docs/loader.md``).

    Attributes:
        input_size: ``(H_in, W_in)``, multiples of ``OUTPUT_STRIDE`` and ``noc_stride``. The image is
            scaled by ``s = min(H_in / H, W_in / W)`` (capped at 1 unless ``allow_upscale``),
            keeping its aspect, and padded right / bottom: KITTI (375×1242 into 384×1280) is only
            padded, Waymo (1280×1920 into 640×960) is resized by 0.5.
        noc_stride: stride of the NOC target maps (default 4: ``[H_in/4, W_in/4]``).
        max_objects: ``K``, objects per image in the padded targets (the nearest are kept).
        classes: heatmap classes in channel order; other classes are not trained.
        depth_range: ``(min, max)`` camera z (m) of the gravity centre, exclusive.
        min_box_height: minimum 2D box height in input px.
        min_visible_pixels: minimum visible-mask area in original px.
        flip_prob: probability of the horizontal flip when augmenting.
        photometric: random brightness / contrast / saturation (off by default; not in the paper).
        allow_upscale: let ``s`` exceed 1 for images smaller than the input.
        min_overlap: CenterNet radius rule's minimum overlap.
    """

    input_size: tuple[int, int] = KITTI_INPUT_SIZE
    noc_stride: int = OUTPUT_STRIDE
    max_objects: int = DEFAULT_MAX_OBJECTS
    classes: tuple[str, ...] = DEFAULT_CLASSES
    depth_range: tuple[float, float] = DEFAULT_DEPTH_RANGE
    min_box_height: float = DEFAULT_MIN_BOX_HEIGHT
    min_visible_pixels: int = DEFAULT_MIN_VISIBLE_PIXELS
    flip_prob: float = DEFAULT_FLIP_PROB
    photometric: bool = False
    allow_upscale: bool = False
    min_overlap: float = DEFAULT_MIN_OVERLAP
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        h, w = self.input_size
        for s, name in ((OUTPUT_STRIDE, "the output stride"), (self.noc_stride, "noc_stride")):
            if s <= 0 or h % s or w % s:
                raise ValueError(f"input_size {self.input_size} must be a multiple of {name} ({s})")
        if not 0.0 <= self.flip_prob <= 1.0:
            raise ValueError(f"flip_prob must be in [0, 1], got {self.flip_prob}")
        if self.max_objects <= 0:
            raise ValueError("max_objects must be positive")
        if not self.depth_range[0] < self.depth_range[1]:
            raise ValueError(f"depth_range must be (min, max) with min < max, got {self.depth_range}")
        object.__setattr__(self, "input_size", (int(h), int(w)))
        object.__setattr__(self, "classes", tuple(self.classes))
        object.__setattr__(self, "depth_range", tuple(float(v) for v in self.depth_range))

    @property
    def output_size(self) -> tuple[int, int]:
        """``(H_out, W_out)`` of the heatmap and per-object indices (stride 4)."""
        return self.input_size[0] // OUTPUT_STRIDE, self.input_size[1] // OUTPUT_STRIDE

    @property
    def noc_size(self) -> tuple[int, int]:
        """``(Hn, Wn)`` of the NOC maps."""
        return self.input_size[0] // self.noc_stride, self.input_size[1] // self.noc_stride

    @classmethod
    def kitti(cls, **overrides: Any) -> LoaderConfig:
        """The paper's KITTI setting (pad to 1280×384)."""
        return cls(**{"input_size": KITTI_INPUT_SIZE, **overrides})

    @classmethod
    def waymo(cls, **overrides: Any) -> LoaderConfig:
        """The paper's Waymo setting (resize to 960×640)."""
        return cls(**{"input_size": WAYMO_INPUT_SIZE, **overrides})

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LoaderConfig:
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown loader config keys: {sorted(unknown)}")
        kw = dict(d)
        for k in ("input_size", "classes", "depth_range", "mean", "std"):
            if k in kw:
                kw[k] = tuple(kw[k])
        return cls(**kw)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


#: Row groups a reading process holds open side by side (``shuffle_row_groups``, ``M``): the canonical
#: partition count of a run is ``M × ranks × workers`` of the topology it starts on (unless
#: ``canonical_partitions`` is set), so each process owns ``M`` partitions and interleaves them.
#: Chosen by measurement (``monojsg bench loader --synthetic-segments 16`` prints the table): on
#: Waymo-like shards (16 segments, row groups of 16 consecutive frames) batches of 8 hold about
#: ``min(M, 8)`` distinct segments — 8 is the smallest ``M`` that fills a batch of 8 — and the memory
#: of a worker grows with ``M`` (about ``M + read_ahead`` row groups).
DEFAULT_SHUFFLE_ROW_GROUPS = 8
#: Block-shuffle size (positions) applied on top of the lanes (``shuffle_buffer``, ``B``); 0 is off.
#: The lanes already deal one row of every open row group per ``M`` positions in a random order;
#: a block shuffle over that stratified order only brings repeats back (8 lanes: 7.8 → 6.1
#: segments per batch with ``B = 16``), so it is off by default.
DEFAULT_SHUFFLE_BUFFER = 0
#: Row groups each worker reads ahead of the one it needs now (background thread).
DEFAULT_READ_AHEAD = 2
#: With ``cache_dir``: shards each worker downloads at once ahead of need (a bounded pool). On an
#: object store a download is latency-bound for small shards; several in flight hide it (measured,
#: ``monojsg bench loader --local-s3 --latency-ms 20``, ``docs/loader.md``).
DEFAULT_DOWNLOAD_AHEAD = 4
#: Default bound of the local cache of remote shards (bytes), when ``cache_dir`` is set.
DEFAULT_CACHE_BYTES = 64 << 30


@dataclass(frozen=True)
class StreamConfig:
    """How shards are streamed (``data.loader`` keys of the training config, next to :class:`LoaderConfig`'s).

    Attributes:
        shuffle_row_groups: ``M``, partitions (open row groups) per reading process on the topology
            a run starts on: the canonical partition count is ``M × ranks × workers`` there (memory:
            about ``M + read_ahead`` row groups per worker, ``docs/loader.md``).
        canonical_partitions: ``C``, fixed explicitly (0: ``M × ranks × workers`` of the first run).
            A run resumes on topologies whose ``ranks × workers`` divides ``C``; a process holds
            about ``C / (ranks × workers)`` row groups.
        shuffle_buffer: ``B``, block-shuffle size in positions (0: off).
        read_ahead: row groups read ahead per worker.
        download_ahead: with ``cache_dir``, shards downloaded ahead of need at once, per worker.
        cache_dir: local cache of remote shards (``None``: stream them with range reads).
        cache_bytes: bound of that cache (LRU), shared by every worker and rank of the machine.
        storage_options: passed to :func:`monojsg.storage.resolve` (endpoint, credentials).
        persistent_workers: keep the worker processes across epochs.
        normalize_on_device: when training on CUDA, send the ``uint8`` image and normalise there.
    """

    shuffle_row_groups: int = DEFAULT_SHUFFLE_ROW_GROUPS
    canonical_partitions: int = 0
    shuffle_buffer: int = DEFAULT_SHUFFLE_BUFFER
    read_ahead: int = DEFAULT_READ_AHEAD
    download_ahead: int = DEFAULT_DOWNLOAD_AHEAD
    cache_dir: str | None = None
    cache_bytes: int = DEFAULT_CACHE_BYTES
    storage_options: dict[str, Any] = field(default_factory=dict)
    persistent_workers: bool = True
    normalize_on_device: bool = True

    def __post_init__(self) -> None:
        if self.shuffle_row_groups < 1:
            raise ValueError(f"shuffle_row_groups must be >= 1, got {self.shuffle_row_groups}")
        if self.shuffle_buffer < 0 or self.read_ahead < 0 or self.canonical_partitions < 0:
            raise ValueError("shuffle_buffer, read_ahead and canonical_partitions must be >= 0")
        if self.download_ahead < 1:
            raise ValueError(f"download_ahead must be >= 1, got {self.download_ahead}")
        if self.cache_bytes <= 0:
            raise ValueError(f"cache_bytes must be positive, got {self.cache_bytes}")

    @classmethod
    def keys(cls) -> set[str]:
        return set(cls.__dataclass_fields__)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StreamConfig:
        unknown = set(d) - cls.keys()
        if unknown:
            raise ValueError(f"unknown stream config keys: {sorted(unknown)}")
        kw = dict(d)
        for k in ("shuffle_row_groups", "canonical_partitions", "shuffle_buffer", "read_ahead", "download_ahead", "cache_bytes"):
            if k in kw:
                kw[k] = int(kw[k])
        return cls(**kw)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
