"""Decoding of the heads into 3D proposals and KITTI objects in the original image.

Two steps, so that the refinement (stage 2) can replace the depth in between:

1. :func:`decode_proposals` — 3×3 max-pool peaks, top-K over all classes, and every quantity of
   each peak as tensors **in the input image / input camera frame** (after resize, pad and flip).
2. :func:`proposals_to_kitti` — per image, to :class:`~monojsg.geometry.KittiObjects` in the
   **original** image: 2D boxes through the inverse of ``img_affine`` (flip included), 3D boxes
   un-mirrored with :func:`~monojsg.geometry.flip_boxes3d` for flipped inputs (resize and padding do
   not change the camera frame), alpha recomputed from the final box.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from monojsg.geometry import (
    KittiObjects,
    alpha_to_ry,
    apply_image_affine_to_uv,
    bottom_centre,
    decode_heading,
    flip_boxes3d,
    ry_to_alpha,
    unproject,
)

from .config import ModelConfig
from .losses import gather_at


def heatmap_peaks(heat: Tensor, k: int, pool_size: int = 3) -> tuple[Tensor, Tensor, Tensor]:
    """Top-``k`` local maxima over all classes.

    Args:
        heat: ``Tensor[B, C, H, W]`` scores in [0, 1].
    Returns:
        ``scores [B, k]``, ``classes [B, k]`` (int64), ``indices [B, k]`` (flat ``y·W + x``).
    """
    b, c, h, w = heat.shape
    hmax = F.max_pool2d(heat, pool_size, stride=1, padding=(pool_size - 1) // 2)
    peaks = heat * (hmax == heat).to(heat.dtype)
    k = min(k, c * h * w)
    scores, flat = peaks.reshape(b, -1).topk(k)
    return scores, flat // (h * w), flat % (h * w)


def decode_proposals(
    outputs: dict[str, Tensor],
    batch: dict,
    cfg: ModelConfig,
    k: int | None = None,
    heading_fn: Callable[[Tensor], Tensor] | None = None,
) -> dict[str, Tensor]:
    """Peaks → 3D proposals in the **input** camera frame (no threshold applied).

    Args:
        outputs: the detector's ``forward`` dict. batch: needs ``P2`` ``[B, 3, 4]`` and ``image``.
        k: number of peaks per image (default ``cfg.decode.max_detections``).
        heading_fn: ``box2d [B, k, 4] -> heading [B, k, 2·bins]`` when the heading comes from the
            decoded 2D boxes (:class:`~monojsg.models.heading_roi.RoiHeadingHead`) instead of
            ``outputs["heading"]`` at the peaks.
    Returns:
        dict of tensors (all ``[B, k, ...]``): ``score`` (heatmap × optional depth confidence),
        ``heat_score``, ``cls`` (int64), ``indices``, ``center_3d`` (input px, ``[.., 2]``),
        ``depth`` (camera z of the gravity centre, m), ``log_sigma_z``, ``dims`` (h, w, l),
        ``alpha``, ``rotation_y``, ``location`` (bottom centre, ``[.., 3]``), ``box2d`` (input px,
        ``[.., 4]``).
    """
    # geometry in float32 even inside an autocast region (einsum / matmul would otherwise run in bf16)
    with torch.autocast(outputs["heatmap"].device.type, enabled=False):
        return _decode_proposals(outputs, batch, cfg, cfg.decode.max_detections if k is None else k, heading_fn)


def _decode_proposals(outputs: dict[str, Tensor], batch: dict, cfg: ModelConfig, k: int,
                      heading_fn: Callable[[Tensor], Tensor] | None) -> dict[str, Tensor]:
    heat = torch.sigmoid(outputs["heatmap"].float())
    b, c, h, w = heat.shape
    down = batch["image"].shape[-1] / w
    heat_score, cls, idx = heatmap_peaks(heat, k, cfg.decode.pool_size)
    xs = (idx % w).float()
    ys = (idx // w).float()

    def at(name: str) -> Tensor:
        return gather_at(outputs[name].float(), idx)

    off3 = at("offset_3d")
    center_3d = torch.stack([xs + off3[..., 0], ys + off3[..., 1]], -1) * down
    depth = at("depth")[..., 0]
    log_sigma = at("log_sigma_z")[..., 0]
    mean_dims = torch.as_tensor(cfg.mean_dims_table(), dtype=depth.dtype, device=depth.device)
    dims = mean_dims[cls] * torch.exp(at("dims"))
    off2 = at("offset_2d")
    size = at("size_2d").clamp(min=0) * down
    c2 = torch.stack([xs + off2[..., 0], ys + off2[..., 1]], -1) * down
    box2d = torch.cat([c2 - size / 2, c2 + size / 2], -1)
    heading = at("heading") if heading_fn is None else heading_fn(box2d).float()
    nb = heading.shape[-1] // 2
    hbin = heading[..., :nb].argmax(-1)
    hres = heading[..., nb:].gather(-1, hbin.unsqueeze(-1))[..., 0]
    alpha = decode_heading(hbin.float(), hres, nb)
    P2 = batch["P2"].float().to(depth.device)[:, None].expand(b, k, 3, 4)
    centre = unproject(center_3d, depth, P2)
    ry = alpha_to_ry(alpha, centre[..., 0], centre[..., 2])
    location = bottom_centre(centre, dims)
    score = heat_score * torch.exp(-torch.exp(log_sigma)) if cfg.decode.depth_confidence else heat_score
    return {
        "score": score,
        "heat_score": heat_score,
        "cls": cls,
        "indices": idx,
        "center_3d": center_3d,
        "depth": depth,
        "log_sigma_z": log_sigma,
        "dims": dims,
        "alpha": alpha,
        "rotation_y": ry,
        "location": location,
        "box2d": box2d,
    }


def proposals_to_kitti(proposals: dict[str, Tensor], batch: dict, classes, score_threshold: float = 0.0) -> list[KittiObjects]:
    """Proposals (input frame) → per-image :class:`KittiObjects` in the original image.

    Uses ``batch["img_affine"]`` ``[B, 3, 3]`` (original → input, flip included), ``batch["flipped"]``
    ``[B]`` and ``batch["orig_size"]`` ``[B, 2]`` (H, W). Truncated / occluded are −1 (result files).
    Proposals whose heatmap score (``heat_score``; ``score`` when absent) is ``<= score_threshold``
    are dropped — the threshold is on the detection confidence, not on the depth-confidence-weighted
    ranking score, which is tiny for every box while σ_z is still large early in training — and the
    rest are sorted by ``score``.
    """
    out: list[KittiObjects] = []
    score = proposals["score"].detach().cpu().double().numpy()
    gate = proposals.get("heat_score", proposals["score"]).detach().cpu().double().numpy()
    cls = proposals["cls"].detach().cpu().numpy()
    loc_all = proposals["location"].detach().cpu().double().numpy()
    ry_all = proposals["rotation_y"].detach().cpu().double().numpy()
    dims_all = proposals["dims"].detach().cpu().double().numpy()
    box_all = proposals["box2d"].detach().cpu().double().numpy()
    affine = _as_numpy(batch["img_affine"]).astype(np.float64)
    flipped = _as_numpy(batch["flipped"]).astype(bool)
    orig = _as_numpy(batch["orig_size"]).astype(np.int64)
    names = np.asarray(list(classes), dtype=object)
    for i in range(score.shape[0]):
        keep = np.nonzero(gate[i] > score_threshold)[0]
        keep = keep[np.argsort(-score[i][keep], kind="stable")]
        n = len(keep)
        if n == 0:
            out.append(KittiObjects.empty())
            continue
        inv = np.linalg.inv(affine[i])
        b = box_all[i][keep]
        p1 = apply_image_affine_to_uv(b[:, 0:2], inv)
        p2 = apply_image_affine_to_uv(b[:, 2:4], inv)
        hgt, wid = int(orig[i, 0]), int(orig[i, 1])
        x1 = np.clip(np.minimum(p1[:, 0], p2[:, 0]), 0, wid - 1)
        x2 = np.clip(np.maximum(p1[:, 0], p2[:, 0]), 0, wid - 1)
        y1 = np.clip(np.minimum(p1[:, 1], p2[:, 1]), 0, hgt - 1)
        y2 = np.clip(np.maximum(p1[:, 1], p2[:, 1]), 0, hgt - 1)
        loc, ry = loc_all[i][keep], ry_all[i][keep]
        if flipped[i]:
            loc, ry, _ = flip_boxes3d(loc, ry)
        alpha = ry_to_alpha(ry, loc[:, 0], loc[:, 2])
        out.append(
            KittiObjects(
                cls=names[cls[i][keep]],
                truncated=np.full(n, -1.0),
                occluded=np.full(n, -1, dtype=np.int64),
                alpha=alpha,
                box2d=np.stack([x1, y1, x2, y2], -1),
                dims_hwl=dims_all[i][keep],
                location=loc,
                rotation_y=ry,
                score=score[i][keep],
            )
        )
    return out


def _as_numpy(x) -> np.ndarray:
    if torch.is_tensor(x):
        return x.detach().cpu().numpy()
    return np.asarray(x)
