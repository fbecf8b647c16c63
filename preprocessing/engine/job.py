"""``run_job``: plan → fingerprints → resume decisions → executor → manifest commits, for every dataset.

Used by ``monojsg preprocess kitti`` (one task per block of frames) and ``preprocess waymo`` (one
task per segment)::

    tasks = plan_frame_shards(frame_ids, 128, "kitti-train", process_frame, inputs_of)
    result = run_job(out_dir, tasks, dataset="kitti", split="train", config={...}, prefix="kitti-train-",
                     workers=4, resume=True, on_error="skip")
    result.finish(summary)    # the final manifest, with the summary

Guarantees:

- **Determinism.** A shard is converted and written by one worker from its task alone, so the
  same input gives byte-identical shards whatever the executor and the number of workers.
- **Commit protocol.** ``manifest.json`` is the commit point (:mod:`.commit`): a killed job leaves
  only complete, listed shards; files of this job that the manifest does not list are deleted.
- **Resume by fingerprint** (:mod:`.fingerprint`): with ``resume=True`` a shard is reused only
  when its fingerprint (config, code, schema version, its inputs' sizes and mtimes) equals the
  recorded one, its planned frames are the recorded frames plus the skipped ones, and its file is
  the one written (its size always, its sha256 too for a local folder — on an object store that
  would download every shard, and a listed key is never rewritten by a later run, see :mod:`.commit`). What is reused and why the rest is redone is
  logged and returned.
- **Errors.** ``on_error="fail"``: the first bad frame stops the job with a :class:`JobError`
  naming the file (and line); ``"skip"``: the frame is recorded under ``skipped`` (frame id, file,
  line, reason, shard) and the job goes on. A task whose frames are all skipped writes no file.
  Dead workers: see :mod:`.executors`.
- **Accounting.** Frames converted, skipped and reused are counted apart; frames/s counts
  converted frames only.
"""

from __future__ import annotations

import os
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from monojsg import __version__, storage
from monojsg.schema import DEFAULT_ROW_GROUP_FRAMES, SCHEMA_VERSION, Manifest, ShardEntry, sha256_file

from . import fingerprint as fp
from .commit import ManifestCommitter, read_manifest
from .executors import make_executor
from .tasks import ON_ERROR_CHOICES, JobError, ShardTask, TaskOutcome, TaskRunner


@dataclass
class JobResult:
    """What :func:`run_job` did."""

    manifest: Manifest
    frames_converted: int  # rows written in this run
    frames_skipped: int  # frames recorded as skipped in this run
    frames_reused: int  # rows of the reused shards
    tasks_skipped: int  # whole tasks skipped in this run (a bad Waymo segment)
    shards_written: int
    shards_empty: int  # tasks of this run whose frames were all skipped: no file
    shards_reused: int
    reused: list[str] = field(default_factory=list)
    redone: dict[str, str] = field(default_factory=dict)  # file -> why it was not reused
    skipped: list[dict[str, Any]] = field(default_factory=list)  # all skipped records of the manifest
    deleted: list[str] = field(default_factory=list)  # stale files removed
    retries: list[str] = field(default_factory=list)
    executor: str = ""
    workers: int = 1
    wall_s: float = 0.0
    parent_cpu_s: float = 0.0
    worker_cpu_s: float = 0.0
    times: dict[str, float] = field(default_factory=dict)  # breakdown (see run_job)
    per_worker: dict[int, dict[str, float]] = field(default_factory=dict)  # pid -> frames, busy_s, peak_rss_mb
    read_bytes: int | None = None  # what the tasks read (None where the platform does not count it)
    counts: dict[str, int] = field(default_factory=dict)  # the sources' counters, summed over the tasks of this run
    #: file -> (object classes, NOC counts) of the shards written in this run (see :func:`summarize_shards`)
    object_stats: dict[str, tuple[list[str], list[int]]] = field(default_factory=dict)
    _committer: ManifestCommitter | None = None

    @property
    def frames_per_s(self) -> float | None:
        """Converted frames per second of wall time (None when nothing was converted)."""
        return self.frames_converted / self.wall_s if self.frames_converted and self.wall_s > 0 else None

    @property
    def frames_per_s_per_worker(self) -> float | None:
        """Converted frames per second a worker spent on its tasks (mean over workers)."""
        busy = sum(w["busy_s"] for w in self.per_worker.values())
        return self.frames_converted / busy if self.frames_converted and busy > 0 else None

    @property
    def peak_rss_mb_per_worker(self) -> float | None:
        return max((w["peak_rss_mb"] for w in self.per_worker.values()), default=None)

    def finish(self, summary: dict[str, Any]) -> Manifest:
        """Write the final manifest with ``summary``."""
        assert self._committer is not None
        return self._committer.finish(summary)


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _why_redo(task: ShardTask, want: dict[str, Any], old: Manifest | None, out_dir: str,
              config: dict[str, Any]) -> tuple[str | None, ShardEntry | None, list[dict[str, Any]]]:
    """``(reason, old entry, old skipped records)``; reason None: reuse the shard."""
    if old is None:
        return "no previous manifest", None, []
    entry = next((s for s in old.shards if s.file == task.file), None)
    skipped = [s for s in old.skipped if s.get("shard") == task.file]
    if entry is None and not skipped:
        return "not in the previous manifest", None, []
    have = entry.fingerprint if entry is not None else skipped[0].get("fingerprint")
    why = fp.why_different(have, want)
    if why == "config changed":
        why += " (" + "; ".join(fp.config_changes(old.config, config)) + ")"
    if why is not None:
        return why, None, []
    if task.frame_ids:
        done = [f for f in (entry.frame_ids if entry is not None else [])] + [s["frame_id"] for s in skipped]
        if sorted(done) != sorted(task.frame_ids):
            return "its planned frames changed", None, []
    if entry is not None:
        uri = storage.join(out_dir, task.file)
        st = storage.stat(uri)
        if st is None:
            return "its shard file is missing", None, []
        if entry.num_bytes is not None and st.size != entry.num_bytes:
            return f"its shard file changed since it was written ({st.size} bytes, {entry.num_bytes} listed)", None, []
        if storage.is_local(uri) and sha256_file(uri) != entry.sha256:
            return "its shard file changed since it was written (sha256)", None, []
    return None, entry, skipped


def _resume_report(reused: list[str], reused_frames: int, redone: dict[str, str]) -> list[str]:
    """What ``--resume`` prints: the reused shards, then the redone ones grouped by reason."""
    lines = [f"resume: reusing {len(reused)} shard(s) ({reused_frames} frames) whose fingerprint matches"]
    if redone:
        by = Counter(redone.values())
        lines.append(f"resume: redoing {len(redone)} shard(s):")
        for reason, n in by.most_common():
            names = [f for f, r in redone.items() if r == reason]
            head = ", ".join(names[:3]) + (f", … ({n - 3} more)" if n > 3 else "")
            lines.append(f"  {n} × {reason}: {head}")
    return lines


def run_job(
    out_dir: str | os.PathLike[str],
    tasks: Sequence[ShardTask],
    *,
    dataset: str,
    split: str,
    config: dict[str, Any],
    prefix: str,
    workers: int = 1,
    backend: str = "local",
    ray_address: str | None = None,
    max_retries: int = 1,
    resume: bool = False,
    on_error: str = "fail",
    progress: bool = True,
    desc: str | None = None,
    code_version: str = __version__,
    row_group_frames: int = DEFAULT_ROW_GROUP_FRAMES,
    log: Callable[[str], None] | None = None,
) -> JobResult:
    """Run ``tasks`` into shards + ``manifest.json`` under ``out_dir`` (see the module docstring).

    Args:
        out_dir: output folder or URI (every operation on it goes through :mod:`monojsg.storage`).
        tasks: the plan (output order), e.g. from :func:`~.tasks.plan_frame_shards`.
        dataset, split, config: written to the manifest; ``config`` (JSON-able) is part of every
            shard's fingerprint.
        prefix: file-name prefix of this job's shards (stale ones with it are deleted).
        workers: ``1`` runs in this process; more: worker processes (``local``) or the CPUs of a
            local Ray instance (``ray`` without ``ray_address``).
        backend: ``"local"`` or ``"ray"``.
        max_retries: retries of a task whose worker died.
        resume: reuse the shards whose fingerprint matches; log what is reused and why the rest is redone.
        on_error: ``"fail"`` or ``"skip"``.
        log: where messages go (default: stderr).
    Returns:
        :class:`JobResult`; ``times`` holds ``plan_s`` (fingerprints, resume checks, clean-up),
        ``startup_s`` (executor start), ``first_frame_s`` (from the start of the run to the first
        converted frame), ``run_s``, the workers' summed ``convert_s`` (the source: reading and
        converting frames) / ``write_s`` (validating, encoding, compressing and writing row groups) /
        ``close_s`` (the last row group, fsync, rename) and the parent's ``commit_s`` (manifest
        rewrites, ``commits`` of them).
    Raises:
        JobError: bad input with ``on_error="fail"`` (``file:line: reason``), a dead worker after
        its retries, or a bug; shards finished before stay committed.
    """
    if on_error not in ON_ERROR_CHOICES:
        raise ValueError(f"on_error must be one of {ON_ERROR_CHOICES}, got {on_error!r}")
    log = log or _stderr
    workers = max(1, int(workers))
    out = os.fspath(out_dir)
    files = [t.file for t in tasks]
    if len(set(files)) != len(files):
        raise ValueError("two tasks write the same shard file")
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    storage.makedirs(out)
    config = dict(config)

    # fingerprints
    code_hash, config_hash = fp.code_digest(), fp.config_digest(config)
    stats = fp.stat_inputs([u for t in tasks for u in t.inputs])
    want = {t.file: fp.fingerprint(config_hash, code_hash, fp.inputs_digest(t.inputs, stats)) for t in tasks}

    old = read_manifest(out)
    committer = ManifestCommitter(out, dataset, split, config, code_version, files, prefix)
    reused, redone, reused_frames = [], {}, 0
    for t in tasks:
        if not resume:
            continue
        why, entry, skipped = _why_redo(t, want[t.file], old, out, config)
        if why is None:
            committer.add(t.file, entry, skipped, commit=False)
            reused.append(t.file)
            reused_frames += entry.num_rows if entry is not None else 0
        else:
            redone[t.file] = why
    if resume:
        for line in _resume_report(reused, reused_frames, redone):
            log(line)
    deleted = committer.begin(old)
    reused_set = set(reused)
    todo = [t for t in tasks if t.file not in reused_set]
    plan_s = time.perf_counter() - t0

    res = JobResult(manifest=committer.manifest, frames_converted=0, frames_skipped=0, frames_reused=reused_frames,
                    tasks_skipped=0, shards_written=0, shards_empty=0, shards_reused=len(reused), reused=reused,
                    redone=redone, deleted=deleted, workers=workers, _committer=committer)
    sums = Counter()
    known = all(t.num_frames > 0 for t in todo)
    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=sum(t.num_frames for t in todo) if known else len(todo), unit="frame" if known else "task",
                   desc=desc or f"{dataset} {split}", dynamic_ncols=True, smoothing=0.05)
    t_run = time.perf_counter()
    first_frame = [None]

    def on_tick(n: int) -> None:
        if first_frame[0] is None:
            first_frame[0] = time.perf_counter() - t_run
        if bar is not None and known:
            bar.update(n)

    def on_outcome(task: ShardTask, o: TaskOutcome) -> None:
        if o.failure is not None:
            raise JobError(o.failure)
        if first_frame[0] is None and o.frames:
            first_frame[0] = time.perf_counter() - t_run
        if o.entry is not None:
            o.entry.fingerprint = want[task.file]
            res.shards_written += 1
            res.object_stats[task.file] = (o.object_classes, o.object_num_noc)
        else:
            res.shards_empty += 1
            for s in o.skipped:  # an empty shard's record is its skipped frames: they carry the fingerprint
                s["fingerprint"] = want[task.file]
        res.frames_converted += o.frames
        res.frames_skipped += sum(1 for s in o.skipped if s.get("frame_id") is not None)
        res.tasks_skipped += sum(1 for s in o.skipped if s.get("frame_id") is None)
        for k, v in o.times.items():
            sums[k] += v
        for k, v in o.counts.items():
            res.counts[k] = res.counts.get(k, 0) + int(v)
        if o.read_bytes is not None:
            res.read_bytes = (res.read_bytes or 0) + o.read_bytes
        w = res.per_worker.setdefault(o.pid, {"frames": 0, "busy_s": 0.0, "peak_rss_mb": 0.0})
        w["frames"] += o.frames
        w["busy_s"] += sum(o.times.get(k, 0.0) for k in ("convert_s", "write_s", "close_s"))
        w["peak_rss_mb"] = max(w["peak_rss_mb"], o.peak_rss_mb)
        committer.add(task.file, o.entry, o.skipped)
        if bar is not None:
            if not known:
                bar.update(1)
            bar.set_postfix(frames=res.frames_converted, skipped=res.frames_skipped + res.tasks_skipped, refresh=False)

    executor = make_executor(backend, workers, max_retries, ray_address, log)
    res.executor = executor.name
    startup_s = 0.0
    try:
        if todo:
            ts = time.perf_counter()
            executor.start()
            startup_s = time.perf_counter() - ts
            t_run = time.perf_counter()
            executor.run(todo, TaskRunner(out, row_group_frames, on_error), on_outcome, on_tick,
                         lambda: committer.flush(force=False))
    finally:
        if bar is not None:
            bar.close()
        # Shards cut short by an error or an interrupt: their temporary files, and a shard a worker
        # completed after the parent stopped listening (its outcome never arrived, so the manifest
        # does not list it). The workers have stopped by now, so nothing writes these names any more;
        # one listing of the folder finds them, and the folder then holds exactly what the manifest
        # lists. The manifest's own list decides (an interrupt can land between recording an outcome
        # and the bookkeeping after it).
        listed = set(committer.entries)  # what the flush below writes (manifest.shards lags behind it)
        unfinished = {t.file for t in todo if t.file not in listed}
        if unfinished:
            for f in storage.list_files(out):
                name = f.replace("\\", "/").rsplit("/", 1)[-1]
                if name in unfinished or (name.endswith(".tmp") and name[: -len(".tmp")] in unfinished):
                    storage.delete(f)
        committer.flush(force=True)
        if hasattr(executor, "close"):
            executor.close()
        res.retries = list(getattr(executor, "retries", []))
    res.skipped = committer.manifest.skipped
    res.wall_s = time.perf_counter() - t0
    res.parent_cpu_s = time.process_time() - cpu0
    res.worker_cpu_s = float(sums.get("cpu_s", 0.0))
    res.times = {"plan_s": plan_s, "startup_s": startup_s, "first_frame_s": first_frame[0] or 0.0,
                 "run_s": time.perf_counter() - t_run if todo else 0.0,
                 **{k: float(sums.get(k, 0.0)) for k in ("convert_s", "write_s", "close_s")},
                 "commit_s": committer.commit_s, "commits": committer.commits}
    return res


def percentiles(values: Sequence[float] | np.ndarray, qs: Sequence[float] = (5, 50, 95)) -> list[float | None]:
    """``np.percentile`` that returns ``None`` for an empty input."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return [None for _ in qs]
    return [float(x) for x in np.percentile(v, qs)]


def summarize_shards(out_dir: str | os.PathLike[str], manifest: Manifest,
                     ignore_classes: Sequence[str] = ("DontCare",),
                     known: dict[str, tuple[list[str], list[int]]] | None = None) -> dict[str, Any]:
    """Dataset statistics of the shards (columns ``obj_class``, ``obj_num_noc``).

    ``known`` (:attr:`JobResult.object_stats`) gives them for the shards written in this run, as
    the workers saw them; only the other (reused) shards are read back — on an object store a
    read-back would cost a request per column chunk.

    Returns ``frames``, ``objects`` (per class, ignored classes included), ``noc_per_object``
    (p5 / median / p95 over the non-ignored objects), ``objects_without_noc`` and ``noc_samples``.
    """
    import pyarrow.parquet as pq

    known = known or {}
    classes: list[str] = []
    nocs: list[np.ndarray] = []
    for entry in manifest.shards:
        if entry.file in known:
            cls, noc = known[entry.file]
            classes.extend(cls)
            nocs.append(np.asarray(noc, dtype=np.int64))
            continue
        with storage.open_input(storage.join(os.fspath(out_dir), entry.file)) as f:
            t = pq.read_table(f, columns=["obj_class", "obj_num_noc"])
        classes.extend(t.column("obj_class").combine_chunks().values.to_pylist())
        nocs.append(t.column("obj_num_noc").combine_chunks().values.to_numpy(zero_copy_only=False))
    noc = np.concatenate(nocs) if nocs else np.zeros(0, np.int32)
    ignored = set(ignore_classes)
    counted = np.array([c not in ignored for c in classes], dtype=bool)
    per_class = Counter(classes)
    p5, p50, p95 = percentiles(noc[counted])
    return {
        "frames": manifest.num_frames,
        "objects": dict(sorted(per_class.items())),
        "noc_per_object": {"p5": p5, "median": p50, "p95": p95},
        "objects_without_noc": int((noc[counted] == 0).sum()),
        "noc_samples": int(noc.sum()),
        "schema_version": SCHEMA_VERSION,
    }


def job_summary(res: JobResult) -> dict[str, Any]:
    """The engine's part of a job summary (accounting, timing, per-worker figures)."""
    fps, fpw, rss = res.frames_per_s, res.frames_per_s_per_worker, res.peak_rss_mb_per_worker
    return {
        "frames_converted": res.frames_converted,
        "frames_skipped_now": res.frames_skipped,
        "frames_reused": res.frames_reused,
        "shards_written": res.shards_written,
        "shards_reused": res.shards_reused,
        "shards_empty": res.shards_empty,
        "executor": res.executor,
        "workers": res.workers,
        "retries": res.retries,
        "resume_redone": res.redone,
        "wall_s": round(res.wall_s, 3),
        "frames_per_s": None if fps is None else round(fps, 2),
        "frames_per_s_per_worker": None if fpw is None else round(fpw, 3),
        "peak_rss_mb_per_worker": None if rss is None else round(rss, 1),
        "read_mb_per_frame": (round(res.read_bytes / 2**20 / res.frames_converted, 3)
                              if res.read_bytes is not None and res.frames_converted else None),
        "cpu_s": {"parent": round(res.parent_cpu_s, 3), "workers": round(res.worker_cpu_s, 3)},
        "time_s": {k: (round(v, 3) if isinstance(v, float) else v) for k, v in res.times.items()},
    }
