"""Bilinear sampling of feature maps at per-proposal positions, and ROI align — all with ``grid_sample``.

Positions are **input-image pixels** with pixel centres at integer coordinates (the geometry
contract). A map at stride ``s`` has its cell ``(x, y)`` centred on input pixel
``(s·x + (s−1)/2, s·y + (s−1)/2)`` (batch contract), so with ``W_in = s·W_map`` the
``grid_sample(align_corners=False)`` coordinate of input pixel ``u`` is simply
``(2u + 1) / W_in − 1`` — the same for every stride.

Memory: every proposal's sampling positions are batched into **one** ``grid_sample`` call per image
(the grid is ``[1, N_b, P, 2]``), so the feature map is never copied per proposal (the official code
``index_select``\\ s one full stride-4 map per proposal, ≈ 7.7 MB each at KITTI size).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def pixels_to_grid(uv: Tensor, map_height: int, map_width: int, stride: int) -> Tensor:
    """Input pixels ``Tensor[..., 2]`` → ``grid_sample`` coordinates (``align_corners=False``) of a stride-``stride`` map."""
    gx = (2.0 * uv[..., 0] + 1.0) / float(stride * map_width) - 1.0
    gy = (2.0 * uv[..., 1] + 1.0) / float(stride * map_height) - 1.0
    return torch.stack([gx, gy], dim=-1)


def sample_points(
    features: Tensor,
    points: Tensor,
    batch_idx: Tensor,
    stride: int,
    padding_mode: str = "zeros",
    per_image: int | None = None,
) -> Tensor:
    """Bilinearly sample a batched map at per-proposal positions (differentiable in features and points).

    Args:
        features: ``Tensor[B, C, Hf, Wf]`` at stride ``stride`` of the input image.
        points: ``Tensor[N, *S, 2]`` input-image pixel positions, one set per proposal.
        batch_idx: ``Tensor[N]`` (int64) image of each proposal.
        stride: the map's stride w.r.t. the input image (1 for the image itself).
        padding_mode: ``grid_sample`` padding outside the map (``zeros`` by default).
        per_image: when the proposals are laid out image-major with exactly ``per_image`` per image
            (``batch_idx == arange(B).repeat_interleave(per_image)``, e.g. the top-K of every image), one
            ``grid_sample`` over the whole batch replaces the per-image loop: the same values, no
            data-dependent control flow (a static graph for the ONNX export). ``batch_idx`` is then unused.
    Returns:
        ``Tensor[N, C, *S]`` (float32 for half-precision features: the positions stay float32).
    """
    if points.shape[-1] != 2:
        raise ValueError(f"points must end in 2 (u, v), got {tuple(points.shape)}")
    n = points.shape[0]
    spatial = points.shape[1:-1]
    if features.dtype in (torch.float16, torch.bfloat16):
        # sample positions in half precision would be off by pixels (bf16 has 8 bits of mantissa)
        features = features.float()
    B, C, Hf, Wf = features.shape
    flat = points.reshape(n, -1, 2).to(features.dtype)
    out = features.new_zeros((n, C, flat.shape[1]))
    if n == 0:
        return out.reshape(n, C, *spatial)
    grid = pixels_to_grid(flat, Hf, Wf, stride)
    if per_image is not None:
        if n != B * per_image:
            raise ValueError(f"per_image={per_image}: expected {B * per_image} proposals for {B} images, got {n}")
        grid = grid.reshape(B, per_image, flat.shape[1], 2)
        sampled = F.grid_sample(features, grid, mode="bilinear", padding_mode=padding_mode, align_corners=False)
        return sampled.permute(0, 2, 1, 3).reshape(n, C, *spatial)  # [B, C, K, P] -> [B·K, C, *S]
    pieces, order = [], []
    for b in torch.unique(batch_idx).tolist():
        sel = (batch_idx == b).nonzero(as_tuple=True)[0]
        sampled = F.grid_sample(
            features[b : b + 1], grid[sel][None], mode="bilinear", padding_mode=padding_mode, align_corners=False
        )  # [1, C, n_b, P]
        pieces.append(sampled[0].permute(1, 0, 2))
        order.append(sel)
    out = out.index_copy(0, torch.cat(order), torch.cat(pieces))
    return out.reshape(n, C, *spatial)


def roi_grid(boxes: Tensor, output_size: tuple[int, int], sampling_ratio: int = 1) -> Tensor:
    """Sample positions of ROI align: ``Tensor[N, H, W, s, s, 2]`` input pixels (``s = sampling_ratio``).

    Box ``(x1, y1, x2, y2)`` is split into ``H × W`` bins; each bin gets ``s × s`` regularly spaced
    samples (at the bin centre for ``s = 1``), like RoIAlign with ``aligned=True``.
    """
    h, w = output_size
    s = max(int(sampling_ratio), 1)
    x1, y1, x2, y2 = boxes.unbind(-1)
    bw = (x2 - x1).clamp(min=1e-3) / w
    bh = (y2 - y1).clamp(min=1e-3) / h
    sub = (torch.arange(s, device=boxes.device, dtype=boxes.dtype) + 0.5) / s  # [s]
    jx = torch.arange(w, device=boxes.device, dtype=boxes.dtype)[:, None] + sub[None]  # [W, s]
    jy = torch.arange(h, device=boxes.device, dtype=boxes.dtype)[:, None] + sub[None]  # [H, s]
    xs = x1[:, None, None] + bw[:, None, None] * jx[None]  # [N, W, s]
    ys = y1[:, None, None] + bh[:, None, None] * jy[None]  # [N, H, s]
    n = boxes.shape[0]
    gx = xs[:, None, :, None, :].expand(n, h, w, s, s)
    gy = ys[:, :, None, :, None].expand(n, h, w, s, s)
    return torch.stack([gx, gy], dim=-1)


def roi_bin_centres(boxes: Tensor, output_size: tuple[int, int]) -> Tensor:
    """Bin centres ``Tensor[N, H, W, 2]`` (input pixels) of the ROI grid — the pixel positions ``p``."""
    return roi_grid(boxes, output_size, 1)[:, :, :, 0, 0]


def roi_align(
    features: Tensor,
    boxes: Tensor,
    batch_idx: Tensor,
    output_size: tuple[int, int],
    stride: int,
    sampling_ratio: int = 1,
    per_image: int | None = None,
) -> Tensor:
    """ROI align (bilinear, average of ``s × s`` samples per bin) written with ``grid_sample``.

    Args:
        features: ``Tensor[B, C, Hf, Wf]`` at stride ``stride``.
        boxes: ``Tensor[N, 4]`` (x1, y1, x2, y2) in input-image pixels.
        batch_idx: ``Tensor[N]`` image index of each box.
        output_size: ``(H, W)`` bins.
        sampling_ratio: samples per bin and axis.
        per_image: image-major layout with this many boxes per image (see :func:`sample_points`).
    Returns:
        ``Tensor[N, C, H, W]``.
    """
    grid = roi_grid(boxes, output_size, sampling_ratio)  # [N, H, W, s, s, 2]
    sampled = sample_points(features, grid, batch_idx, stride, per_image=per_image)  # [N, C, H, W, s, s]
    return sampled.mean(dim=(-1, -2))
