"""``monojsg preprocess waymo``: Waymo segments → schema-v1 shards, one shard per segment.

Only what is Waymo's lives here: planning the segments of a split (:func:`plan_segments`) and the
per-segment converter (:class:`SegmentSource`, run by a worker: it reads one segment's component
files once each with :class:`~.v2.SegmentReader`, or a v1 TFRecord, and converts every
``frame_stride``-th frame with :func:`~.frame.convert_frame`). The job around it — executors
(in-process, local processes with retries of dead workers, Ray), the manifest commit protocol,
resume by fingerprint (config, code, the segment's component files' sizes and mtimes) — is the
engine's (:mod:`monojsg.preprocessing.engine`), the same as for KITTI. Memory per worker is
bounded by one segment's in-camera points plus one row group. Shards are listed in segment order
and each is a pure function of its input, so the output is the same whatever the executor.

Bad input in a segment (a missing component file, components that disagree on the frames, an
unreadable file, a corrupt TFRecord CRC) raises :class:`~.v2.WaymoSegmentError`, which names the
segment and the component. ``on_error="fail"`` stops the job with it; ``"skip"`` records
``{segment, component, file, reason, shard}`` under ``skipped`` in the manifest and goes on.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from monojsg import __version__, storage
from monojsg.geometry import DataFormatError
from monojsg.schema import DEFAULT_ROW_GROUP_FRAMES, FrameRecord

from ..engine import (
    BACKENDS,
    ON_ERROR_CHOICES,
    FrameFailure,
    JobError,
    JobResult,
    ShardTask,
    failure_from,
    job_summary,
    run_job,
    summarize_shards,
)
from ..noc import DEFAULT_MARGIN
from .frame import CAMERA_NAMES, DEFAULT_MIN_LIDAR_POINTS, NoLidarFrames, convert_frame
from .tfrecord import TFRecordError
from .v2 import OPTIONAL, REQUIRED, SegmentReader, WaymoSegmentError, list_segments

SPLITS = ("training", "validation", "testing")
FORMATS = ("v2", "v1")


class WaymoJobError(JobError):
    """The job stopped on bad input; the message names the segment and the component."""


@dataclass
class SegmentSource:
    """The per-segment converter (picklable; runs in a worker): yields the segment's converted frames.

    Bad input anywhere in the segment yields one whole-task :class:`~monojsg.preprocessing.engine.FrameFailure`
    naming the segment and the component; nothing of the segment is kept. Frames with no lidar point
    in the camera are warned about once and counted (:attr:`counts` ``frames_without_lidar``,
    summed into the job summary).
    """

    fmt: str
    root: str
    split: str
    segment: str
    source: str  # v1: the TFRecord file; v2: the root
    camera_name: int
    frame_stride: int
    returns: tuple[int, ...]
    margin: float
    min_lidar_points: int
    keep_lidar: bool
    counts: dict[str, int] = field(default_factory=dict)  # filled while converting (in the worker)

    def _frames(self):
        if self.fmt == "v2":
            reader = SegmentReader(self.root, self.split, self.segment, self.camera_name, self.returns)
            try:
                yield from reader.frames(self.frame_stride)
            finally:
                self.counts["input_bytes_read"] = reader.bytes_read
        else:
            from .v1 import iter_segment_frames

            for _i, frame in iter_segment_frames(self.source, self.camera_name, self.frame_stride, self.returns):
                yield frame

    def _failure(self, component: str | None, path: Any, reason: str, cause: str = "data") -> FrameFailure:
        return FrameFailure(None, None if path is None else str(path), None, reason, whole_task=True,
                            extra={"segment": self.segment, "component": component}, cause=cause)

    def __call__(self) -> Iterator[FrameRecord | FrameFailure]:
        no_lidar = NoLidarFrames(self.segment, self.camera_name)
        self.counts["frames_without_lidar"] = 0
        self.counts["input_bytes_read"] = 0
        try:
            for frame in self._frames():
                rec = convert_frame(frame, self.split, self.margin, self.min_lidar_points, self.keep_lidar)
                no_lidar.observe(rec, len(frame.points_vehicle))
                self.counts["frames_without_lidar"] = no_lidar.count
                yield rec
        except WaymoSegmentError as exc:
            yield self._failure(exc.component, exc.path, str(exc), exc.cause)
        except TFRecordError as exc:
            yield self._failure("tfrecord", exc.path, str(WaymoSegmentError(self.segment, "tfrecord", exc.path,
                                                                            exc.message)))
        except (DataFormatError, OSError) as exc:
            f = failure_from(exc, None)
            err = WaymoSegmentError(self.segment, None, f.file, getattr(exc, "message", None) or str(exc))
            yield self._failure(None, f.file, str(err), f.cause)

    def inputs(self) -> tuple[str, ...]:
        """URIs of the files this segment is read from (their sizes and mtimes go into the fingerprint)."""
        if self.fmt == "v1":
            return (self.source,)
        return tuple(storage.join(self.root, self.split, comp, f"{self.segment}.parquet") for comp in REQUIRED + OPTIONAL)


def _v1_files(root: str, split: str) -> list[str]:
    sub = storage.join(root, split)
    base = sub if storage.exists(sub) and storage.stat(sub) is None else root
    return storage.list_files(base, suffix=".tfrecord")


def plan_segments(root: str | os.PathLike[str], split: str, fmt: str) -> list[tuple[str, str]]:
    """``(segment, source)`` pairs of a split, sorted by segment."""
    root = os.fspath(root)
    if fmt == "v2":
        return [(s, root) for s in list_segments(root, split)]
    from .v1 import segment_name_of

    return sorted((segment_name_of(p), p) for p in _v1_files(root, split))


def preprocess_waymo(
    root_path: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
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
    max_retries: int = 1,
    segments: Sequence[str] | None = None,
    row_group_frames: int = DEFAULT_ROW_GROUP_FRAMES,
    progress: bool = True,
    fingerprint_mode: str = "stat",
    break_lease: bool = False,
    rebuild_manifest: bool = False,
    log=None,
) -> dict[str, Any]:
    """Convert a Waymo split into shards under ``out_dir``; returns the summary (also in the manifest).

    Args:
        root_path: v2: the folder holding ``<split>/<component>/<segment>.parquet``; v1: the folder of
            ``*.tfrecord`` segments (or its ``<split>/`` sub-folder).
        out_dir: output folder or URI.
        split: ``training`` / ``validation`` / ``testing`` (any name of a sub-folder is accepted).
        fmt: ``"v2"`` (Parquet) or ``"v1"`` (TFRecord).
        camera: camera name (``FRONT`` …).
        frame_stride: keep every ``frame_stride``-th frame of each segment in time order (the paper
            trains on every 3rd training frame and evaluates on all validation frames).
        workers: 1 converts in this process; more: segments in parallel (processes, or the CPUs of a
            local Ray instance).
        resume: reuse the shards whose fingerprint matches (config, code, the segment's files);
            logs what is reused and why the rest is redone.
        on_error: ``"fail"`` or ``"skip"`` (record the segment in the manifest and go on).
        margin: total enlargement of each box for NOC samples (m), as KITTI.
        returns: range-image returns to use.
        min_lidar_points: drop boxes with fewer lidar points (Waymo's count).
        keep_lidar: store ``lidar_xyz`` (every z-buffered in-image point).
        backend: ``"local"`` or ``"ray"`` (one task per segment; ``ray_address``: a running cluster).
        max_retries: retries of a segment whose worker died.
        segments: convert only these segments: their entries are added to or replaced in the split's
            manifest, every other segment's entry is kept (the manifest's config must be this one).
        fingerprint_mode, break_lease, rebuild_manifest: see :func:`~monojsg.preprocessing.engine.run_job`.
    Raises:
        WaymoJobError naming the segment and the component with ``on_error="fail"``;
        :class:`~monojsg.preprocessing.engine.JobError` for a dead worker after its retries.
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
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    root = os.fspath(root_path)
    split_dir = storage.join(root, split)
    if fmt == "v2" and not storage.exists(split_dir):
        raise WaymoJobError(f"{split_dir}: split folder not found (expected <root>/{split}/<component>/<segment>.parquet)")
    planned = plan_segments(root, split, fmt)
    if segments is not None:
        want = set(segments)
        unknown = sorted(want - {p[0] for p in planned})
        if unknown:
            raise WaymoJobError(f"{root}: --segments names segment(s) not in split {split!r}: {', '.join(unknown)}")
        planned = [p for p in planned if p[0] in want]
    if not planned:
        raise WaymoJobError(f"{root}: no Waymo {fmt} segments found for split {split!r}")

    config = {"format": fmt, "camera": camera.upper(), "frame_stride": int(frame_stride), "margin": float(margin),
              "returns": [int(r) for r in returns], "min_lidar_points": int(min_lidar_points),
              "keep_lidar": bool(keep_lidar), "row_group_frames": int(row_group_frames)}
    tasks = []
    for seg, source in planned:
        src = SegmentSource(fmt, root, split, seg, source, CAMERA_NAMES[camera.upper()], int(frame_stride),
                            tuple(int(r) for r in returns), float(margin), int(min_lidar_points), bool(keep_lidar))
        tasks.append(ShardTask(f"waymo-{split}-{seg}.parquet", f"segment {seg}", src, src.inputs()))
    def summarize(res: JobResult) -> dict[str, Any]:
        summary = summarize_shards(out_dir, res.manifest, known=res.object_stats)
        summary.update(job_summary(res))
        wall = time.perf_counter() - t0
        seg_skipped = [s for s in res.skipped if s.get("frame_id") is None]
        summary["frames_without_lidar"] = res.counts.get("frames_without_lidar", 0)  # converted in this run
        read = res.counts.get("input_bytes_read", 0)
        summary.update({
            "segments": len(planned),
            "segments_in_manifest": len(res.manifest.shards),
            "segments_converted": res.shards_written,
            "segments_reused": res.shards_reused,
            "segments_skipped": len(seg_skipped),
            "wall_s": round(wall, 3),
            "frames_per_s": round(res.frames_converted / wall, 3) if wall > 0 and res.frames_converted else None,
            # the v2 reader's own count of the bytes it asked of the segments' files (the bucket read volume)
            "input_mb_read": round(read / 2**20, 3),
            "input_mb_read_per_frame": round(read / 2**20 / res.frames_converted, 3) if res.frames_converted else None,
            "skipped": list(res.skipped),
            "manifest": res.manifest.file_name,
        })
        return summary

    try:
        res = run_job(out_dir, tasks, dataset="waymo", split=split, config=config, input_root=root,
                      workers=workers, backend=backend, ray_address=ray_address, max_retries=max_retries,
                      resume=resume, on_error=on_error, progress=progress, desc=f"waymo {split}",
                      code_version=__version__, row_group_frames=row_group_frames, partial=segments is not None,
                      fingerprint_mode=fingerprint_mode, break_lease=break_lease, rebuild_manifest=rebuild_manifest,
                      summarize=summarize, log=log)
    except WaymoJobError:
        raise
    except JobError as exc:  # every message names the segment (bad input, dead worker, bug)
        raise WaymoJobError(str(exc)) from None
    summary = res.summary
    return summary
