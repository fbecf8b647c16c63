"""Stage-1 losses of the proposal detector (paper Sec. 3 and 4.3; CenterNet / MonoDLE forms).

All per-object terms are evaluated at the GT centre cells (``batch["indices"]``) of the valid
objects (``batch["mask"]``) and averaged over them. Masked means are written as
``(x · m).sum() / max(m.sum(), 1)`` so every head stays in the autograd graph even for a batch
without objects (DDP needs every parameter to receive a gradient).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from monojsg.geometry import noc_to_camera, project

#: √2 of the Laplacian negative log-likelihood with scale b = σ/√2 (MonoDLE / paper Eq. 3).
SQRT2 = math.sqrt(2.0)


def gather_at(feature: Tensor, indices: Tensor) -> Tensor:
    """Values of a map at flat cell indices.

    Args:
        feature: ``Tensor[B, C, H, W]``. indices: ``Tensor[B, K]`` (``y·W + x``).
    Returns:
        ``Tensor[B, K, C]``.
    """
    b, c, h, w = feature.shape
    flat = feature.reshape(b, c, h * w)
    idx = indices.clamp(0, h * w - 1).unsqueeze(1).expand(b, c, indices.shape[1])
    return flat.gather(2, idx).permute(0, 2, 1)


def object_cells(obj_map: Tensor, mask: Tensor, size: tuple[int, int] | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The cells of a per-cell object-slot map that belong to a valid object.

    Args:
        obj_map: ``Tensor[B, h, w]`` object slot per cell, −1 for none (the batch's ``fg_obj`` /
            ``noc_obj``). mask: ``Tensor[B, K]`` valid slots.
        size: ``(H, W)`` of the map the cells index; when it differs from ``(h, w)`` the slot map is
            sampled at the nearest cell centre.
    Returns:
        ``(b, y, x, slot)``, each ``Tensor[M]`` (int64), ``y, x`` in the ``size`` grid.
    """
    b, h, w = obj_map.shape
    if size is not None and tuple(size) != (h, w):
        hs, ws = size
        ys = ((torch.arange(hs, device=obj_map.device) + 0.5) * h / hs).long().clamp(max=h - 1)
        xs = ((torch.arange(ws, device=obj_map.device) + 0.5) * w / ws).long().clamp(max=w - 1)
        obj_map = obj_map[:, ys][:, :, xs]
    bi, yi, xi = torch.nonzero(valid_object_map(obj_map, mask), as_tuple=True)
    return bi, yi, xi, obj_map[bi, yi, xi].long().clamp(max=mask.shape[1] - 1)


def valid_object_map(obj_map: Tensor, mask: Tensor) -> Tensor:
    """``Tensor[B, h, w]`` bool: the cell's object slot (``obj_map``, −1 none) is a valid slot of ``mask [B, K]``."""
    b, k = mask.shape
    safe = obj_map.long().clamp(0, k - 1)
    return (obj_map >= 0) & mask.bool().gather(1, safe.reshape(b, -1)).reshape(obj_map.shape)


def multibin_loss(logits: Tensor, bins: Tensor, residuals: Tensor) -> tuple[Tensor, Tensor]:
    """MonoDLE multi-bin heading loss over ``N`` samples: ``(cross-entropy, L1 on the GT bin's residual)``.

    Args:
        logits: ``Tensor[N, 2·nb]`` (bin logits, then in-bin residuals). bins: ``Tensor[N]`` GT bin
            (clamped to ``[0, nb)``). residuals: ``Tensor[N]`` GT in-bin residual.
    """
    nb = logits.shape[1] // 2
    tbin = bins.long().clamp(0, nb - 1)
    ce = F.cross_entropy(logits[:, :nb], tbin)
    res = logits[:, nb:].gather(1, tbin.unsqueeze(1))[:, 0]
    return ce, (res - residuals.float()).abs().mean()


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` over the entries where ``mask`` (broadcastable, bool / 0-1) is set; 0 if none."""
    m = mask.to(values.dtype)
    m = m.expand_as(values) if m.shape != values.shape else m
    return (values * m).sum() / m.sum().clamp(min=1.0)


def focal_loss(logits: Tensor, target: Tensor, alpha: float = 2.0, beta: float = 4.0) -> Tensor:
    """CenterNet's penalty-reduced pixel-wise focal loss (Zhou et al. 2019, Eq. 1).

    Args:
        logits: ``Tensor[B, C, H, W]`` raw heatmap outputs. target: ``Tensor[B, C, H, W]`` Gaussian
            heatmap with exact 1 at the centres.
    Returns:
        scalar, normalised by the number of centres (at least 1).
    """
    pred = torch.sigmoid(logits.float()).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    neg = 1.0 - pos
    pos_loss = torch.log(pred) * (1 - pred).pow(alpha) * pos
    neg_loss = torch.log(1 - pred) * pred.pow(alpha) * (1 - target).pow(beta) * neg
    num_pos = pos.sum().clamp(min=1.0)
    return -(pos_loss.sum() + neg_loss.sum()) / num_pos


def laplacian_depth_loss(depth: Tensor, log_sigma: Tensor, target: Tensor) -> Tensor:
    """Per-element Laplacian aleatoric depth loss ``√2/σ·|ẑ − z*| + log σ`` (paper Eq. 3)."""
    return SQRT2 * torch.exp(-log_sigma) * (depth - target).abs() + log_sigma


def cell_centres(height: int, width: int, stride: float, device=None, dtype=torch.float32) -> Tensor:
    """Input-pixel centres ``Tensor[H, W, 2]`` (u, v) of the cells of a stride-``s`` map.

    Cell ``(x, y)`` covers input pixels ``s·x … s·x + s − 1``; its centre is ``s·x + (s − 1)/2``
    (the batch contract; pixel centres at integer coordinates).
    """
    ys = torch.arange(height, device=device, dtype=dtype) * stride + (stride - 1) / 2
    xs = torch.arange(width, device=device, dtype=dtype) * stride + (stride - 1) / 2
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy], -1)


def noc_losses(
    noc: Tensor,
    noc_log_scale: Tensor | None,
    batch: dict,
    log_sigma_range: tuple[float, float] = (-10.0, 10.0),
) -> tuple[Tensor, Tensor]:
    """NOC supervision: L1 on lidar cells and the reprojection loss on visible cells without lidar.

    Lidar cells (``noc_mask`` = 1, ``noc_obj`` ≥ 0): ``mean_c |n̂_c − n*_c|``.
    Reprojection cells (``fg_obj`` ≥ 0, ``noc_mask`` = 0): the predicted NOC is taken to the camera
    frame with the **GT** box of the cell's object (:func:`monojsg.geometry.noc_to_camera`),
    projected with the input ``P2`` (:func:`monojsg.geometry.project`) and compared with the cell's
    own centre pixel; the error is measured in cells (input px / stride), ``e = mean(|Δu|, |Δv|)/s``.
    With ``noc_log_scale`` (log-scale t) the per-cell loss is ``e·exp(−t) + t`` (the official
    uncertainty-weighted form), otherwise ``e``.

    Args:
        noc: ``Tensor[B, 3, h, w]`` predicted NOC; resampled bilinearly to the target map's size when
            the loader's ``noc_stride`` differs from the head's. noc_log_scale: ``Tensor[B, 1, h, w]`` or None.
        batch: the batch contract (``noc_map``, ``noc_mask``, ``noc_obj``, ``fg_obj``, ``mask``,
            ``boxes3d``, ``P2``, ``image``).
    Returns:
        ``(loss_lidar, loss_reproj)`` scalars.
    """
    target = batch["noc_map"].to(noc.dtype)
    hn, wn = target.shape[-2:]
    if noc.shape[-2:] != (hn, wn):
        noc = F.interpolate(noc, size=(hn, wn), mode="bilinear", align_corners=False)
        if noc_log_scale is not None:
            noc_log_scale = F.interpolate(noc_log_scale, size=(hn, wn), mode="bilinear", align_corners=False)
    valid_obj = batch["mask"].bool()  # [B, K]
    lidar = (batch["noc_mask"][:, 0] > 0) & valid_object_map(batch["noc_obj"], valid_obj)  # [B, h, w]
    l1 = (noc - target).abs().mean(1)  # [B, h, w]
    loss_lidar = masked_mean(l1, lidar)

    fg = batch["fg_obj"]
    reproj = (batch["noc_mask"][:, 0] <= 0) & valid_object_map(fg, valid_obj)
    bi, yi, xi = torch.nonzero(reproj, as_tuple=True)
    if bi.numel() == 0:
        zero = noc.sum() * 0.0 + (noc_log_scale.sum() * 0.0 if noc_log_scale is not None else 0.0)
        return loss_lidar, zero
    oi = fg[bi, yi, xi]
    box = batch["boxes3d"].to(noc.dtype)[bi, oi]  # [M, 7]
    n_hat = noc[bi, :, yi, xi]  # [M, 3]
    p_cam = noc_to_camera(n_hat, box[:, 0:3], box[:, 3:6], box[:, 6])
    uv, _ = project(p_cam, batch["P2"].to(noc.dtype)[bi])
    stride = batch["image"].shape[-1] / wn
    centres = cell_centres(hn, wn, stride, device=noc.device, dtype=noc.dtype)[yi, xi]
    err = ((uv - centres).abs().mean(-1) / stride).clamp(max=1e3)  # cells; clamp guards points behind the camera
    if noc_log_scale is not None:
        t = noc_log_scale[bi, 0, yi, xi].clamp(*log_sigma_range)
        per = err * torch.exp(-t) + t
    else:
        per = err
    return loss_lidar, per.mean()


def lidar_noc_on_grid(batch: dict, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """The batch's lidar NOC targets on a ``size = (h, w)`` grid: ``(noc [B, 3, h, w], cells [B, 1, h, w] bool)``.

    Only cells of valid objects (``noc_obj`` in ``mask``) count. A different grid is reached by a
    mask-normalised bilinear resampling (the value is the weighted mean of the lidar cells only).

    Raises:
        KeyError naming the missing keys when the batch carries no lidar NOC targets.
    """
    missing = [k for k in ("noc_map", "noc_mask", "noc_obj", "mask") if k not in batch]
    if missing:
        raise KeyError(f"lidar NOC targets and labels are needed (model.refine.noc_source=lidar, the NOC L1): {missing} missing")
    target = batch["noc_map"].float()
    cells = ((batch["noc_mask"][:, :1] > 0) & valid_object_map(batch["noc_obj"], batch["mask"])[:, None]).float()
    if tuple(target.shape[-2:]) != tuple(size):
        num = F.interpolate(target * cells, size=size, mode="bilinear", align_corners=False)
        den = F.interpolate(cells, size=size, mode="bilinear", align_corners=False)
        ok = den > 0.25  # at least a quarter of the bilinear weight on lidar cells
        return torch.where(ok, num / den.clamp(min=1e-6), torch.zeros_like(num)), ok
    return target, cells > 0


def noc_l1(noc: Tensor, batch: dict) -> tuple[Tensor, Tensor]:
    """``(sum, count)`` of the per-cell mean |noc − lidar target| over the lidar cells of valid objects,
    on the grid of ``noc`` (zeros when the batch has no lidar targets)."""
    try:
        target, cells = lidar_noc_on_grid(batch, tuple(noc.shape[-2:]))
    except KeyError:
        z = noc.new_zeros(())
        return z, z
    cells = cells[:, 0].to(noc.device)
    err = (noc.float() - target.to(noc.device)).abs().mean(1)
    return (err * cells).sum(), cells.sum().to(err.dtype)
