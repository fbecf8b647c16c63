"""``monojsg bench eval-kitti``: time the KITTI evaluator on a val-sized synthetic result set."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from monojsg.evaluation.kitti.evaluate import evaluate_kitti, read_kitti_dirs
from monojsg.testing.kitti_eval import synth_dataset, write_dataset

#: Frames of the standard KITTI val split (3DOP split, 3,769 frames).
KITTI_VAL_FRAMES = 3769


def run_bench(frames: int = KITTI_VAL_FRAMES, objects: int = 10, seed: int = 0, workdir: str | Path | None = None) -> dict:
    """Generate KITTI-like labels and predictions, write them as files, then time reading them back
    and evaluating (all classes, both overlap sets, bbox/bev/3d/aos, R11 and R40).

    Returns a dict of timings (seconds) and sizes, and the result's headline table.
    """
    t0 = time.perf_counter()
    gt, dt = synth_dataset(frames, n_objects=objects, seed=seed)
    t_gen = time.perf_counter() - t0
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        write_dataset(gt, dt, root / "label_2", root / "pred")
        t_write = time.perf_counter() - t0
        t0 = time.perf_counter()
        gt_r, dt_r = read_kitti_dirs(root / "label_2", root / "pred")
        t_read = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = evaluate_kitti(gt_r, dt_r)
    t_eval = time.perf_counter() - t0
    return {
        "frames": frames,
        "gt_objects": sum(len(v) for v in gt_r.values()),
        "detections": sum(len(v) for v in dt_r.values()),
        "generate_s": t_gen,
        "write_s": t_write,
        "read_s": t_read,
        "evaluate_s": t_eval,
        "read_and_evaluate_s": t_read + t_eval,
        "headline": result.headline(),
    }
