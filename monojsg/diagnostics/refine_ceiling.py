"""Ceiling of the 2D–3D constraint: how far *any* refinement could bring the depth with these inputs.

The refinement (Sec. 4) reads depth from one relation: the NOC ``n(p)`` of the object pixels
``p``, placed with the proposal's dimensions and yaw and moved along the viewing ray of its
projected centre to depth ``z``, project back onto ``p``. Its accuracy is bounded by the accuracy
of those four inputs and by how many pixels carry them. :class:`CeilingReport` measures the bound
on a trained detector, without training a refiner:

1. Take each detection proposal (top-K) matched to a GT box (2D IoU ≥ 0.5, as
   :class:`~monojsg.diagnostics.refine_eval.DepthReport`).
2. Take the GT object's lidar NOC cells from the loader's NOC target map — at stride 1 these are
   (nearly) the per-point lidar NOC at their own pixels; at the model's stride 4 they are the cells
   the NOC head is trained on.
3. For each *row*, pick every input from the GT or from the detector (NOC: the predicted NOC map
   sampled at the same pixels; dims, yaw, projected centre: the proposal's), and take the depth
   that minimises the dense geometric energy ``mean_p ‖π(z; n(p)) − p‖`` (pixels) over a fine grid
   around the proposal's depth — the paper's ``dense-geo`` constraint (Table 4) at point level.
4. Report the median |depth error| of that geometric depth, and the best *fixed* blend
   ``w·z_geo + (1 − w)·ẑ`` with the proposal depth (``w`` chosen on the same data: an optimistic
   bound for a refinement that fuses the two).

The row with every input from the GT is the resolution bound (the energy's own precision); a row
with one predicted input shows how much that input alone costs. When even the best blend of the
"all predicted" row barely beats ẑ, a refinement network fed the same inputs has nothing to learn
— the stage-1 quantities (dims, yaw, NOC) must improve first. ``monojsg diagnose refine`` prints it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from monojsg.diagnostics.refine_eval import DEFAULT_IOU_THRESHOLD
from monojsg.geometry import wrap_angle
from monojsg.models.cost_volume import Proposals, candidate_centres, project_noc_candidates
from monojsg.models.losses import cell_centres
from monojsg.models.matching import match_proposals
from monojsg.models.roi import sample_points

#: Inputs of the constraint that a row takes from the detector instead of the GT.
CEILING_INPUTS = ("noc", "dims", "yaw", "centre")
#: The report's rows: name → the inputs taken from the detector (the rest from the GT).
CEILING_ROWS: dict[str, tuple[str, ...]] = {
    "all GT": (),
    "pred. NOC": ("noc",),
    "pred. dims": ("dims",),
    "pred. yaw": ("yaw",),
    "pred. centre": ("centre",),
    "pred. dims+yaw+centre": ("dims", "yaw", "centre"),
    "all pred.": CEILING_INPUTS,
}
#: Blend weights tried for the best fixed blend ``w·z_geo + (1 − w)·ẑ``.
BLEND_WEIGHTS = np.linspace(0.0, 1.0, 21)


def object_noc_points(
    noc_map: Tensor, noc_mask: Tensor, noc_obj: Tensor, batch_idx: Tensor, slot: Tensor, stride: int, max_points: int = 1024
) -> tuple[Tensor, Tensor, Tensor]:
    """The lidar NOC cells of given objects, padded: pixel positions, NOC and validity.

    Args:
        noc_map: ``Tensor[B, 3, Hn, Wn]`` GT NOC target map; noc_mask: ``Tensor[B, 1, Hn, Wn]``;
        noc_obj: ``Tensor[B, Hn, Wn]`` slot of the object owning each cell (−1: none).
        batch_idx, slot: ``Tensor[N]`` image and object slot of each of the N objects.
        stride: the maps' stride (cell ``(i, j)`` sits at input pixel ``(s·j + (s−1)/2, s·i + (s−1)/2)``).
        max_points: at most this many cells per object (evenly spaced in raster order when it has more).
    Returns:
        ``uv [N, M, 2]`` (input px), ``noc [N, M, 3]``, ``valid [N, M]`` (bool), ``M ≤ max_points``.
    """
    n = batch_idx.shape[0]
    Hn, Wn = noc_obj.shape[-2:]
    own = (noc_obj[batch_idx].long() == slot[:, None, None].long()) & (noc_mask[batch_idx, 0] > 0)  # [N, Hn, Wn]
    flat = own.reshape(n, -1)
    count = flat.sum(1)
    m = max(1, min(int(count.max()) if n else 1, max_points))
    order = flat.to(torch.uint8).argsort(dim=1, descending=True, stable=True)  # the object's cells first
    # evenly spaced over each object's cells when it has more than m
    ar = torch.arange(m, device=flat.device)
    pick = torch.floor(ar[None] * (count.clamp(min=m)[:, None].double() / m)).long()
    order = order.gather(1, pick)
    valid = ar[None] < count[:, None]
    uv = cell_centres(Hn, Wn, stride, device=order.device, dtype=noc_map.dtype).reshape(-1, 2)[order]
    noc = noc_map[batch_idx].reshape(n, 3, -1).gather(2, order[:, None].expand(n, 3, m)).transpose(1, 2)
    return uv, noc, valid


def constraint_depth(
    uv: Tensor, noc: Tensor, valid: Tensor, centre_uv: Tensor, dims: Tensor, ry: Tensor, P: Tensor, z_cand: Tensor
) -> tuple[Tensor, Tensor]:
    """Argmin over candidates of the dense pixel energy ``mean_p ‖π(z_i; n(p)) − p‖`` at point level.

    Args:
        uv: ``Tensor[N, M, 2]`` pixels p; noc: ``Tensor[N, M, 3]`` their NOC; valid: ``Tensor[N, M]``.
        centre_uv ``[N, 2]``, dims ``[N, 3]`` (h, w, l), ry ``[N]``, P ``[N, 3, 4]``; z_cand ``[N, D]``.
    Returns:
        the depth ``Tensor[N]`` and the energy ``Tensor[N, D]`` (pixels).
    """
    centres = candidate_centres(centre_uv, z_cand, P)  # [N, D, 3]
    phat = project_noc_candidates(noc[:, None], centres, dims, ry, P)[:, :, 0]  # [N, D, M, 2]
    err = (phat - uv[:, None]).norm(dim=-1)
    w = valid[:, None].to(err.dtype)
    energy = (err * w).sum(-1) / w.sum(-1).clamp(min=1.0)
    return z_cand.gather(1, energy.argmin(dim=1, keepdim=True))[:, 0], energy


class CeilingReport:
    """Accumulates the geometric-constraint ceiling (module docstring) over batches.

    Args:
        span_m, step_m: the candidate grid ``ẑ + [−span, span]`` in steps of ``step`` (m).
        min_points: objects with fewer lidar NOC cells are left out (counted in ``skipped_few_points``).
        iou_threshold: proposal-to-GT matching (2D IoU).
    """

    def __init__(self, span_m: float = 8.0, step_m: float = 0.05, min_points: int = 3, iou_threshold: float = DEFAULT_IOU_THRESHOLD):
        if span_m <= 0 or step_m <= 0:
            raise ValueError("span and step must be > 0")
        self.offsets = torch.arange(-span_m, span_m + 0.5 * step_m, step_m, dtype=torch.float64)
        self.min_points = int(min_points)
        self.iou_threshold = float(iou_threshold)
        self.skipped = 0
        self._rows: dict[str, list[np.ndarray]] = {}

    def _add(self, key: str, v: Tensor) -> None:
        self._rows.setdefault(key, []).append(v.detach().cpu().double().numpy())

    @torch.no_grad()
    def update(self, props: Proposals, noc_pred: Tensor, noc_stride: int, batch: dict[str, Any], gt_stride: int) -> int:
        """Add one batch; returns how many proposals entered the report.

        Args:
            props: detection proposals (input frame). noc_pred: ``Tensor[B, 3, h, w]`` predicted NOC map
                at stride ``noc_stride``.
            batch: the batch (GT ``boxes2d``, ``mask``, ``depth``, ``dims``, ``boxes3d``, ``center_3d``, ``P2``),
                with its NOC targets ``noc_map``, ``noc_mask``, ``noc_obj`` at stride ``gt_stride``.
        """
        gi, _, matched = match_proposals(props.box2d, props.batch_idx, batch["boxes2d"], batch["mask"], self.iou_threshold)
        if not bool(matched.any()):
            return 0
        pr = props[matched]
        b, g = pr.batch_idx, gi[matched]
        uv, noc_gt, valid = object_noc_points(batch["noc_map"].double(), batch["noc_mask"], batch["noc_obj"], b, g, gt_stride)
        keep = valid.sum(1) >= self.min_points
        self.skipped += int((~keep).sum())
        if not bool(keep.any()):
            return 0
        pr, b, g, uv, noc_gt, valid = pr[keep], b[keep], g[keep], uv[keep], noc_gt[keep], valid[keep]
        noc_pd = sample_points(noc_pred.double(), uv, b, noc_stride).transpose(1, 2)  # [N, M, 3]
        P = batch["P2"].double()[b]
        z_gt = batch["depth"].double()[b, g]
        truth = {
            "noc": noc_gt,
            "dims": batch["dims"].double()[b, g],
            "yaw": batch["boxes3d"].double()[b, g, 6],
            "centre": batch["center_3d"].double()[b, g],
        }
        pred = {"noc": noc_pd, "dims": pr.dims.double(), "yaw": pr.ry.double(), "centre": pr.centre_uv.double()}
        prior = pr.depth.double()
        z_cand = prior[:, None] + self.offsets[None].to(prior.device)
        for name, use in CEILING_ROWS.items():
            x = {k: (pred[k] if k in use else truth[k]) for k in CEILING_INPUTS}
            z, _ = constraint_depth(uv, x["noc"], valid, x["centre"], x["dims"], x["yaw"], P, z_cand)
            self._add(name, z)
        self._add("prior", prior)
        self._add("target", z_gt)
        self._add("points", valid.sum(1))
        self._add("dims_rel_err", (pred["dims"] / truth["dims"] - 1).abs())
        self._add("yaw_abs_err", wrap_angle(pred["yaw"] - truth["yaw"]).abs())
        self._add("centre_err_px", (pred["centre"] - truth["centre"]).norm(dim=1))
        w = valid.to(noc_gt.dtype)
        self._add("noc_l1", ((noc_pd - noc_gt).abs().mean(-1) * w).sum(1) / w.sum(1))
        return int(keep.sum())

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.concatenate(v) for k, v in self._rows.items()}

    def summary(self) -> dict[str, Any]:
        """Per row: median / mean |error|, change of the median vs ẑ, signed median, best fixed blend."""
        a = self.arrays()
        if not a:
            return {"matched": 0, "skipped_few_points": self.skipped}
        e0 = np.abs(a["prior"] - a["target"])
        med0 = float(np.median(e0))
        rows = {}
        for name in CEILING_ROWS:
            z = a[name]
            e = np.abs(z - a["target"])
            blends = [float(np.median(np.abs(w * z + (1 - w) * a["prior"] - a["target"]))) for w in BLEND_WEIGHTS]
            k = int(np.argmin(blends))
            rows[name] = {
                "median_abs_err_m": float(np.median(e)),
                "mean_abs_err_m": float(e.mean()),
                "median_rel_change": float(np.median(e)) / med0 - 1 if med0 > 0 else None,
                "signed_median_m": float(np.median(z - a["target"])),
                "best_blend_weight": float(BLEND_WEIGHTS[k]),
                "best_blend_median_abs_err_m": blends[k],
                "best_blend_rel_change": blends[k] / med0 - 1 if med0 > 0 else None,
            }
        dims = a["dims_rel_err"]
        return {
            "matched": int(e0.shape[0]),
            "skipped_few_points": self.skipped,
            "prior_median_abs_err_m": med0,
            "prior_mean_abs_err_m": float(e0.mean()),
            "prior_median_rel_err": float(np.median(e0 / np.maximum(a["target"], 1e-6))),
            "median_points": float(np.median(a["points"])),
            "inputs": {
                "dims_median_rel_err_hwl": [float(np.median(dims[:, i])) for i in range(3)],
                "yaw_median_abs_err_rad": float(np.median(a["yaw_abs_err"])),
                "centre_median_err_px": float(np.median(a["centre_err_px"])),
                "noc_median_l1": float(np.median(a["noc_l1"])),
            },
            "grid": {"span_m": float(-self.offsets[0]), "step_m": float(self.offsets[1] - self.offsets[0])},
            "rows": rows,
        }


def format_ceiling(s: dict[str, Any]) -> str:
    """Text table of :meth:`CeilingReport.summary`."""
    if not s.get("matched"):
        return f"ceiling: no matched proposal with enough lidar NOC cells (skipped {s.get('skipped_few_points', 0)})"
    i = s["inputs"]
    h, w, length = i["dims_median_rel_err_hwl"]
    lines = [
        f"ceiling of the 2D–3D constraint: {s['matched']} matched proposals, median {s['median_points']:.0f} lidar NOC"
        f" cells each (skipped {s['skipped_few_points']} with too few)",
        f"  proposal depth ẑ: median |Δz| {s['prior_median_abs_err_m']:.3f} m ({100 * s['prior_median_rel_err']:.1f} % of z)",
        f"  detector inputs: dims |rel. err| h {100 * h:.1f} % w {100 * w:.1f} % l {100 * length:.1f} %;"
        f" |yaw err| {i['yaw_median_abs_err_rad']:.3f} rad; centre {i['centre_median_err_px']:.2f} px; NOC L1 {i['noc_median_l1']:.3f}",
        f"  {'row (inputs from the detector)':<28} {'median':>8} {'vs ẑ':>8} {'signed':>8}   best blend w → median (vs ẑ)",
    ]
    def pct(x: float | None) -> str:
        return "n/a" if x is None else f"{100 * x:+.1f}%"

    for name, r in s["rows"].items():
        lines.append(
            f"  {name:<28} {r['median_abs_err_m']:7.3f}m {pct(r['median_rel_change']):>8} {r['signed_median_m']:+7.2f}m"
            f"   w={r['best_blend_weight']:.2f} → {r['best_blend_median_abs_err_m']:.3f} m ({pct(r['best_blend_rel_change'])})"
        )
    return "\n".join(lines)
