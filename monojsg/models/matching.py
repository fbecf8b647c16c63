"""Each refinement proposal's best-IoU ground-truth box within its own image.

The refinement's positives (``MonoJSG`` trains on the proposals whose best 2D IoU with a GT of their
image is ≥ ``refine.iou_threshold``), its test-time inputs (a GT box for a matched proposal) and its
depth report (``monojsg.diagnostics.refine_eval``) all match this way. The IoU is the KITTI devkit's
(:func:`monojsg.geometry.iou.box_iou_2d_torch`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from monojsg.geometry.iou import box_iou_2d_torch


def match_proposals(
    box2d: Tensor, batch_idx: Tensor, gt_boxes: Tensor, gt_mask: Tensor, iou_threshold: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Best-IoU GT of each proposal within its own image.

    Args:
        box2d: ``Tensor[N, 4]`` proposal boxes (input px); batch_idx: ``Tensor[N]``.
        gt_boxes: ``Tensor[B, K, 4]`` GT boxes (input px); gt_mask: ``Tensor[B, K]`` (bool).
        iou_threshold: a proposal is matched when its best IoU is ≥ this.
    Returns:
        ``gt_index [N]`` (slot 0..K−1 of the best GT, −1 if the image has none), ``iou [N]`` (best IoU),
        ``matched [N]`` (bool, ``iou ≥ iou_threshold``).
    """
    n = box2d.shape[0]
    gt_index = torch.full((n,), -1, dtype=torch.long, device=box2d.device)
    best_iou = box2d.new_zeros(n)
    mask = gt_mask.bool()
    for b in torch.unique(batch_idx).tolist():
        sel = (batch_idx == b).nonzero(as_tuple=True)[0]
        gt = mask[b].nonzero(as_tuple=True)[0]
        if gt.numel() == 0 or sel.numel() == 0:
            continue
        iou = box_iou_2d_torch(box2d[sel], gt_boxes[b, gt])
        best, arg = iou.max(dim=1)
        gt_index[sel] = gt[arg]
        best_iou[sel] = best
    return gt_index, best_iou, best_iou >= iou_threshold
