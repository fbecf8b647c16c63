"""``run_job``: lease → previous state → plan → fingerprints → resume decisions → executor → commit, for every dataset.

Used by ``monojsg preprocess kitti`` (one task per block of frames) and ``preprocess waymo`` (one
task per segment)::

    tasks = plan_frame_shards(frame_ids, 128, "kitti-train", process_frame, inputs_of)
    result = run_job(out_dir, tasks, dataset="kitti", split="train", config={...}, input_root=root,
                     workers=4, resume=True, on_error="skip", summarize=make_summary)

Guarantees:

- **Determinism.** A shard is converted and written by one worker from its task alone, so the
  same input gives byte-identical shards whatever the executor and the number of workers.
- **Commit protocol** (:mod:`.commit`, ``docs/engine.md``): one lease per (dataset, split)
  (:mod:`.lease`); every shard is written under a new name (``<key stem>-<job id>.parquet``);
  the manifest is rewritten once, atomically, at the end; the files it supersedes are deleted
  after that. A failed or killed job leaves the previous dataset readable and intact and its own
  finished shards in a journal that ``--resume`` reuses.
- **Resume by fingerprint** (:mod:`.fingerprint`): with ``resume=True`` a shard is reused only
  when its fingerprint (config, code, libraries, schema version, its inputs by relative path)
  equals the recorded one, no frame of it was skipped for a retried cause (``io``, ``worker``), its
  planned frames are the recorded frames plus the skipped ones, and its file is the one written
  (its size always, its sha256 too for a local folder). What is reused and why the rest is redone
  is logged and returned.
- **Errors.** ``on_error="fail"``: the first bad frame stops the job with a :class:`JobError`
  naming the file (and line); ``"skip"``: the frame is recorded under ``skipped`` (frame id, file,
  line, reason, cause, shard) and the job goes on; a task that killed its worker on every attempt
  is recorded too (cause ``worker``). A task whose frames are all skipped writes no file.
- **Accounting.** Frames converted, skipped and reused are counted apart; frames/s counts
  converted frames only.
"""

from __future__ import annotations

import os
import sys
import time
import uuid
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from monojsg import __version__, storage
from monojsg.schema import DEFAULT_ROW_GROUP_FRAMES, SCHEMA_VERSION, Manifest, ShardEntry, sha256_file

from . import fingerprint as fp
from .commit import Committer, Previous
from .executors import make_executor
from .lease import LEASE_EXPIRY_S, Lease
from .tasks import ON_ERROR_CHOICES, RETRIED_CAUSES, SKIP_CAUSES, JobError, ShardTask, TaskOutcome, TaskRunner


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
    job_id: str = ""
    reused: list[str] = field(default_factory=list)
    redone: dict[str, str] = field(default_factory=dict)  # task key -> why it was not reused
    skipped: list[dict[str, Any]] = field(default_factory=list)  # all skipped records of the manifest
    deleted: list[str] = field(default_factory=list)  # files removed (stale temporaries, then superseded files)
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
    #: task key -> (object classes, NOC counts) of the shards written in this run (see :func:`summarize_shards`)
    object_stats: dict[str, tuple[list[str], list[int]]] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)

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

    @property
    def skipped_by_cause(self) -> dict[str, int]:
        """Skipped records of the manifest per cause (frames, or whole tasks)."""
        c = Counter(s.get("cause", "data") for s in self.skipped)
        return {k: int(c.get(k, 0)) for k in SKIP_CAUSES}


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def new_job_id() -> str:
    """12 hex digits, unique per run: in the name of every file the run writes."""
    return uuid.uuid4().hex[:12]


def _why_redo(task: ShardTask, want: dict[str, Any], prev: Previous, out_dir: str,
              config: dict[str, Any]) -> tuple[str | None, ShardEntry | None, list[dict[str, Any]]]:
    """``(reason, old entry, old skipped records)``; reason None: reuse the shard."""
    if prev.manifest is None and prev.journal is None:
        return "no previous manifest", None, []
    found = prev.entry(task.file)
    if found is None:
        return "not in the previous manifest", None, []
    entry, skipped, where = found
    have = entry.fingerprint if entry is not None else skipped[0].get("fingerprint")
    why = fp.why_different(have, want)
    old_config = prev.manifest.config if prev.manifest is not None and where == "manifest" else None
    if why == "config changed" and old_config is not None:
        why += " (" + "; ".join(fp.config_changes(old_config, config)) + ")"
    if why is not None:
        return why, None, []
    retried = [s for s in skipped if s.get("cause") in RETRIED_CAUSES or "cause" not in s]
    if retried:
        causes = sorted({str(s.get("cause", "unrecorded")) for s in retried})
        return (f"{len(retried)} of its frames were skipped for a cause that is retried ({', '.join(causes)})",
                None, [])
    if task.frame_ids:
        done = [f for f in (entry.frame_ids if entry is not None else [])] + [s["frame_id"] for s in skipped]
        if sorted(done) != sorted(task.frame_ids):
            return "its planned frames changed", None, []
    if entry is not None:
        uri = storage.join(out_dir, entry.file)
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


def _fingerprints(tasks: Sequence[ShardTask], config: dict[str, Any], input_root: str | None,
                  mode: str) -> dict[str, dict[str, Any]]:
    code_hash, config_hash, libs = fp.code_digest(), fp.config_digest(config), fp.library_versions()
    uris = [u for t in tasks for u in t.inputs]
    stats = fp.stat_inputs(uris)
    content = fp.hash_inputs(uris) if mode == "content" else None
    return {t.file: fp.fingerprint(config_hash, code_hash, fp.inputs_digest(t.inputs, stats, input_root),
                                   None if content is None else fp.inputs_digest(t.inputs, content, input_root), libs)
            for t in tasks}


def _worker_skips(task: ShardTask, cause: str, exit_code: int | None, fingerprint: dict[str, Any]) -> TaskOutcome:
    """The outcome of a task that killed its worker on every attempt: its frames skipped, cause ``worker``."""
    base = {"file": None, "line": None, "reason": cause, "cause": "worker", "exit_code": exit_code,
            "shard": task.file}
    segment = getattr(task.source, "segment", None)
    if segment is not None:
        base["segment"] = segment
    if task.frame_ids:
        skipped = [{"frame_id": f, **base} for f in task.frame_ids]
    else:
        skipped = [{"frame_id": None, **base}]
    for s in skipped:
        s["fingerprint"] = fingerprint
    return TaskOutcome(task.file, None, skipped, pid=os.getpid())


def run_job(
    out_dir: str | os.PathLike[str],
    tasks: Sequence[ShardTask],
    *,
    dataset: str,
    split: str,
    config: dict[str, Any],
    input_root: str | None = None,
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
    partial: bool = False,
    fingerprint_mode: str = "stat",
    break_lease: bool = False,
    rebuild_manifest: bool = False,
    lease_expiry_s: float = LEASE_EXPIRY_S,
    summarize: Callable[[JobResult], dict[str, Any]] | None = None,
    log: Callable[[str], None] | None = None,
) -> JobResult:
    """Run ``tasks`` into shards + ``manifest-<dataset>-<split>.json`` under ``out_dir`` (see the module docstring).

    Args:
        out_dir: output folder or URI (every operation on it goes through :mod:`monojsg.storage`).
        tasks: the plan (output order), e.g. from :func:`~.tasks.plan_frame_shards`; ``task.file`` is its key.
        dataset, split, config: written to the manifest; ``config`` (JSON-able) is part of every
            shard's fingerprint.
        input_root: inputs are fingerprinted by their path relative to it (a moved tree is reused).
        workers: ``1`` runs in this process; more: worker processes (``local``) or the CPUs of a
            local Ray instance (``ray`` without ``ray_address``).
        backend: ``"local"`` or ``"ray"``.
        max_retries: retries of a task whose worker died.
        resume: reuse the shards whose fingerprint matches; log what is reused and why the rest is redone.
        on_error: ``"fail"`` or ``"skip"``.
        partial: the plan is a subset of the split (``--segments``): the previous manifest's other
            entries are kept (its config must equal ``config``).
        fingerprint_mode: ``"stat"`` (size + mtime) or ``"content"`` (sha256 of the bytes, too).
        break_lease: take the lease even from a live holder.
        rebuild_manifest: a corrupt previous manifest is rebuilt from the shards' footers (else refused).
        summarize: ``JobResult -> summary`` stored in the manifest (default :func:`job_summary`).
        log: where messages go (default: stderr).
    Returns:
        :class:`JobResult`; ``times`` holds ``plan_s`` (lease, previous state, fingerprints, resume
        checks, clean-up), ``startup_s`` (executor start), ``first_frame_s`` (from the start of the run
        to the first converted frame), ``run_s``, the workers' summed ``convert_s`` (the source:
        reading and converting frames) / ``write_s`` (validating, encoding, compressing and writing row
        groups) / ``close_s`` (the last row group, fsync, rename) and the parent's ``commit_s``
        (journal rewrites and the final commit, ``commits`` of them).
    Raises:
        JobError: the lease is held (:class:`~.lease.LeaseHeld`) or was lost, the previous state is
        unreadable or corrupt (:class:`~.commit.PreviousStateError`), bad input with ``on_error="fail"``
        (``file:line: reason``), a dead worker after its retries, or a bug. In every case the
        committed dataset is left as it was; the shards finished before are in the journal.
    """
    if on_error not in ON_ERROR_CHOICES:
        raise ValueError(f"on_error must be one of {ON_ERROR_CHOICES}, got {on_error!r}")
    if fingerprint_mode not in fp.FINGERPRINT_MODES:
        raise ValueError(f"fingerprint_mode must be one of {fp.FINGERPRINT_MODES}, got {fingerprint_mode!r}")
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
    job_id = new_job_id()
    committer = Committer(out, dataset, split, config, code_version, job_id, files, partial)
    lease = Lease(committer.lease_uri, job_id, f"{dataset}/{split}", lease_expiry_s, log)
    lease.acquire(break_lease)
    res = JobResult(manifest=Manifest(dataset=dataset, split=split, config=config, code_version=code_version),
                    frames_converted=0, frames_skipped=0, frames_reused=0, tasks_skipped=0, shards_written=0,
                    shards_empty=0, shards_reused=0, job_id=job_id, workers=workers)
    todo: list[ShardTask] = []
    executor = None
    committed = False
    try:
        lease.start_heartbeat()
        want = _fingerprints(tasks, config, input_root, fingerprint_mode)
        tasks = [replace(t, fingerprint=want[t.file]) for t in tasks]
        prev = committer.read_previous(rebuild_manifest, files)
        if prev.rebuilt:
            log(f"warning: {committer.manifest_uri} was corrupt: rebuilt from the footers of "
                f"{len(prev.manifest.shards)} shard(s) (each checked against the checksum it records)")
        if partial and prev.manifest is not None and prev.manifest.config != config:
            raise JobError(f"{committer.manifest_uri}: was written with another config "
                           f"({'; '.join(fp.config_changes(prev.manifest.config, config))}); converting a subset "
                           "into it would mix configs — convert the whole split, or use its options")
        reused: dict[str, tuple[ShardEntry | None, list[dict[str, Any]]]] = {}
        for t in tasks:
            if not resume:
                continue
            why, entry, skipped = _why_redo(t, want[t.file], prev, out, config)
            if why is None:
                reused[t.file] = (entry, skipped)
                res.reused.append(t.file)
                res.frames_reused += entry.num_rows if entry is not None else 0
            else:
                res.redone[t.file] = why
        res.shards_reused = len(res.reused)
        if resume:
            for line in _resume_report(res.reused, res.frames_reused, res.redone):
                log(line)
        res.deleted = committer.remove_temporaries()
        committer.start(reused)
        todo = [t for t in tasks if t.file not in reused]
        plan_s = time.perf_counter() - t0

        sums: Counter[str] = Counter()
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
            if lease.lost is not None:
                lease.check()
            if first_frame[0] is None and o.frames:
                first_frame[0] = time.perf_counter() - t_run
            if o.entry is not None:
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

        def on_dead(task: ShardTask, cause: str, exit_code: int | None) -> None:
            log(f"warning: {cause}; its frames are recorded as skipped (cause worker) and the job goes on")
            on_outcome(task, _worker_skips(task, cause, exit_code, want[task.file]))

        executor = make_executor(backend, workers, max_retries, ray_address, log)
        res.executor = executor.name
        startup_s = 0.0
        try:
            if todo:
                ts = time.perf_counter()
                executor.start()
                startup_s = time.perf_counter() - ts
                t_run = time.perf_counter()
                executor.run(todo, TaskRunner(out, row_group_frames, on_error, job_id), on_outcome, on_tick,
                             lambda: committer.flush(force=False), on_dead if on_error == "skip" else None)
        finally:
            if bar is not None:
                bar.close()
        committer.flush(force=True)
        res.manifest = committer.draft()
        res.skipped = res.manifest.skipped
        res.wall_s = time.perf_counter() - t0
        res.parent_cpu_s = time.process_time() - cpu0
        res.worker_cpu_s = float(sums.get("cpu_s", 0.0))
        res.times = {"plan_s": plan_s, "startup_s": startup_s, "first_frame_s": first_frame[0] or 0.0,
                     "run_s": time.perf_counter() - t_run if todo else 0.0,
                     **{k: float(sums.get(k, 0.0)) for k in ("convert_s", "write_s", "close_s")},
                     "commit_s": committer.commit_s, "commits": committer.commits}
        res.summary = (summarize or job_summary)(res)
        res.manifest.summary = res.summary
        committer.commit(res.manifest, lease.check)
        committed = True
        res.deleted += committer.deleted_after_commit
    finally:
        if not committed:
            # Shards cut short by an error or an interrupt: the workers have stopped by now, so nothing
            # writes this job's names any more. Its finished shards stay (the journal lists them, for
            # --resume); a shard a worker completed after the parent stopped listening is not in the
            # journal and is removed, with this job's temporaries. The committed dataset is untouched.
            try:
                committer.flush(force=True)
                for uri in committer.unjournaled_files(t.file for t in todo):
                    storage.delete(uri)
            except OSError as exc:  # the store is what failed: the next run's clean-up removes them
                log(f"warning: could not clean up after the failed job ({exc})")
        if executor is not None and hasattr(executor, "close"):
            executor.close()
        if executor is not None:
            res.retries = list(getattr(executor, "retries", []))
        lease.release()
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
        if entry.task_key in known:  # written in this run (reused and kept ones are read back)
            cls, noc = known[entry.task_key]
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


def format_causes(by_cause: dict[str, int]) -> str:
    """``data 2, io 1, worker 0``: the skip counts per cause, for the summaries."""
    return ", ".join(f"{k} {by_cause.get(k, 0)}" for k in SKIP_CAUSES)


def job_summary(res: JobResult) -> dict[str, Any]:
    """The engine's part of a job summary (accounting, timing, per-worker figures)."""
    fps, fpw, rss = res.frames_per_s, res.frames_per_s_per_worker, res.peak_rss_mb_per_worker
    return {
        "frames_converted": res.frames_converted,
        "frames_skipped_now": res.frames_skipped,
        "skipped_by_cause": res.skipped_by_cause,
        "job_id": res.job_id,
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
