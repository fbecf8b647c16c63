"""``monojsg bench report``: time the report's tables on a shard set grown by repeating its frames."""

from __future__ import annotations

import dataclasses
import os
import resource
import tempfile
import time
from pathlib import Path
from typing import Any

from monojsg.schema import DEFAULT_ROW_GROUP_FRAMES, Manifest, ShardEntry, ShardReader, ShardWriter


def repeat_shard_set(
    src: str | Path, dst: str | Path, frames: int, frames_per_shard: int = 128,
    row_group_frames: int = DEFAULT_ROW_GROUP_FRAMES,
) -> Path:
    """Write ``frames`` frames to ``dst``: the frames of ``src`` cycled, ids suffixed ``_r<k>``, through
    :class:`~monojsg.schema.ShardWriter` (real shards, every column, the images included)."""
    reader = ShardReader(src)
    if not len(reader):
        raise ValueError(f"{src}: no frames to repeat")
    man = Manifest.read(src)
    out = Path(dst)
    out.mkdir(parents=True, exist_ok=True)
    records = [reader[i] for i in range(len(reader))]
    reader.close()
    entries: list[ShardEntry] = []
    k = 0
    while k < frames:
        name = f"{man.dataset}-bench-{len(entries):05d}.parquet"
        with ShardWriter(out / name, row_group_frames) as w:
            for _ in range(min(frames_per_shard, frames - k)):
                rec = records[k % len(records)]
                w.write(dataclasses.replace(rec, frame_id=f"{rec.frame_id}_r{k // len(records):05d}"))
                k += 1
            digest = w.close()
        entries.append(ShardEntry(name, list(w.frame_ids), w.num_rows, digest, w.num_row_groups))
    Manifest(man.dataset, man.split, {**man.config, "bench_repeat_of": str(src)}, man.code_version, entries).write(out)
    return out


def run_bench(
    shards: str | Path, frames: int = 2000, with_lidar: bool = True, html: bool = False, workdir: str | None = None
) -> dict[str, Any]:
    """Grow ``shards`` to ``frames`` frames (not timed), then time :func:`scan_shard_set` (the tables and
    aggregates, one core: Arrow's CPU and I/O pools at one thread) and, with ``html``, the plots and
    galleries (:func:`build_report` minus the tables). Returns the timings."""
    import pyarrow as pa

    from monojsg.report.build import build_report
    from monojsg.report.scan import scan_shard_set

    pa.set_cpu_count(1)
    pa.set_io_thread_count(1)
    with tempfile.TemporaryDirectory(prefix="monojsg-bench-report-", dir=workdir) as tmp:
        t = time.perf_counter()
        data = repeat_shard_set(shards, Path(tmp) / "shards", frames)
        write_s = time.perf_counter() - t
        size = sum(p.stat().st_size for p in data.glob("*.parquet"))
        res: dict[str, Any] = {"frames": frames, "source": str(shards), "data_bytes": size, "write_s": write_s}
        for lidar in (True, False) if with_lidar else (False,):
            w0, c0 = time.perf_counter(), time.process_time()
            agg, _ = scan_shard_set(data, "bench", Path(tmp) / f"tables_{int(lidar)}", with_lidar=lidar)
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            key = "tables" if lidar else "tables_no_lidar"
            res[key] = {"wall_s": wall, "cpu_s": cpu, "frames_per_s": frames / wall, "frames_per_cpu_s": frames / cpu,
                        "objects": agg.objects + agg.dontcare}  # fmt: skip
        if html:
            w0 = time.perf_counter()
            build_report(data, Path(tmp) / "report", progress=False)
            res["full_report_s"] = time.perf_counter() - w0
        res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        res["cpu_count_visible"] = os.cpu_count()
    return res
