"""The unit of work of a preprocessing job: one :class:`ShardTask` turns its frames into one shard.

A task names its output file (relative to the output folder), the input files whose size and
mtime go into its fingerprint, and a picklable *source*: a callable that yields, in order, a
:class:`~monojsg.schema.FrameRecord` per converted frame or a :class:`FrameFailure` per bad
frame (``whole_task=True``: the whole unit is bad, e.g. a Waymo segment with a missing component).
A source may keep counters in a ``counts`` dict (e.g. frames without lidar); they come back in the
outcome and are summed over the job.

Each failure has a *cause*: ``data`` (the file's content is malformed: permanent until the input's
fingerprint changes), ``io`` (the file could not be read: an ``OSError`` such as permission denied
or a network timeout; retried by every ``--resume``) or ``worker`` (the task killed its worker
``--max-retries`` + 1 times; recorded by the job, see :mod:`.executors`).

A task writes ``<stem>-<job id>.parquet`` (:func:`written_name`): a run never writes a file that an
earlier run wrote, so a redone shard replaces its predecessor only when the manifest is committed.
:func:`run_task` is what a worker runs: it streams the records into a
:class:`~monojsg.schema.ShardWriter` and returns a :class:`TaskOutcome`. A task whose frames were
all skipped writes no file (no 0-row shards).
"""

from __future__ import annotations

import os
import resource
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from monojsg import storage
from monojsg.geometry import DataFormatError
from monojsg.schema import DEFAULT_ROW_GROUP_FRAMES, FrameRecord, ShardEntry, ShardWriter

from .faults import checkpoint

ON_ERROR_CHOICES = ("fail", "skip")
#: Why a frame or task was skipped (see the module docstring).
SKIP_CAUSES = ("data", "io", "worker")
#: Causes that ``--resume`` retries (``data`` waits for the input to change).
RETRIED_CAUSES = ("io", "worker")


def written_name(key: str, job_id: str) -> str:
    """The file a job writes for the planned shard ``key``: ``kitti-train-00003.parquet`` → ``kitti-train-00003-<job>.parquet``."""
    stem = key[: -len(".parquet")] if key.endswith(".parquet") else key
    return f"{stem}-{job_id}.parquet"


class JobError(RuntimeError):
    """The job stopped: bad input with ``on_error='fail'``, a dead worker, or a bug; names the task."""


@dataclass
class FrameFailure:
    """A frame (``frame_id``) or a whole task (``whole_task``) that bad input kept from converting."""

    frame_id: str | None
    file: str | None
    line: int | None
    reason: str
    whole_task: bool = False
    extra: dict[str, Any] = field(default_factory=dict)  # e.g. Waymo's segment and component
    cause: str = "data"  # one of SKIP_CAUSES

    def to_dict(self, shard: str) -> dict[str, Any]:
        return {"frame_id": self.frame_id, "file": self.file, "line": self.line, "reason": self.reason,
                "cause": self.cause, **self.extra, "shard": shard}


def failure_from(exc: BaseException, frame_id: str | None, whole_task: bool = False, **extra: Any) -> FrameFailure:
    """:class:`FrameFailure` of a ``DataFormatError`` (file and line; cause ``data``, or its ``cause``
    attribute) or an ``OSError`` (file; cause ``io``)."""
    if isinstance(exc, DataFormatError):
        return FrameFailure(frame_id, exc.path, exc.line, str(exc), whole_task, extra, getattr(exc, "cause", "data"))
    where = getattr(exc, "filename", None)
    text = str(exc) if isinstance(exc, storage.StorageError) else getattr(exc, "strerror", None) or str(exc)
    reason = text if isinstance(exc, storage.StorageError) else f"{where or frame_id}: {text}"
    return FrameFailure(frame_id, None if where is None else str(where), None, reason, whole_task, extra, "io")


Source = Callable[[], Iterable["FrameRecord | FrameFailure"]]


@dataclass(frozen=True)
class ShardTask:
    """One planned shard.

    Attributes:
        file: shard file name relative to the output folder (unique in the job).
        label: how messages name it (``shard kitti-train-00003.parquet``, ``segment 1005…``).
        source: picklable ``() -> iterable of FrameRecord | FrameFailure`` (runs in the worker).
        inputs: URIs of the input files; their size and mtime are part of the fingerprint.
        frame_ids: the planned frame ids when known up front (KITTI), else empty (Waymo).
        num_frames: frames expected (progress bar), 0 if unknown.
        fingerprint: set by the job before the task runs; stored in the shard's footer.
    """

    file: str
    label: str
    source: Source
    inputs: tuple[str, ...] = ()
    frame_ids: tuple[str, ...] = ()
    num_frames: int = 0
    fingerprint: dict[str, Any] = field(default_factory=dict, compare=False)


@dataclass
class TaskOutcome:
    """What :func:`run_task` did (small and picklable: it crosses processes)."""

    file: str
    entry: ShardEntry | None  # None: no frame converted (no file) or a failure
    skipped: list[dict[str, Any]]
    failure: str | None = None  # on_error="fail" and bad input: the reason (the shard was not written)
    frames: int = 0
    times: dict[str, float] = field(default_factory=dict)  # convert_s, write_s, close_s, cpu_s
    pid: int = 0
    peak_rss_mb: float = 0.0
    read_bytes: int | None = None  # what the task read (its inputs; from an object store: the bytes fetched)
    #: per written object, in shard order: its class and NOC sample count (the job's summary, without reading
    #: the shard back)
    object_classes: list[str] = field(default_factory=list)
    object_num_noc: list[int] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)  # the source's own counters (its ``counts``), summed by the job


def read_bytes_so_far() -> int | None:
    """Bytes this process has asked of read calls (``rchar`` of ``/proc/self/io``; None where absent)."""
    try:
        with open("/proc/self/io") as f:
            for line in f:
                if line.startswith("rchar:"):
                    return int(line.split(":")[1])
    except OSError:
        pass
    return None


def peak_rss_mb() -> float:
    """Peak RSS of this process (MB; Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class FrameFunctionSource:
    """Source of a task whose frames are ids converted one by one by ``fn(frame_id) -> FrameRecord``.

    Bad input (``DataFormatError``: cause ``data``; ``OSError``: cause ``io``) becomes a
    :class:`FrameFailure` of that frame; any other exception is a bug and propagates, naming the frame.
    """

    def __init__(self, fn: Callable[[str], FrameRecord], frame_ids: Sequence[str]) -> None:
        self.fn = fn
        self.frame_ids = tuple(frame_ids)

    def __call__(self) -> Iterator[FrameRecord | FrameFailure]:
        for fid in self.frame_ids:
            try:
                rec = self.fn(fid)
            except (DataFormatError, OSError) as exc:
                yield failure_from(exc, fid)
                continue
            except Exception as exc:
                raise JobError(f"frame {fid}: internal error {type(exc).__name__}: {exc}\n"
                               f"{traceback.format_exc()}") from None
            if rec.frame_id != fid:
                raise JobError(f"frame {fid}: processor returned frame {rec.frame_id!r}")
            yield rec


@dataclass(frozen=True)
class TaskRunner:
    """Picklable ``(task, tick) -> TaskOutcome``: converts one task into its shard under ``out_dir``."""

    out_dir: str
    row_group_frames: int = DEFAULT_ROW_GROUP_FRAMES
    on_error: str = "fail"
    job_id: str = "0" * 12

    def __call__(self, task: ShardTask, tick: Callable[[int], None] | None = None) -> TaskOutcome:
        return run_task(task, self.out_dir, self.row_group_frames, self.on_error, tick, self.job_id)


def run_task(task: ShardTask, out_dir: str, row_group_frames: int = DEFAULT_ROW_GROUP_FRAMES, on_error: str = "fail",
             tick: Callable[[int], None] | None = None, job_id: str = "0" * 12) -> TaskOutcome:
    """Convert one task's frames and write its shard ``out_dir/<written_name(task.file, job_id)>``.

    The shard is committed by :class:`~monojsg.schema.ShardWriter` (atomic locally) with its key,
    fingerprint and skipped frames in its footer; a task that converts no frame, or stops on bad
    input with ``on_error="fail"``, leaves no file.
    """
    cpu0 = time.process_time()
    rchar0 = read_bytes_so_far()
    convert_s = write_s = 0.0
    skipped: list[dict[str, Any]] = []
    name = written_name(task.file, job_id)
    info: dict[str, Any] = {"key": task.file, "fingerprint": task.fingerprint, "skipped": skipped}
    writer = ShardWriter(storage.join(out_dir, name), row_group_frames, info=info)
    outcome = TaskOutcome(task.file, None, skipped, pid=os.getpid())
    items = iter(task.source())
    try:
        while True:
            t0 = time.perf_counter()
            try:
                item = next(items)
            except StopIteration:
                break
            t1 = time.perf_counter()
            convert_s += t1 - t0
            if isinstance(item, FrameFailure):
                if tick is not None and item.frame_id is not None:
                    tick(1)
                if on_error == "fail":
                    writer.abort()
                    outcome.failure = item.reason
                    return outcome
                if item.whole_task:  # the unit is bad as a whole: nothing of it is kept
                    writer.abort()
                    skipped[:] = [item.to_dict(task.file)]
                    return outcome
                skipped.append(item.to_dict(task.file))
                continue
            writer.write(item)
            write_s += time.perf_counter() - t1
            outcome.object_classes.extend(item.obj_class)
            outcome.object_num_noc.extend(int(n) for n in item.obj_num_noc)
            if tick is not None:
                tick(1)
        t2 = time.perf_counter()
        if writer.num_rows == 0:
            writer.abort()  # every frame skipped: no 0-row shard
        else:
            digest = writer.close()
            checkpoint("shard_written")
            outcome.entry = ShardEntry(file=name, frame_ids=list(writer.frame_ids), num_rows=writer.num_rows,
                                       sha256=digest, num_row_groups=writer.num_row_groups,
                                       num_bytes=writer.num_bytes, fingerprint=dict(task.fingerprint), key=task.file)
            outcome.frames = writer.num_rows
        outcome.times = {"convert_s": convert_s, "write_s": write_s, "close_s": time.perf_counter() - t2}
        outcome.counts = dict(getattr(task.source, "counts", None) or {})
    except BaseException:
        writer.abort()
        raise
    finally:
        outcome.times["cpu_s"] = time.process_time() - cpu0
        outcome.peak_rss_mb = peak_rss_mb()
        rchar1 = read_bytes_so_far()
        outcome.read_bytes = None if rchar0 is None or rchar1 is None else rchar1 - rchar0
    return outcome


def plan_frame_shards(
    frame_ids: Sequence[str],
    frames_per_shard: int,
    prefix: str,
    fn: Callable[[str], FrameRecord],
    inputs_of: Callable[[str], Sequence[str]] | None = None,
) -> list[ShardTask]:
    """Cut ``frame_ids`` (in their final order) into tasks ``<prefix>-00000.parquet``, … of ``frames_per_shard``.

    Shard ``i`` always holds the ``i``-th block of ids (minus skipped frames), so the output does
    not depend on the number of workers. ``inputs_of(frame_id)`` lists a frame's input files.
    """
    if frames_per_shard < 1:
        raise ValueError(f"frames_per_shard must be >= 1, got {frames_per_shard}")
    ids = list(frame_ids)
    tasks = []
    for i in range(0, len(ids), frames_per_shard):
        block = tuple(ids[i : i + frames_per_shard])
        file = f"{prefix}-{i // frames_per_shard:05d}.parquet"
        inputs = tuple(u for f in block for u in inputs_of(f)) if inputs_of is not None else ()
        tasks.append(ShardTask(file, f"shard {file} (frames {block[0]}..{block[-1]})", FrameFunctionSource(fn, block),
                               inputs, block, len(block)))
    return tasks
