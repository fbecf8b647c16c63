"""The periodic validation hook: predict, write KITTI result files, evaluate with the KITTI protocol.

Predictions are ``model.predict`` outputs (original image coordinates), written per frame with the
shared exporter (:func:`monojsg.geometry.write_kitti_label`) under
``<work_dir>/val/iter_XXXXXXX/data/<frame_id>.txt``. Ground truth comes from the trainer's
``val_gt`` or from the val shards (:func:`monojsg.evaluation.kitti.read_shard_ground_truth`). Metrics come from
``monojsg.evaluation.kitti.evaluate_kitti``; the headline numbers are flattened to
``val/<key>`` scalars in the logs (AP|R40, percent).
"""

from __future__ import annotations

import json
from typing import Any

import torch

from monojsg.evaluation.kitti import read_shard_ground_truth
from monojsg.geometry import KittiObjects, result_file_name, write_kitti_label

from .data import move_to


def predict_loader(model, loader, device: torch.device, max_frames: int | None = None) -> dict[str, KittiObjects]:
    """``{frame_id: detections}`` over a loader (this rank's share)."""
    dets: dict[str, KittiObjects] = {}
    for batch in loader:
        batch = move_to(batch, device)
        outputs = model(batch)
        for fid, d in zip(batch["frame_id"], model.predict(batch, outputs)):
            dets[str(fid)] = d
        if max_frames is not None and len(dets) >= max_frames:
            break
    return dets


def evaluate(gt: dict[str, KittiObjects], dets: dict[str, KittiObjects], classes) -> tuple[dict[str, float], str]:
    """KITTI AP (``monojsg.evaluation.kitti``): AP|R40 scalars and the printed report + headline table.

    Scalar keys are the evaluator's flat keys restricted to R40, e.g. ``Car_bev_moderate_R40_loose``
    (Car BEV AP|R40 at IoU 0.5) and ``Car_3d_moderate_R40_strict`` (IoU 0.7); values in percent.
    """
    from monojsg.evaluation.kitti import evaluate_kitti

    ids = sorted(gt)
    result = evaluate_kitti({i: gt[i] for i in ids}, {i: dets.get(i, KittiObjects.empty()) for i in ids},
                            classes=tuple(c for c in classes if c in ("Car", "Pedestrian", "Cyclist")))  # fmt: skip
    flat = result.to_dict()["flat"]
    metrics = {k: float(v) for k, v in flat.items() if v is not None and "_R40_" in k}
    return metrics, result.format_report() + "\n" + result.headline()


def run_validation(trainer, loader) -> dict[str, Any]:
    """Validation as the trainer calls it, on rank 0 only (the bare module, no collectives)."""
    model = trainer.model
    dets = predict_loader(model, loader, trainer.device, trainer.cfg.data.val_max_frames)
    out_dir = trainer.work_dir / "val" / f"iter_{trainer.iteration:07d}" / "data"
    out_dir.mkdir(parents=True, exist_ok=True)
    for fid, d in dets.items():
        write_kitti_label(out_dir / result_file_name(fid), d, with_score=True)
    metrics: dict[str, Any] = {"frames": len(dets), "detections": int(sum(len(d) for d in dets.values()))}
    gt = trainer.val_gt
    if gt is None and trainer.cfg.data.val_shards:
        gt = read_shard_ground_truth(trainer.cfg.data.val_shards, split=trainer.cfg.data.val_split)
        trainer.val_gt = gt
    if gt:
        gt = {k: v for k, v in gt.items() if k in dets}
        scalars, report = evaluate(gt, dets, trainer.cfg.model.classes)
        metrics.update(scalars)
        (out_dir.parent / "report.txt").write_text(report)
        (out_dir.parent / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics
