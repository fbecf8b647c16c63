"""``monojsg bench synth``: generation speed of the synthetic KITTI frames, per worker.

Single worker: each frame is generated and written (PNG, calib, label, velodyne, plane) into a
temporary folder; the report gives frames/s from wall time and from process CPU time (on a
machine shared with other jobs the CPU-time figure is what one free core would give), and the
per-stage split. With more workers, :func:`generate_kitti` runs the whole set with that many
processes and the report gives total and per-worker frames/s (worker start-up included).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from monojsg.synth import constants as C
from monojsg.synth.generate import TRAINING, generate_kitti, synth_frame, write_frame

#: The issue-3 target: frames per second per worker at 1242×375.
TARGET_FRAMES_PER_S = 2.0


def bench_synth(
    frames: int = 16,
    image_size: tuple[int, int] = C.KITTI_IMAGE_SIZE,
    workers: tuple[int, ...] = (1,),
    seed: int = 0,
    warmup: int = 1,
) -> dict:
    """Time the generation of ``frames`` frames.

    Returns:
        ``{"image_size", "frames", "single": {...}, "pools": [{workers, frames_per_s, per_worker,
        per_worker_in_worker}], "target_frames_per_s_per_worker"}``.
    """
    out: dict = {"image_size": list(image_size), "frames": int(frames), "target_frames_per_s_per_worker": TARGET_FRAMES_PER_S}
    with tempfile.TemporaryDirectory(prefix="monojsg-bench-synth-") as tmp:
        root = Path(tmp) / "single"
        for sub in ("image_2", "calib", "label_2", "velodyne", "planes"):
            (root / "training" / sub).mkdir(parents=True)
        for i in range(warmup):  # imports, caches of ray directions
            write_frame(root, synth_frame(10_000 + i, seed, image_size), TRAINING)
        stages: dict[str, float] = {}
        per_frame, cpu = [], []
        for i in range(frames):
            t0, c0 = time.perf_counter(), time.process_time()
            fr = synth_frame(i, seed, image_size, TRAINING, timings=stages)
            t1 = time.perf_counter()
            write_frame(root, fr, TRAINING)
            stages["write"] = stages.get("write", 0.0) + time.perf_counter() - t1
            per_frame.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        wall = float(np.sum(per_frame))
        out["single"] = {
            "frames_per_s_wall": frames / wall,
            "frames_per_s_cpu": frames / float(np.sum(cpu)),
            "ms_per_frame_p50": 1000 * float(np.median(per_frame)),
            "ms_per_frame_p95": 1000 * float(np.percentile(per_frame, 95)),
            "stage_ms": {k: 1000 * v / frames for k, v in stages.items()},
        }
        pools = []
        for w in workers:
            if w <= 1:
                continue
            s = generate_kitti(Path(tmp) / f"pool{w}", frames=frames, seed=seed, image_size=image_size, workers=w, progress=False)
            pools.append(
                {
                    "workers": w,
                    "frames_per_s": s["frames_per_s"],
                    "per_worker": s["frames_per_s"] / w,
                    "per_worker_in_worker": 1.0 / s["seconds_per_frame_worker"],
                }
            )
        out["pools"] = pools
    return out


def format_bench(res: dict) -> str:
    s = res["single"]
    w, h = res["image_size"]
    lines = [
        f"synth kitti {w}x{h}, {res['frames']} frames, 1 worker: {s['frames_per_s_wall']:.2f} frames/s (wall), "
        f"{s['frames_per_s_cpu']:.2f} frames/s (CPU time); p50 {s['ms_per_frame_p50']:.0f} ms, p95 {s['ms_per_frame_p95']:.0f} ms",
        "  stages (ms/frame): " + ", ".join(f"{k} {v:.0f}" for k, v in s["stage_ms"].items()),
    ]
    for p in res["pools"]:
        lines.append(
            f"{p['workers']} workers: {p['frames_per_s']:.2f} frames/s total, {p['per_worker']:.2f} per worker "
            f"(process start-up included); {p['per_worker_in_worker']:.2f} frames/s per worker timed inside the workers"
        )
    lines.append(f"target: >= {res['target_frames_per_s_per_worker']:.1f} frames/s per worker at 1242x375")
    return "\n".join(lines)
