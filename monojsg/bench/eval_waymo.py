"""``monojsg bench eval-waymo``: time the evaluator on a synthetic Waymo-sized validation set.

The synthetic set imitates a monocular detector on the Waymo validation split (39,848 FRONT frames
in the paper's protocol): ~``boxes_per_frame`` GT per frame (70 % vehicles, 25 % pedestrians, 5 %
cyclists, 2–80 m ahead, ±25 m lateral, a few without lidar points, ~10 % with ≤ 5 points), 80 % of
them detected with range-growing depth noise, size and heading noise (5 % flipped by π), 10 % of the
detections duplicated nearby, and ~2 false positives per frame.
"""

from __future__ import annotations

import time

import numpy as np

from monojsg.evaluation.waymo.metrics import WaymoEvalConfig, evaluate_waymo
from monojsg.evaluation.waymo.tables import BoxTable

_SIZES = {1: (4.6, 2.0, 1.7), 2: (0.9, 0.9, 1.75), 4: (1.8, 0.7, 1.75)}


def synthetic_tables(num_frames: int, boxes_per_frame: int = 10, seed: int = 0) -> tuple[BoxTable, BoxTable]:
    """A ground-truth and a prediction table of ``num_frames`` frames (vehicle frame)."""
    rng = np.random.default_rng(seed)
    n_gt = rng.poisson(boxes_per_frame, num_frames)
    frame = np.repeat(np.arange(num_frames), n_gt)
    n = len(frame)
    types = rng.choice([1, 2, 4], size=n, p=[0.7, 0.25, 0.05]).astype(np.int8)
    base = np.array([_SIZES[int(t)] for t in (1, 2, 4)])
    size = base[np.searchsorted([1, 2, 4], types)] * rng.normal(1.0, 0.08, (n, 3))
    center = np.stack([rng.uniform(2, 80, n), rng.uniform(-25, 25, n), size[:, 2] / 2 + rng.normal(0, 0.1, n)], 1)
    heading = rng.uniform(-np.pi, np.pi, n)
    npts = np.maximum(rng.lognormal(4.0, 1.5, n).astype(np.int64) - 2, 0)
    difficulty = np.where(rng.random(n) < 0.05, 2, 0).astype(np.int8)
    seg = np.array([f"segment-{i // 199:05d}" for i in range(num_frames)], dtype=object)
    ts = 1_500_000_000_000_000 + np.arange(num_frames, dtype=np.int64) * 100_000
    gt = BoxTable(
        segment=seg[frame], timestamp_micros=ts[frame], type=types, center=center, size=size, heading=heading,
        score=np.ones(n, np.float32), num_lidar_points=npts, difficulty=difficulty,
    )
    det = rng.random(n) < 0.8
    idx = np.flatnonzero(det)
    dup = idx[rng.random(len(idx)) < 0.1]
    src = np.concatenate([idx, dup])
    m = len(src)
    r = np.linalg.norm(center[src], axis=1)
    ray = center[src] / r[:, None]
    pc = center[src] + ray * rng.normal(0, 0.02 * r + 0.1)[:, None] + rng.normal(0, 0.1, (m, 3))
    ps = size[src] * rng.normal(1.0, 0.05, (m, 3))
    ph = heading[src] + rng.normal(0, 0.1, m) + np.where(rng.random(m) < 0.05, np.pi, 0.0)
    score = np.clip(rng.beta(4, 2, m) - 0.2 * (np.arange(m) >= len(idx)), 0, 1)
    fp_count = rng.poisson(2, num_frames)
    fp_frame = np.repeat(np.arange(num_frames), fp_count)
    k = len(fp_frame)
    fp_types = rng.choice([1, 2, 4], size=k, p=[0.7, 0.25, 0.05]).astype(np.int8)
    fp_size = base[np.searchsorted([1, 2, 4], fp_types)]
    fp_center = np.stack([rng.uniform(2, 80, k), rng.uniform(-25, 25, k), fp_size[:, 2] / 2], 1)
    pred = BoxTable(
        segment=np.concatenate([seg[frame[src]], seg[fp_frame]]),
        timestamp_micros=np.concatenate([ts[frame[src]], ts[fp_frame]]),
        type=np.concatenate([types[src], fp_types]),
        center=np.concatenate([pc, fp_center]),
        size=np.concatenate([ps, fp_size]),
        heading=np.concatenate([ph, rng.uniform(-np.pi, np.pi, k)]),
        score=np.concatenate([score, rng.beta(2, 4, k)]).astype(np.float32),
        num_lidar_points=np.zeros(m + k, np.int64),
        difficulty=np.zeros(m + k, np.int8),
    )
    return gt, pred


def run_benchmark(num_frames: int = 40_000, boxes_per_frame: int = 10, mode: str = "3d", seed: int = 0) -> dict:
    """Build the synthetic set, evaluate it once, and return the timings (s) and headline metrics."""
    t0 = time.perf_counter()
    gt, pred = synthetic_tables(num_frames, boxes_per_frame, seed)
    t1 = time.perf_counter()
    cfg = WaymoEvalConfig.detection() if mode == "3d" else WaymoEvalConfig.let()
    result = evaluate_waymo(gt, pred, cfg)
    t2 = time.perf_counter()
    return {
        "frames": num_frames,
        "gt_boxes": len(gt),
        "pred_boxes": len(pred),
        "mode": mode,
        "generate_s": round(t1 - t0, 3),
        "evaluate_s": round(t2 - t1, 3),
        "metrics": result.headline(),
        "report": result.format_report(),
    }
