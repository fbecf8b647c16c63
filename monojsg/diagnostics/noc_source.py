"""Controlled NOC quality for the refinement's cost volume (a **diagnostic**: issue 19).

The refinement reads depth from how the proposal's NOC explain its pixels. How good must the NOC be
for that to pay? ``model.refine.noc_source`` / ``noc_noise`` / ``noc_dropout`` replace the NOC map
the cost volume sees (the detector's own NOC head and its losses are untouched):

- ``predicted`` (default, the method): the NOC head's map;
- ``lidar``: at the cells with a lidar NOC target of a valid object (``noc_mask``, ``noc_obj``) the
  shard's NOC — resampled to the head's grid with a mask-normalised bilinear filter when the
  loader's ``noc_stride`` differs, as the NOC loss resamples — and the head's map elsewhere.
  **This uses lidar at test time**: a measuring device, never a result to report as monocular;
- ``noc_noise`` σ: Gaussian noise on each NOC component of every cell;
- ``noc_dropout`` p: the share of cells whose NOC is replaced by a uniform value in [−1, 1]³.

:func:`noc_l1` measures a map against the lidar targets (mean |Δ| per component over the lidar
cells): the x axis of ``monojsg diagnose refine-curve``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from monojsg.models.losses import valid_object_map

#: ``model.refine.noc_source`` values.
NOC_SOURCES = ("predicted", "lidar")


def lidar_noc_on_grid(batch: dict, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """The batch's lidar NOC targets on a ``size = (h, w)`` grid: ``(noc [B, 3, h, w], cells [B, 1, h, w] bool)``.

    Only cells of valid objects (``noc_obj`` in ``mask``) count. A different grid is reached by a
    mask-normalised bilinear resampling (the value is the weighted mean of the lidar cells only).

    Raises:
        KeyError naming the missing keys when the batch carries no lidar NOC targets.
    """
    missing = [k for k in ("noc_map", "noc_mask", "noc_obj", "mask") if k not in batch]
    if missing:
        raise KeyError(f"model.refine.noc_source=lidar needs shards with lidar NOC targets and labels ({missing} missing)")
    target = batch["noc_map"].float()
    cells = ((batch["noc_mask"][:, :1] > 0) & valid_object_map(batch["noc_obj"], batch["mask"])[:, None]).float()
    if tuple(target.shape[-2:]) != tuple(size):
        num = F.interpolate(target * cells, size=size, mode="bilinear", align_corners=False)
        den = F.interpolate(cells, size=size, mode="bilinear", align_corners=False)
        ok = den > 0.25  # at least a quarter of the bilinear weight on lidar cells
        return torch.where(ok, num / den.clamp(min=1e-6), torch.zeros_like(num)), ok
    return target, cells > 0


def refinement_noc(
    pred: Tensor,
    batch: dict,
    source: str = "predicted",
    noise: float = 0.0,
    dropout: float = 0.0,
    generator: torch.Generator | None = None,
) -> Tensor:
    """The NOC map the cost volume sees, ``Tensor[B, 3, h, w]`` on the grid of ``pred`` (see the module doc).

    Args:
        pred: ``Tensor[B, 3, h, w]`` the NOC head's map. batch: the batch contract (lidar targets for
            ``source="lidar"``). noise: σ of the Gaussian noise per component. dropout: share of cells
            replaced by uniform values in [−1, 1]³. generator: RNG of the noise (default: torch's).
    """
    if source not in NOC_SOURCES:
        raise ValueError(f"model.refine.noc_source must be one of {NOC_SOURCES}, got {source!r}")
    noc = pred.float()
    if source == "lidar":
        lidar, cells = lidar_noc_on_grid(batch, tuple(pred.shape[-2:]))
        noc = torch.where(cells.to(noc.device), lidar.to(noc.device), noc)
    if noise > 0:
        noc = noc + noise * torch.randn(noc.shape, generator=generator, device=noc.device)
    if dropout > 0:
        b, _, h, w = noc.shape
        drop = torch.rand((b, 1, h, w), generator=generator, device=noc.device) < dropout
        rand = torch.rand(noc.shape, generator=generator, device=noc.device) * 2 - 1
        noc = torch.where(drop, rand, noc)
    return noc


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
