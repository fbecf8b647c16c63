"""Depth report of the refinement: per proposal matched to a GT, |depth error| before and after.

Issue 6's done-when measures the refinement on the val split as follows. Take each detection
proposal (top-K, no GT jitter) whose best 2D IoU with a GT box of its image is ≥ 0.5. Its depth
error before refinement is the proposal depth ẑ (the detector's) minus the GT depth of that box,
and after refinement it is ẑ_refine minus the same GT depth. Both are the camera z of the gravity
centre, in metres. :class:`DepthReport` collects these from ``MonoJSG.forward`` outputs, batch by
batch. ``summary()`` gives the median, mean and p90 of |error| before and after, the relative
change of the median, the fraction of proposals made better, how often the GT depth lies inside
the candidate grid, and the mean Δz. The last two are the numbers you need to check when the
refinement does not help.

``monojsg infer --depth-report`` uses it (``R/depth_report.json``); :func:`evaluate_refinement`
gives it with the KITTI AP refined and unrefined (``monojsg diagnose refine-curve``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from monojsg.geometry import KittiObjects
from monojsg.models.matching import match_proposals
from monojsg.train.data import move_to
from monojsg.train.validation import evaluate

#: Matching threshold of the done-when (and of the paper's positives): best 2D IoU with a GT ≥ 0.5.
DEFAULT_IOU_THRESHOLD = 0.5


class DepthReport:
    """Accumulates the matched-proposal depth errors of ``MonoJSG.forward`` outputs over batches.

    Args:
        num_candidates: D, for the in-grid check (the grid spans ``ẑ + Δz·[−D/2, D/2 − 1]``).
        class_names: names of the class ids (for the per-class breakdown by the matched GT's class).
        iou_threshold: matching threshold (2D IoU with a GT of the same image).
    """

    def __init__(self, num_candidates: int, class_names: tuple[str, ...] | list[str] = (), iou_threshold: float = DEFAULT_IOU_THRESHOLD):
        self.num_candidates = int(num_candidates)
        self.class_names = list(class_names)
        self.iou_threshold = float(iou_threshold)
        self._rows: dict[str, list[np.ndarray]] = {k: [] for k in ("prior", "refined", "target", "step", "cls", "iou")}
        self.num_proposals = 0
        self._noc: dict[str, list[float]] = {}

    @torch.no_grad()
    def update(self, outputs: dict[str, Tensor], batch: dict[str, Any]) -> int:
        """Add the detection proposals of one batch; returns how many of them matched a GT."""
        for key in ("refine_depth", "refine_prior_depth", "refine_box2d", "refine_batch_idx", "refine_is_detection", "refine_step"):
            if key not in outputs:
                raise KeyError(f"DepthReport needs MonoJSG outputs with {key!r} (is model.refine.enabled on?)")
        for key in ("mask", "boxes2d", "depth", "cls_ids"):
            if key not in batch:
                raise KeyError(f"DepthReport needs a batch with ground truth ({key!r} missing)")
        for key in ("refine_noc_l1", "head_noc_l1"):  # NOC quality at the lidar cells (sum, count)
            if key in outputs:
                s, c = (float(v) for v in outputs[key])
                acc = self._noc.setdefault(key, [0.0, 0.0])
                acc[0] += s
                acc[1] += c
        det = outputs["refine_is_detection"].bool()
        self.num_proposals += int(det.sum())
        box = outputs["refine_box2d"][det].float()
        bidx = outputs["refine_batch_idx"][det]
        gt_boxes = batch["boxes2d"].to(box.device)
        gi, iou, matched = match_proposals(box, bidx, gt_boxes, batch["mask"].to(box.device), self.iou_threshold)
        if not bool(matched.any()):
            return 0
        bm, gm = bidx[matched], gi[matched]
        rows = {
            "prior": outputs["refine_prior_depth"][det][matched],
            "refined": outputs["refine_depth"][det][matched],
            "target": batch["depth"].to(box.device)[bm, gm],
            "step": outputs["refine_step"][det][matched],
            "cls": batch["cls_ids"].to(box.device)[bm, gm],
            "iou": iou[matched],
        }
        for k, v in rows.items():
            self._rows[k].append(v.detach().cpu().double().numpy() if k != "cls" else v.detach().cpu().numpy())
        return int(matched.sum())

    def arrays(self) -> dict[str, np.ndarray]:
        """The collected rows: ``prior, refined, target, step, iou`` (float64 ``[M]``) and ``cls`` (int64 ``[M]``)."""
        return {
            k: (np.concatenate(v) if v else np.zeros(0, dtype=np.int64 if k == "cls" else np.float64))
            for k, v in self._rows.items()
        }

    def _stats(self, a: dict[str, np.ndarray], sel: np.ndarray) -> dict[str, Any]:
        e0 = np.abs(a["prior"][sel] - a["target"][sel])
        e1 = np.abs(a["refined"][sel] - a["target"][sel])
        n = int(sel.sum())
        if n == 0:
            return {"matched": 0}
        half = self.num_candidates / 2.0
        off = (a["target"][sel] - a["prior"][sel]) / np.maximum(a["step"][sel], 1e-12)
        med0, med1 = float(np.median(e0)), float(np.median(e1))
        return {
            "matched": n,
            "median_abs_err_before_m": med0,
            "median_abs_err_after_m": med1,
            "median_rel_change": (med1 - med0) / med0 if med0 > 0 else None,
            "mean_abs_err_before_m": float(e0.mean()),
            "mean_abs_err_after_m": float(e1.mean()),
            "p90_abs_err_before_m": float(np.percentile(e0, 90)),
            "p90_abs_err_after_m": float(np.percentile(e1, 90)),
            "frac_improved": float((e1 < e0).mean()),
            "frac_target_in_grid": float(((off >= -half) & (off <= half - 1)).mean()),
            "mean_step_m": float(a["step"][sel].mean()),
            "mean_abs_correction_m": float(np.abs(a["refined"][sel] - a["prior"][sel]).mean()),
        }

    def summary(self) -> dict[str, Any]:
        """Statistics over all matched proposals, plus ``per_class`` (by the matched GT's class)."""
        a = self.arrays()
        out: dict[str, Any] = {
            "iou_threshold": self.iou_threshold,
            "num_candidates": self.num_candidates,
            "detection_proposals": self.num_proposals,
            **self._stats(a, np.ones(a["prior"].shape[0], dtype=bool)),
        }
        for key, (total, count) in self._noc.items():  # refine_noc_l1 (the cost volume's map), head_noc_l1
            out[key] = total / count if count > 0 else None
        per: dict[str, Any] = {}
        for c in np.unique(a["cls"]).tolist():
            name = self.class_names[c] if 0 <= c < len(self.class_names) else str(c)
            per[name] = self._stats(a, a["cls"] == c)
        out["per_class"] = per
        return out


def format_depth_report(s: dict[str, Any]) -> str:
    """One-paragraph text form of :meth:`DepthReport.summary`."""
    if not s.get("matched"):
        return f"depth report: no proposal matched a GT (IoU ≥ {s.get('iou_threshold')}) of {s.get('detection_proposals', 0)}"
    rel = s["median_rel_change"]
    lines = [
        f"depth report: {s['matched']} of {s['detection_proposals']} proposals matched a GT (2D IoU ≥ {s['iou_threshold']})",
        f"  |Δz| median {s['median_abs_err_before_m']:.3f} → {s['median_abs_err_after_m']:.3f} m"
        f" ({100 * rel:+.1f} %)" if rel is not None else "",
        f"  |Δz| mean   {s['mean_abs_err_before_m']:.3f} → {s['mean_abs_err_after_m']:.3f} m;"
        f" p90 {s['p90_abs_err_before_m']:.3f} → {s['p90_abs_err_after_m']:.3f} m",
        f"  improved {100 * s['frac_improved']:.1f} %; GT inside the grid {100 * s['frac_target_in_grid']:.1f} %;"
        f" mean Δz {s['mean_step_m']:.3f} m; mean |correction| {s['mean_abs_correction_m']:.3f} m",
    ]
    if s.get("refine_noc_l1") is not None:
        lines.append(f"  NOC L1 at the lidar cells: cost volume {s['refine_noc_l1']:.3f}, NOC head {s['head_noc_l1']:.3f}")
    for name, c in s.get("per_class", {}).items():
        if c.get("matched"):
            lines.append(
                f"  {name}: n={c['matched']} median {c['median_abs_err_before_m']:.3f} → {c['median_abs_err_after_m']:.3f} m,"
                f" mean {c['mean_abs_err_before_m']:.3f} → {c['mean_abs_err_after_m']:.3f} m"
            )
    return "\n".join(line for line in lines if line)


@torch.no_grad()
def evaluate_refinement(
    model,
    loader,
    device: torch.device,
    classes,
    gt: dict[str, KittiObjects] | None = None,
    iou_threshold: float = 0.5,
    max_frames: int | None = None,
) -> dict[str, Any]:
    """A stage-2 model on a labelled loader: the depth report and KITTI AP, refined and unrefined.

    One forward per batch gives both: ``model.predict(..., refine=False)`` is the detector alone on
    the same outputs. Returns ``{"depth": DepthReport.summary(), "ap_refined": {...}, "ap_unrefined":
    {...}, "frames": n}`` (AP|R40 scalars in percent, as :func:`monojsg.train.validation.evaluate`;
    empty without ``gt``).
    """
    model.eval()
    report = DepthReport(model.cfg.refine.num_candidates, model.cfg.classes, iou_threshold)
    refined: dict[str, KittiObjects] = {}
    plain: dict[str, KittiObjects] = {}
    for batch in loader:
        batch = move_to(batch, device)
        outputs = model(batch)
        report.update(outputs, batch)
        for fid, a, b in zip(batch["frame_id"], model.predict(batch, outputs), model.predict(batch, outputs, refine=False)):
            refined[str(fid)], plain[str(fid)] = a, b
        if max_frames is not None and len(refined) >= max_frames:
            break
    out: dict[str, Any] = {"frames": len(refined), "depth": report.summary(), "ap_refined": {}, "ap_unrefined": {}}
    if gt:
        gt = {k: v for k, v in gt.items() if k in refined}
        out["ap_refined"], _ = evaluate(gt, refined, classes)
        out["ap_unrefined"], _ = evaluate(gt, plain, classes)
    return out
