"""KITTI-like ground truth and noisy predictions, for the benchmark and for cross-checking against
the devkit: real label/result files, every class of the label set, DontCare regions, truncation,
occlusion, boxes near the minimum heights, score ties and crowded frames."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from monojsg.geometry import (
    KittiObjects,
    boxes2d_from_points,
    project_box_corners,
    ry_to_alpha,
    write_kitti_label,
)

#: KITTI object-benchmark P2 of a typical drive (2011_09_26) and the image size.
KITTI_P2 = np.array(
    [[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]]
)
KITTI_IMAGE_WH = (1242, 375)

#: Class mix and mean dimensions (h, w, l) close to the KITTI training labels.
_CLASSES = ("Car", "Pedestrian", "Cyclist", "Van", "Person_sitting", "Truck", "Tram", "Misc", "DontCare")
_CLASS_P = np.array([0.52, 0.13, 0.06, 0.06, 0.01, 0.03, 0.01, 0.03, 0.15])
#: Frozen fixture values (close to the KITTI means, :data:`monojsg.geometry.KITTI_CLASS_MEAN_HWL`): the
#: devkit-port report pinned in ``tests/test_eval_kitti_devkit.py`` was computed on files drawn with them.
_DIMS = {
    "Car": (1.53, 1.63, 3.88),
    "Pedestrian": (1.76, 0.66, 0.84),
    "Cyclist": (1.74, 0.60, 1.76),
    "Van": (2.21, 1.90, 5.08),
    "Person_sitting": (1.27, 0.59, 0.80),
    "Truck": (3.25, 2.59, 10.1),
    "Tram": (3.53, 2.54, 16.1),
    "Misc": (1.91, 1.51, 3.58),
}


def _objects(rows: list[tuple]) -> KittiObjects:
    if not rows:
        return KittiObjects.empty()
    cls, trunc, occ, alpha, box, dims, loc, ry, score = zip(*rows)
    return KittiObjects(
        cls=np.asarray(cls, dtype=object),
        truncated=np.asarray(trunc, dtype=np.float64),
        occluded=np.asarray(occ, dtype=np.int64),
        alpha=np.asarray(alpha, dtype=np.float64),
        box2d=np.asarray(box, dtype=np.float64).reshape(-1, 4),
        dims_hwl=np.asarray(dims, dtype=np.float64).reshape(-1, 3),
        location=np.asarray(loc, dtype=np.float64).reshape(-1, 3),
        rotation_y=np.asarray(ry, dtype=np.float64),
        score=np.asarray(score, dtype=np.float64),
    )


def synth_frame(rng: np.random.Generator, n_objects: int = 10, crowded: bool = False) -> tuple[KittiObjects, KittiObjects]:
    """One frame: ground truth (label_2 semantics) and predictions (result semantics, scored)."""
    W, H = KITTI_IMAGE_WH
    gt_rows: list[tuple] = []
    dt_rows: list[tuple] = []
    n = max(1, int(rng.poisson(n_objects)))
    centres = []
    for _ in range(n):
        cls = str(rng.choice(_CLASSES, p=_CLASS_P))
        if cls == "DontCare":
            x1, y1 = rng.uniform(0, W - 40), rng.uniform(120, H - 20)
            box = (x1, y1, min(x1 + rng.uniform(10, 120), W - 1), min(y1 + rng.uniform(8, 60), H - 1))
            gt_rows.append((cls, -1.0, -1, -10.0, box, (-1.0, -1.0, -1.0), (-1000.0, -1000.0, -1000.0), -10.0, np.nan))
            continue
        h, w, l = (d * rng.uniform(0.85, 1.15) for d in _DIMS[cls])
        if crowded and centres and rng.random() < 0.6:  # put it next to an earlier object
            cx, cz = centres[int(rng.integers(len(centres)))]
            x, z = cx + rng.normal(0, 1.2), max(cz + rng.normal(0, 1.5), 3.0)
        else:
            z = rng.uniform(4.0, 55.0)
            x = rng.uniform(-0.55, 0.55) * z + rng.normal(0, 2)
        y = 1.65 + rng.normal(0, 0.15)
        ry = rng.uniform(-math.pi, math.pi)
        centres.append((x, z))
        loc, dims = np.array([x, y, z]), np.array([h, w, l])
        uv, zc = project_box_corners(loc[None], dims[None], np.array([ry]), KITTI_P2)
        if (zc <= 0.3).any():
            continue
        full = boxes2d_from_points(uv)[0]
        clip = boxes2d_from_points(uv, W, H)[0]
        area_full = (full[2] - full[0]) * (full[3] - full[1])
        area_clip = max(clip[2] - clip[0], 0) * max(clip[3] - clip[1], 0)
        if area_clip < 4:
            continue
        trunc = float(np.clip(1 - area_clip / area_full, 0, 1))
        if rng.random() < 0.1:  # labels written with 2 decimals hit the thresholds exactly
            trunc = float(rng.choice([0.0, 0.15, 0.3, 0.5]))
        occ = int(rng.choice(4, p=[0.5, 0.3, 0.15, 0.05]))
        alpha = float(ry_to_alpha(ry, x, z))
        box = tuple(clip)
        if rng.random() < 0.05:  # heights exactly at the minimum-height limits
            box = (clip[0], clip[1], clip[2], clip[1] + float(rng.choice([25.0, 40.0])))
        gt_rows.append((cls, trunc, occ, alpha, box, tuple(dims), tuple(loc), ry, np.nan))

        # the prediction: most Car/Pedestrian/Cyclist found (Van sometimes called Car), noisy
        pred_cls = {"Van": "Car", "Person_sitting": "Pedestrian"}.get(cls, cls) if rng.random() < 0.3 else cls
        if pred_cls not in ("Car", "Pedestrian", "Cyclist") or rng.random() > 0.85:
            continue
        q = rng.uniform(0, 1)  # quality: better boxes get higher scores
        sz = 0.02 + 0.08 * (1 - q)
        ploc = loc + rng.normal(0, [sz * 3, sz * 2, sz * z * 0.3])
        pdims = dims * (1 + rng.normal(0, 0.08 * (1 - q) + 0.01, 3))
        pry = ry + rng.normal(0, 0.25 * (1 - q)) + (math.pi if rng.random() < 0.05 else 0.0)
        pbox = np.array(box) + rng.normal(0, 1 + 6 * (1 - q), 4)
        pbox = (pbox[0], pbox[1], max(pbox[2], pbox[0] + 1), max(pbox[3], pbox[1] + 1))
        score = float(np.clip(0.6 * q + 0.4 * rng.random(), 0.01, 0.999))
        if rng.random() < 0.1:
            score = round(score, 1)  # score ties
        dt_rows.append((pred_cls, -1.0, -1, float(ry_to_alpha(pry, ploc[0], ploc[2])), pbox, tuple(pdims), tuple(ploc), pry, score))
        if crowded and rng.random() < 0.2:  # a duplicate detection
            dt_rows.append((pred_cls, -1.0, -1, dt_rows[-1][3], pbox, tuple(pdims), tuple(ploc + 0.2), pry, score * 0.9))
    for _ in range(int(rng.poisson(2))):  # false positives
        cls = str(rng.choice(("Car", "Pedestrian", "Cyclist"), p=[0.6, 0.3, 0.1]))
        h, w, l = _DIMS[cls]
        z = rng.uniform(5, 50)
        x = rng.uniform(-0.5, 0.5) * z
        loc = np.array([x, 1.65, z])
        dims = np.array([h, w, l])
        ry = rng.uniform(-math.pi, math.pi)
        uv, _ = project_box_corners(loc[None], dims[None], np.array([ry]), KITTI_P2)
        box = tuple(boxes2d_from_points(uv, W, H)[0])
        dt_rows.append((cls, -1.0, -1, float(ry_to_alpha(ry, x, z)), box, tuple(dims), tuple(loc), ry, float(rng.uniform(0.01, 0.7))))
    return _objects(gt_rows), _objects(dt_rows)


def synth_dataset(n_frames: int, n_objects: int = 10, seed: int = 0, crowded: bool = False) -> tuple[dict, dict]:
    """``n_frames`` frames ``{"000000": KittiObjects}`` of ground truth and of predictions."""
    rng = np.random.default_rng(seed)
    gt: dict[str, KittiObjects] = {}
    dt: dict[str, KittiObjects] = {}
    for i in range(n_frames):
        g, d = synth_frame(rng, n_objects, crowded)
        fid = f"{i:06d}"
        gt[fid] = g
        if len(d) or rng.random() < 0.5:  # some frames have no result file at all
            dt[fid] = d
    return gt, dt


def write_dataset(gt: dict, dt: dict, gt_dir: str | Path, pred_dir: str | Path) -> None:
    """Write label_2-style ground truth and result files (the shared exporter, 2/4 decimals)."""
    gt_dir, pred_dir = Path(gt_dir), Path(pred_dir)
    gt_dir.mkdir(parents=True, exist_ok=True)
    pred_dir.mkdir(parents=True, exist_ok=True)
    for fid, objs in gt.items():
        write_kitti_label(gt_dir / f"{fid}.txt", objs, with_score=False)
    for fid, objs in dt.items():
        write_kitti_label(pred_dir / f"{fid}.txt", objs, with_score=True)
