"""``monojsg preprocess waymo``: Waymo segments → schema-v1 shards, one shard per segment.

The unit of work is a **segment** (≈ 199 frames, 20 s): one worker reads one segment's component
files once each (:class:`~.v2.SegmentReader`, or a v1 TFRecord), converts every
``frame_stride``-th frame (:func:`~.frame.convert_frame`) and streams the rows into its shard
(:class:`monojsg.schema.ShardWriter`, atomic rename). Memory per worker is bounded by one segment's
in-camera points plus one row group. The parent collects results and rewrites ``manifest.json``
after every segment, so a killed job leaves only complete shards; ``resume`` keeps every shard
whose manifest entry still matches (same config, code version, sha256 on disk) and redoes the rest.
Shards are listed in segment order and each is a pure function of its input, so the output is the
same whatever ``workers``.

Bad input in a segment (a missing component file, components that disagree on the frames, an
unreadable file, a corrupt TFRecord CRC) raises :class:`~.v2.WaymoSegmentError`, which names the
segment and the component. ``on_error="fail"`` stops the job with it; ``"skip"`` records
``{segment, component, file, reason}`` under ``skipped`` in the manifest and goes on.

``backend="ray"`` runs one task per segment on a Ray cluster (``ray.init(address=...)``; optional
extra ``monojsg[ray]``); the output directory must be visible to every node.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import resource
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from monojsg import __version__
from monojsg.geometry import DataFormatError
from monojsg.schema import DEFAULT_ROW_GROUP_FRAMES, Manifest, ShardEntry, ShardError, ShardWriter, sha256_file

from ..job import summarize_shards
from ..noc import DEFAULT_MARGIN
from .frame import CAMERA_NAMES, DEFAULT_MIN_LIDAR_POINTS, NoLidarFrames, convert_frame
from .tfrecord import TFRecordError
from .v2 import SegmentReader, WaymoSegmentError, list_segments

SPLITS = ("training", "validation", "testing")
FORMATS = ("v2", "v1")
BACKENDS = ("local", "ray")
ON_ERROR_CHOICES = ("fail", "skip")


class WaymoJobError(RuntimeError):
    """The job stopped on bad input; the message names the segment and the component."""


@dataclass(frozen=True)
class SegmentTask:
    """Everything a worker needs to convert one segment (picklable)."""

    fmt: str
    root: str
    split: str
    segment: str
    source: str  # v1: the TFRecord file; v2: the root
    out_file: str
    camera_name: int
    frame_stride: int
    returns: tuple[int, ...]
    margin: float
    min_lidar_points: int
    keep_lidar: bool
    row_group_frames: int


@dataclass
class SegmentResult:
    segment: str
    file: str | None = None
    frame_ids: list[str] = field(default_factory=list)
    num_rows: int = 0
    num_row_groups: int = 0
    sha256: str = ""
    error: dict[str, Any] | None = None
    wall_s: float = 0.0
    peak_rss_mb: float = 0.0
    pid: int = 0
    frames_without_lidar: int = 0  # frames with no lidar point in the camera (warned once per segment)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _frames(task: SegmentTask):
    if task.fmt == "v2":
        reader = SegmentReader(task.root, task.split, task.segment, task.camera_name, task.returns)
        yield from reader.frames(task.frame_stride)
    else:
        from .v1 import iter_segment_frames

        for _i, frame in iter_segment_frames(task.source, task.camera_name, task.frame_stride, task.returns):
            yield frame


def convert_segment(task: SegmentTask) -> SegmentResult:
    """Convert one segment into its shard. Bad input is returned as ``error`` (never raised) so the
    parent decides; anything else is a bug and propagates."""
    t0 = time.perf_counter()
    out = Path(task.out_file)
    res = SegmentResult(segment=task.segment, pid=os.getpid())
    writer = ShardWriter(out, row_group_frames=task.row_group_frames)
    no_lidar = NoLidarFrames(task.segment, task.camera_name)
    try:
        for frame in _frames(task):
            rec = convert_frame(frame, task.split, task.margin, task.min_lidar_points, task.keep_lidar)
            no_lidar.observe(rec, len(frame.points_vehicle))
            writer.write(rec)
        res.frames_without_lidar = no_lidar.count
        res.sha256 = writer.close()
        res.file, res.frame_ids = out.name, list(writer.frame_ids)
        res.num_rows, res.num_row_groups = writer.num_rows, writer.num_row_groups
    except WaymoSegmentError as exc:
        writer.abort()
        res.error = {"segment": task.segment, "component": exc.component, "file": exc.path, "reason": str(exc)}
    except TFRecordError as exc:
        writer.abort()
        err = WaymoSegmentError(task.segment, "tfrecord", exc.path, exc.message)
        res.error = {"segment": task.segment, "component": "tfrecord", "file": exc.path, "reason": str(err)}
    except (DataFormatError, OSError) as exc:
        writer.abort()
        path = getattr(exc, "path", None) or getattr(exc, "filename", None)
        err = WaymoSegmentError(task.segment, None, path, getattr(exc, "message", None) or str(exc))
        res.error = {"segment": task.segment, "component": None, "file": None if path is None else str(path),
                     "reason": str(err)}
    except BaseException:
        writer.abort()
        raise
    res.wall_s = time.perf_counter() - t0
    res.peak_rss_mb = _peak_rss_mb()
    return res


def _run_local(tasks: Sequence[SegmentTask], workers: int) -> Iterator[SegmentResult]:
    if workers <= 1:
        for t in tasks:
            yield convert_segment(t)
        return
    ctx = mp.get_context("spawn")  # no fork: the parent may hold pyarrow / BLAS threads
    with ctx.Pool(processes=workers, maxtasksperchild=None) as pool:
        yield from pool.imap_unordered(convert_segment, tasks, chunksize=1)


def _run_ray(tasks: Sequence[SegmentTask], address: str | None) -> Iterator[SegmentResult]:
    try:
        import ray
    except ImportError:
        raise WaymoJobError("--backend ray needs Ray: pip install 'monojsg[ray]'") from None
    if not ray.is_initialized():
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    remote = ray.remote(num_cpus=1)(convert_segment)
    pending = [remote.remote(t) for t in tasks]
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        yield ray.get(done[0])


def _v1_files(root: Path, split: str) -> list[Path]:
    base = root / split if (root / split).is_dir() else root
    return sorted(base.glob("*.tfrecord"))


def plan_segments(root: str | Path, split: str, fmt: str) -> list[tuple[str, str]]:
    """``(segment, source)`` pairs of a split, sorted by segment."""
    root = Path(root)
    if fmt == "v2":
        return [(s, str(root)) for s in list_segments(root, split)]
    from .v1 import segment_name_of

    return sorted((segment_name_of(p), str(p)) for p in _v1_files(root, split))


def preprocess_waymo(
    root_path: str | Path,
    out_dir: str | Path,
    split: str = "training",
    *,
    fmt: str = "v2",
    camera: str = "FRONT",
    frame_stride: int = 1,
    workers: int = 1,
    resume: bool = False,
    on_error: str = "fail",
    margin: float = DEFAULT_MARGIN,
    returns: Sequence[int] = (1, 2),
    min_lidar_points: int = DEFAULT_MIN_LIDAR_POINTS,
    keep_lidar: bool = True,
    backend: str = "local",
    ray_address: str | None = None,
    segments: Sequence[str] | None = None,
    row_group_frames: int = DEFAULT_ROW_GROUP_FRAMES,
    progress: bool = True,
) -> dict[str, Any]:
    """Convert a Waymo split into shards under ``out_dir``; returns the summary (also in the manifest).

    Args:
        root_path: v2: the folder holding ``<split>/<component>/<segment>.parquet``; v1: the folder of
            ``*.tfrecord`` segments (or its ``<split>/`` sub-folder).
        split: ``training`` / ``validation`` / ``testing`` (any name of a sub-folder is accepted).
        fmt: ``"v2"`` (Parquet) or ``"v1"`` (TFRecord).
        camera: camera name (``FRONT`` …).
        frame_stride: keep every ``frame_stride``-th frame of each segment in time order (the paper
            trains on every 3rd training frame and evaluates on all validation frames).
        workers: segments converted in parallel (processes).
        resume: keep the shards of a previous run whose manifest entry still matches.
        on_error: ``"fail"`` or ``"skip"`` (record the segment in the manifest and go on).
        margin: total enlargement of each box for NOC samples (m), as KITTI.
        returns: range-image returns to use.
        min_lidar_points: drop boxes with fewer lidar points (Waymo's count).
        keep_lidar: store ``lidar_xyz`` (every z-buffered in-image point).
        backend: ``"local"`` (processes) or ``"ray"`` (one task per segment on ``ray_address``).
        segments: convert only these segments.
    Raises:
        WaymoJobError naming the segment and the component with ``on_error="fail"``.
    """
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    if on_error not in ON_ERROR_CHOICES:
        raise ValueError(f"on_error must be one of {ON_ERROR_CHOICES}, got {on_error!r}")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if camera.upper() not in CAMERA_NAMES or camera.upper() == "UNKNOWN":
        raise ValueError(f"unknown camera {camera!r}; one of {[c for c in CAMERA_NAMES if c != 'UNKNOWN']}")
    if frame_stride < 1:
        raise ValueError("frame_stride must be ≥ 1")
    t0 = time.perf_counter()
    root = Path(root_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if fmt == "v2" and not (root / split).is_dir():
        raise WaymoJobError(f"{root / split}: split folder not found (expected <root>/{split}/<component>/<segment>.parquet)")
    planned = plan_segments(root, split, fmt)
    if segments is not None:
        want = set(segments)
        planned = [p for p in planned if p[0] in want]
    if not planned:
        raise WaymoJobError(f"{root}: no Waymo {fmt} segments found for split {split!r}")

    config = {"format": fmt, "camera": camera.upper(), "frame_stride": int(frame_stride), "margin": float(margin),
              "returns": [int(r) for r in returns], "min_lidar_points": int(min_lidar_points),
              "keep_lidar": bool(keep_lidar), "row_group_frames": int(row_group_frames)}
    manifest = Manifest(dataset="waymo", split=split, config=config, code_version=__version__)
    old = _old_manifest(out) if resume else None
    kept: dict[str, ShardEntry] = {}
    tasks: list[SegmentTask] = []
    for seg, source in planned:
        fname = f"waymo-{split}-{seg}.parquet"
        entry = _reusable(old, out, fname, config)
        if entry is not None:
            kept[seg] = entry
            continue
        tasks.append(SegmentTask(fmt, str(root), split, seg, source, str(out / fname), CAMERA_NAMES[camera.upper()],
                                 int(frame_stride), tuple(int(r) for r in returns), float(margin),
                                 int(min_lidar_points), bool(keep_lidar), int(row_group_frames)))

    done: dict[str, ShardEntry] = dict(kept)
    skipped: dict[str, dict[str, Any]] = {}
    per_worker_rss: dict[int, float] = {}
    frames_done, busy_s = 0, 0.0

    def write_manifest() -> None:
        manifest.shards = [done[s] for s in sorted(done)]
        manifest.skipped = [skipped[s] for s in sorted(skipped)]
        manifest.write(out)

    write_manifest()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(planned), initial=len(kept), unit="segment", desc=f"waymo {split}", dynamic_ncols=True)
    results = _run_ray(tasks, ray_address) if backend == "ray" else _run_local(tasks, workers)
    try:
        for res in results:
            per_worker_rss[res.pid] = max(per_worker_rss.get(res.pid, 0.0), res.peak_rss_mb)
            busy_s += res.wall_s
            if res.error is not None:
                if on_error == "fail":
                    write_manifest()
                    raise WaymoJobError(res.error["reason"])
                skipped[res.segment] = res.error
            else:
                done[res.segment] = ShardEntry(file=res.file, frame_ids=res.frame_ids, num_rows=res.num_rows,
                                               sha256=res.sha256, num_row_groups=res.num_row_groups)
                frames_done += res.num_rows
            write_manifest()
            if bar is not None:
                bar.update(1)
                bar.set_postfix(frames=frames_done, fps=f"{frames_done / max(time.perf_counter() - t0, 1e-9):.1f}")
    finally:
        if bar is not None:
            bar.close()
        if hasattr(results, "close"):
            results.close()

    wall = time.perf_counter() - t0
    summary = summarize_shards(out, manifest)
    summary.update({
        "segments": len(planned),
        "segments_converted": len(done) - len(kept),
        "segments_reused": len(kept),
        "segments_skipped": len(skipped),
        "frames_converted": frames_done,
        "wall_s": round(wall, 3),
        "frames_per_s": round(frames_done / wall, 3) if wall > 0 else None,
        "frames_per_s_per_worker": round(frames_done / busy_s, 3) if busy_s > 0 else None,
        "peak_rss_mb_per_worker": round(max(per_worker_rss.values()), 1) if per_worker_rss else None,
        "skipped": [asdict_safe(s) for s in manifest.skipped],
    })
    manifest.summary = summary
    manifest.write(out)
    return summary


def asdict_safe(x: Any) -> Any:
    return asdict(x) if hasattr(x, "__dataclass_fields__") else x


def _old_manifest(out: Path) -> Manifest | None:
    try:
        return Manifest.read(out)
    except (ShardError, TypeError, KeyError):
        return None


def _reusable(old: Manifest | None, out: Path, fname: str, config: dict[str, Any]) -> ShardEntry | None:
    if old is None or old.config != config or old.code_version != __version__ or old.dataset != "waymo":
        return None
    entry = next((s for s in old.shards if s.file == fname), None)
    if entry is None:
        return None
    path = out / fname
    if not path.is_file() or sha256_file(path) != entry.sha256:
        return None
    return entry
