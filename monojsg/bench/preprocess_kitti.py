"""Benchmark of ``monojsg preprocess kitti``: frames/s per worker and peak RSS (``monojsg bench preprocess``).

The source frames (``<root>/training``, e.g. the 8 real samples) are repeated by symbolic links
into a temporary KITTI tree of ``--frames`` frames (full velodyne scans, real images and labels),
and the real job is run in a fresh process per configuration, so that its peak RSS
(``ru_maxrss`` of the job process and its reaped workers, from ``wait4``) is measured alone.
Throughput is the job's converted frames / its wall time (interpreter start-up and imports
excluded, executor start-up included); running the same worker count at two sizes shows whether
memory grows with the number of frames. Backends ``local`` and ``ray`` run the same job; the
shards can go to any output URI (an S3 bucket); another checkout's interpreter can run the same
jobs beside ours (old vs new code under the same load). For ``ray`` the benchmark starts a local
Ray instance of ``workers`` CPUs first and the job connects to it (``--ray-address``), as a job
submitted to a running cluster does; the connection is the job's ``startup_s``. The job's own breakdown (``time_s``:
planning, executor start-up, time to the first frame, converting, encoding + writing, closing =
flush + fsync + sha256 + rename, manifest commits, the summary's read-back) is printed below.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from monojsg import storage
from monojsg.testing.kitti_tree import repeated_kitti_tree


def run_job_measured(root: Path, out: str, workers: int, frames_per_shard: int, extra: list[str] | None = None,
                     python: str | None = None) -> dict:
    """Run ``monojsg preprocess kitti`` in a fresh process (``python``: another checkout's interpreter);
    its summary plus ``peak_rss_mb`` and ``process_s``."""
    cmd = [python or sys.executable, "-m", "monojsg", "preprocess", "kitti", "--root-path", str(root), "--out-dir",
           str(out), "--workers", str(workers), "--frames-per-shard", str(frames_per_shard), "--no-progress", "--json",
           *(extra or [])]
    t0 = time.perf_counter()
    # cwd: the root, so that `-m monojsg` is the interpreter's installed package, not the current checkout
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=root)
    # wait4 gives this child's rusage: ru_maxrss (KiB on Linux) = max over it and its reaped workers
    stdout_chunks = []
    while True:
        pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        stdout_chunks.append(proc.stdout.read1(1 << 20) if proc.stdout else b"")
        time.sleep(0.01)
    wall = time.perf_counter() - t0
    rest = proc.stdout.read() if proc.stdout else b""
    err = proc.stderr.read().decode() if proc.stderr else ""
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"preprocess failed ({proc.returncode}): {err[-2000:]}")
    summary = json.loads((b"".join(stdout_chunks) + rest).decode())
    summary["peak_rss_mb"] = round(ru.ru_maxrss / 1024, 1)
    summary["process_s"] = round(wall, 2)
    return summary


@contextlib.contextmanager
def _ray_cluster(num_cpus: int) -> Iterator[str]:
    """A local Ray instance of ``num_cpus`` CPUs for the duration of the block; yields its address."""
    import ray

    ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1")
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


def _shard_mb(out: str) -> float:
    return sum((storage.stat(u) or storage.FileStat(0, 0)).size for u in storage.list_files(out, suffix=".parquet")) / 2**20


def _remove(out: str) -> None:
    if storage.is_local(out):
        shutil.rmtree(storage.local_path(out), ignore_errors=True)
        return
    for u in storage.list_files(out, recursive=True):
        storage.delete(u)


def bench_preprocess(
    root_path: str | Path,
    frames: int = 512,
    workers: tuple[int, ...] = (1,),
    frames_per_shard: int = 128,
    rss_check_frames: int | None = None,
    work_dir: str | Path | None = None,
    backends: tuple[str, ...] = ("local",),
    out_dir: str | None = None,
    baseline_python: str | None = None,
    repeat: int = 1,
    local_s3: bool = False,
) -> list[dict[str, Any]]:
    """Time the job on ``frames`` repeated frames for each store, backend and worker count (and at a smaller size for RSS).

    Stores: the temporary folder on disk always; ``out_dir`` (a folder or URI, e.g.
    ``s3://bucket/bench``) and, with ``local_s3``, a bucket on a local S3-compatible server
    (:class:`monojsg.testing.LocalS3Server`, moto on 127.0.0.1) beside it, so disk and object store
    are compared in one run. ``baseline_python`` (another checkout's ``.venv/bin/python``) runs the
    same local jobs on disk right before each of ours, so old and new code are compared under the
    same load; ``repeat`` alternates them that many times.

    Returns one row per run: ``code`` (``this`` / ``baseline``), ``store``, ``backend``, ``frames``,
    ``workers``, ``frames_per_s`` (converted frames over the job's wall time),
    ``frames_per_s_per_worker``, ``frames_per_worker_cpu_s``, ``parent_cpu_ms_per_frame``,
    ``peak_rss_mb``, ``process_s``, ``shard_mb``, ``startup_s``, ``time_s`` (the job's own breakdown,
    this code only).
    """
    rows = []
    with contextlib.ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(dir=work_dir, prefix="monojsg-bench-")))
        stores: list[tuple[str, str]] = [("disk", str(tmp))]
        if out_dir:
            stores.append(("uri", out_dir))
        server = None
        if local_s3:
            from monojsg.testing.s3_server import LocalS3Server, patched_env

            server = stack.enter_context(LocalS3Server())
            stack.enter_context(patched_env(server.env()))  # the job processes inherit the endpoint and credentials
            stores.append(("s3", storage.join(server.create_bucket("monojsg-bench"), "shards")))
        sizes = [frames] if not rss_check_frames else [rss_check_frames, frames]
        for n in sizes:
            root = tmp / f"src{n}"
            repeated_kitti_tree(root_path, root, n)
            runs = []
            for w in workers if n == frames else workers[:1]:
                for backend in backends:
                    for _ in range(max(1, repeat)):
                        for store, base in stores:
                            if baseline_python and backend == "local" and store == "disk":
                                runs.append(("baseline", store, base, backend, w))
                            runs.append(("this", store, base, backend, w))
            for code, store, base, backend, w in runs:
                out = storage.join(base, f"out{n}_{code}_{backend}_{w}")
                server_cpu0 = server.cpu_seconds() if server is not None else 0.0
                if backend == "ray":  # a running cluster of w CPUs, as in real use; the job connects to it
                    with _ray_cluster(w) as address:
                        s = run_job_measured(root, out, w, frames_per_shard,
                                             ["--backend", "ray", "--ray-address", address])
                else:
                    s = run_job_measured(root, out, w, frames_per_shard, [],
                                         python=baseline_python if code == "baseline" else None)
                fps = s["frames_per_s"] or 0.0
                n_done = max(1, s["frames_processed"])
                worker_cpu = s["cpu_s"]["workers"] or s["cpu_s"]["parent"]
                rows.append({
                    "code": code,
                    "store": store,
                    "backend": backend,
                    "frames": n,
                    "workers": w,
                    "frames_per_s": round(fps, 1),
                    "frames_per_s_per_worker": round(fps / w, 1),
                    # CPU-time throughput: what one worker does per second of its own core; equals the
                    # wall figure on an idle machine and is not distorted by other users' load
                    "frames_per_worker_cpu_s": round(n_done / worker_cpu, 1) if worker_cpu else None,
                    "parent_cpu_ms_per_frame": round(1000 * s["cpu_s"]["parent"] / n_done, 1),
                    "peak_rss_mb": s["peak_rss_mb"],
                    "process_s": s["process_s"],
                    "shard_mb": round(_shard_mb(out), 1),
                    "noc_samples": s["noc_samples"],
                    "startup_s": s.get("time_s", {}).get("startup_s"),
                    "time_s": s.get("time_s", {}),
                    # CPU the local S3 server (moto, on the same cores) spent serving this run
                    "server_cpu_s": round(server.cpu_seconds() - server_cpu0, 2) if server is not None and store == "s3" else None,
                })
                _remove(out)
    return rows


def format_rows(rows: list[dict[str, Any]]) -> str:
    head = (f"{'code':>8} {'store':>5} {'backend':>7} {'frames':>7} {'workers':>7} {'frames/s':>9} {'per worker':>10} "
            f"{'per worker-CPU-s':>16} {'parent CPU ms/frame':>19} {'peak RSS MB':>11} {'process s':>9} {'shards MB':>9}"
            f" {'S3 server CPU s':>15}")
    lines = [head]
    for r in rows:
        cpu = "-" if r["frames_per_worker_cpu_s"] is None else f"{r['frames_per_worker_cpu_s']:.1f}"
        lines.append(f"{r.get('code', 'this'):>8} {r.get('store', 'disk'):>5} {r.get('backend', 'local'):>7} {r['frames']:>7} {r['workers']:>7} "
                     f"{r['frames_per_s']:>9.1f} {r['frames_per_s_per_worker']:>10.1f} {cpu:>16} "
                     f"{r['parent_cpu_ms_per_frame']:>19.1f} {r['peak_rss_mb']:>11.1f} {r['process_s']:>9.1f} "
                     f"{r['shard_mb']:>9.1f} {'-' if r.get('server_cpu_s') is None else r['server_cpu_s']:>15}")
    timed = [r for r in rows if r.get("time_s")]
    if timed:
        keys = ("plan_s", "startup_s", "first_frame_s", "convert_s", "write_s", "close_s", "commit_s", "summary_s")
        lines.append("")
        lines.append("where the wall time went (s; convert/write/close summed over workers; first_frame from the "
                     "start of the run):")
        lines.append(f"{'store':>5} {'backend':>7} {'frames':>7} {'workers':>7} " + " ".join(f"{k[:-2]:>11}" for k in keys)
                     + f" {'commits':>7}")
        for r in timed:
            t = r["time_s"]
            lines.append(f"{r.get('store', 'disk'):>5} {r['backend']:>7} {r['frames']:>7} {r['workers']:>7} "
                         + " ".join(f"{t.get(k, 0.0):>11.2f}" for k in keys) + f" {t.get('commits', 0):>7}")
    return "\n".join(lines)
