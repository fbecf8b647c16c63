"""``monojsg bench preprocess-waymo``: the converter on a synthetic full-size v2 segment.

Writes one segment with the real sensor set (5 lidars at 64×2650 and 4 × 200×600, two returns,
per-pixel TOP poses, 1920×1280 FRONT JPEGs, 199 frames by default) with
:func:`~.synthetic.write_synthetic_segment`, converts it with :func:`~.job.preprocess_waymo` in a
fresh worker process (so the peak RSS is the worker's own), and checks every NOC sample of the
shards: ``R_y(ry)·diag(l/2, h/2, w/2)·noc + centre`` projected with ``P2`` must land within
0.01 px of ``noc_uv``. Reports frames/s and peak RSS per worker (target ≤ 4 GB), the bytes the
v2 reader read per converted frame (its own counter of the bytes it asked of the segment's files:
what an object store would serve; ``rchar`` of ``/proc/self/io`` beside it) and the check — the
inputs of the cluster cost model in ``docs/waymo.md``. Several ``frame_strides`` convert the same
segment once each, so the bytes per converted frame can be compared across strides.
"""

from __future__ import annotations

import multiprocessing as mp
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from monojsg.geometry import noc_to_camera, project
from monojsg.schema import ShardReader
from monojsg.synth.waymo import SyntheticConfig, write_synthetic_segment

#: Target of the issue: peak RSS per worker.
RSS_TARGET_MB = 4096.0
#: NOC reprojection tolerance (px), as for KITTI.
REPROJECTION_TOL_PX = 0.01
BENCH_SEGMENT = "9000000000000000000_0000_000_0020_000"


def _convert(root: str, out: str, split: str, stride: int) -> dict[str, Any]:
    from monojsg.preprocessing.waymo.job import preprocess_waymo

    return preprocess_waymo(root, out, split, frame_stride=stride, workers=1, progress=False, log=lambda m: None)


def reprojection_check(out_dir: str | Path) -> dict[str, Any]:
    """Max reprojection error (px) and depth error (m) over every NOC sample of a shard folder."""
    reader = ShardReader(out_dir, columns=["P2", "obj_location", "obj_dims_hwl", "obj_rotation_y", "noc_obj_index",
                                           "noc_uv", "noc_xyz", "noc_depth"])
    worst_px, worst_z, n = 0.0, 0.0, 0
    for i in range(len(reader)):
        r = reader[i]
        k = r.noc_obj_index.astype(np.int64)
        if k.size == 0:
            continue
        p = noc_to_camera(r.noc_xyz.astype(np.float64), r.obj_location[k], r.obj_dims_hwl[k], r.obj_rotation_y[k])
        uv, _ = project(p, r.P2)
        worst_px = max(worst_px, float(np.abs(uv - r.noc_uv).max()))
        worst_z = max(worst_z, float(np.abs(p[:, 2] - r.noc_depth).max()))
        n += k.size
    reader.close()
    return {"noc_samples": n, "max_reprojection_px": worst_px, "max_depth_error_m": worst_z,
            "ok": worst_px <= REPROJECTION_TOL_PX}


def run_benchmark(frames: int = 199, frame_stride: int | tuple[int, ...] = 1, work_dir: str | Path | None = None,
                  full_size: bool = True, keep: bool = False, row_group_frames: int = 1) -> dict[str, Any]:
    """Generate, convert (once per stride), check; returns the figures (see the module docstring).

    ``row_group_frames``: frames per row group of the synthetic files (0: one row group per file).
    With several strides, ``runs`` holds one row per stride and the top-level figures are the first's.
    """
    strides = (frame_stride,) if isinstance(frame_stride, int) else tuple(frame_stride)
    base = Path(work_dir) if work_dir else Path(tempfile.mkdtemp(prefix="monojsg-bench-waymo-"))
    root = base / "v2"
    cfg = (SyntheticConfig.full_size(num_frames=frames, row_group_frames=row_group_frames) if full_size
           else SyntheticConfig(num_frames=frames, row_group_frames=row_group_frames))
    t0 = time.perf_counter()
    write_synthetic_segment(root, "validation", BENCH_SEGMENT, cfg)
    gen_s = time.perf_counter() - t0
    input_bytes = sum(p.stat().st_size for p in (root / "validation").rglob("*.parquet"))
    runs = []
    for stride in strides:
        out = base / f"shards-stride{stride}"
        shutil.rmtree(out, ignore_errors=True)
        ctx = mp.get_context("spawn")
        with ctx.Pool(1) as pool:
            summary = pool.apply(_convert, (str(root), str(out), "validation", stride))
        runs.append(_figures(summary, stride, input_bytes, reprojection_check(out)))
    res = {**runs[0], "runs": runs, "frames_in_segment": frames, "lidars": {k: list(v[:2]) for k, v in cfg.lidars.items()},
           "image_size": list(cfg.image_size), "input_mb": round(input_bytes / 2**20, 1), "generate_s": round(gen_s, 1),
           "row_group_frames": row_group_frames, "work_dir": str(base)}
    if not keep and work_dir is None:
        shutil.rmtree(base, ignore_errors=True)
    return res


def _figures(summary: dict[str, Any], stride: int, input_bytes: int, check: dict[str, Any]) -> dict[str, Any]:
    return {
        "frames_converted": summary["frames"],
        "convert_wall_s": summary["wall_s"],
        "frame_stride": stride,
        "frames_per_s_per_worker": summary["frames_per_s_per_worker"],
        # what the v2 reader read of the segment's files per converted frame, by its own counter (the
        # bucket read volume when the files are in an object store: column projection, streamed range
        # images, only the row groups of the converted frames); the process's rchar beside it
        "read_mb_per_frame": summary.get("input_mb_read_per_frame"),
        "rchar_mb_per_frame": summary.get("read_mb_per_frame"),
        "input_mb_per_frame": round(input_bytes / 2**20 / max(1, summary["frames"]), 2),
        "time_s": summary.get("time_s", {}),
        "peak_rss_mb_per_worker": summary["peak_rss_mb_per_worker"],
        "rss_target_mb": RSS_TARGET_MB,
        "rss_ok": summary["peak_rss_mb_per_worker"] is not None and summary["peak_rss_mb_per_worker"] <= RSS_TARGET_MB,
        "objects": summary["objects"],
        "noc_check": check,
    }


def format_result(r: dict[str, Any]) -> str:
    layout = ("one row group per file" if not r["row_group_frames"]
              else f"{r['row_group_frames']} frame(s) per row group")
    lines = [
        f"synthetic v2 segment: {r['frames_in_segment']} frames, lidars {r['lidars']}, image {r['image_size']}, "
        f"{r['input_mb']} MB on disk, {layout} (generated in {r['generate_s']} s)",
    ]
    for run in r["runs"]:
        c = run["noc_check"]
        lines += [
            f"--frame-stride {run['frame_stride']}: converted {run['frames_converted']} frames in "
            f"{run['convert_wall_s']} s, {run['frames_per_s_per_worker']} frames/s per worker",
            f"  read per converted frame: {run['read_mb_per_frame']} MB (the reader's byte counter; rchar "
            f"{run['rchar_mb_per_frame']} MB; the segment's files: {run['input_mb_per_frame']} MB per converted frame)",
            f"  peak RSS per worker: {run['peak_rss_mb_per_worker']} MB (target <= {run['rss_target_mb']:.0f} MB: "
            f"{'ok' if run['rss_ok'] else 'OVER'})",
            f"  NOC reprojection over {c['noc_samples']} samples: max {c['max_reprojection_px']:.2e} px, depth "
            f"{c['max_depth_error_m']:.2e} m ({'ok' if c['ok'] else 'FAILED'}, tolerance {REPROJECTION_TOL_PX} px)",
        ]
    if len(r["runs"]) > 1 and r["runs"][0]["read_mb_per_frame"]:
        base = r["runs"][0]
        for run in r["runs"][1:]:
            lines.append(f"read per converted frame at --frame-stride {run['frame_stride']}: "
                         f"{run['read_mb_per_frame'] / base['read_mb_per_frame']:.2f}x that of --frame-stride "
                         f"{base['frame_stride']}")
    lines.append(f"objects: {r['objects']}")
    return "\n".join(lines)
