"""Benchmark of ``monojsg preprocess kitti``: frames/s per worker and peak RSS (``monojsg bench preprocess``).

The source frames (``<root>/training``, e.g. the 8 real samples) are repeated by symbolic links
into a temporary KITTI tree of ``--frames`` frames (full velodyne scans, real images and labels),
and the real job is run in a fresh process per configuration, so that its peak RSS
(``ru_maxrss`` of the job process and its reaped workers, from ``wait4``) is measured alone.
Throughput is the job's own frames / wall time (process start-up and imports excluded); running
the same worker count at two sizes shows whether memory grows with the number of frames.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from .pipeline import IMAGE_EXTENSIONS, resolve_root

_PARTS = {"image_2": None, "calib": ".txt", "label_2": ".txt", "velodyne": ".bin"}


def build_repeated_tree(src_root: str | Path, dst: str | Path, frames: int) -> list[str]:
    """A KITTI tree of ``frames`` frames under ``dst/training`` linking cyclically to ``src_root``'s frames."""
    src = Path(resolve_root(src_root)) / "training"
    images = sorted(p for p in (src / "image_2").iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
    if not images:
        raise FileNotFoundError(f"{src / 'image_2'}: no images to repeat")
    ids = [f"{i:06d}" for i in range(frames)]
    for sub, ext in _PARTS.items():
        d = Path(dst) / "training" / sub
        d.mkdir(parents=True, exist_ok=True)
        for i, fid in enumerate(ids):
            img = images[i % len(images)]
            source = img if ext is None else src / sub / f"{img.stem}{ext}"
            (d / f"{fid}{img.suffix if ext is None else ext}").symlink_to(source.resolve())
    return ids


def run_job_measured(root: Path, out: Path, workers: int, frames_per_shard: int, extra: list[str] | None = None) -> dict:
    """Run ``monojsg preprocess kitti`` in a fresh process; its summary plus ``peak_rss_mb`` and ``process_s``."""
    cmd = [sys.executable, "-m", "monojsg", "preprocess", "kitti", "--root-path", str(root), "--out-dir", str(out),
           "--workers", str(workers), "--frames-per-shard", str(frames_per_shard), "--no-progress", "--json",
           *(extra or [])]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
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


def bench_preprocess(
    root_path: str | Path,
    frames: int = 512,
    workers: tuple[int, ...] = (1,),
    frames_per_shard: int = 128,
    rss_check_frames: int | None = None,
    work_dir: str | Path | None = None,
) -> list[dict[str, Any]]:
    """Time the job on ``frames`` repeated frames for each worker count (and at a smaller size for RSS).

    Returns one row per run: ``frames``, ``workers``, ``frames_per_s``, ``frames_per_s_per_worker``,
    ``peak_rss_mb``, ``process_s``, ``shard_mb``.
    """
    rows = []
    with tempfile.TemporaryDirectory(dir=work_dir, prefix="monojsg-bench-") as tmp:
        tmp = Path(tmp)
        sizes = [frames] if not rss_check_frames else [rss_check_frames, frames]
        for n in sizes:
            root = tmp / f"src{n}"
            build_repeated_tree(root_path, root, n)
            for w in workers if n == frames else workers[:1]:
                out = tmp / f"out{n}_{w}"
                s = run_job_measured(root, out, w, frames_per_shard)
                fps = s["frames_per_s"] or 0.0
                n_done = max(1, s["frames_processed"])
                worker_cpu = s["cpu_s"]["workers"] or s["cpu_s"]["parent"]
                rows.append({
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
                    "shard_mb": round(sum(p.stat().st_size for p in out.glob("*.parquet")) / 2**20, 1),
                    "noc_samples": s["noc_samples"],
                })
                import shutil

                shutil.rmtree(out, ignore_errors=True)
    return rows


def format_rows(rows: list[dict[str, Any]]) -> str:
    head = (f"{'frames':>7} {'workers':>7} {'frames/s':>9} {'per worker':>10} {'per worker-CPU-s':>16} "
            f"{'parent CPU ms/frame':>19} {'peak RSS MB':>11} {'process s':>9} {'shards MB':>9}")
    lines = [head]
    for r in rows:
        cpu = "-" if r["frames_per_worker_cpu_s"] is None else f"{r['frames_per_worker_cpu_s']:.1f}"
        lines.append(f"{r['frames']:>7} {r['workers']:>7} {r['frames_per_s']:>9.1f} {r['frames_per_s_per_worker']:>10.1f} "
                     f"{cpu:>16} {r['parent_cpu_ms_per_frame']:>19.1f} {r['peak_rss_mb']:>11.1f} {r['process_s']:>9.1f} "
                     f"{r['shard_mb']:>9.1f}")
    return "\n".join(lines)
