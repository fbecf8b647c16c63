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

:class:`NocInput` is the test-time input (:mod:`monojsg.models.refine_inputs`) that does this; with
``lidar`` the lidar cells also become the cost volume's NOC confidence. The model measures the map
it was given against the lidar targets (:func:`monojsg.models.losses.noc_l1`, mean |Δ| per component
over the lidar cells): the x axis of ``monojsg diagnose refine-curve``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

from monojsg.models.losses import lidar_noc_on_grid
from monojsg.models.refine_inputs import RefineInputs

#: ``model.refine.noc_source`` values.
NOC_SOURCES = ("predicted", "lidar")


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
        lidar, cells = _lidar(batch, tuple(pred.shape[-2:]))
        noc = torch.where(cells.to(noc.device), lidar.to(noc.device), noc)
    if noise > 0:
        noc = noc + noise * torch.randn(noc.shape, generator=generator, device=noc.device)
    if dropout > 0:
        b, _, h, w = noc.shape
        drop = torch.rand((b, 1, h, w), generator=generator, device=noc.device) < dropout
        rand = torch.rand(noc.shape, generator=generator, device=noc.device) * 2 - 1
        noc = torch.where(drop, rand, noc)
    return noc


def _lidar(batch: dict, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    try:
        return lidar_noc_on_grid(batch, size)
    except KeyError as exc:
        raise KeyError(f"model.refine.noc_source=lidar needs shards with lidar NOC targets and labels ({exc.args[0]})") from None


@dataclass(frozen=True)
class NocInput:
    """The test-time input that replaces the cost volume's NOC map (:func:`refinement_noc`).

    The map it returns is detached (the refinement loss does not reach the NOC head through it);
    with ``source="lidar"`` the lidar cells become the NOC confidence (``noc_weight``).
    """

    source: str = "predicted"
    noise: float = 0.0
    dropout: float = 0.0

    def __post_init__(self) -> None:
        if self.source not in NOC_SOURCES:
            raise ValueError(f"model.refine.noc_source must be one of {NOC_SOURCES}, got {self.source!r}")
        if self.noise < 0 or not 0 <= self.dropout <= 1:
            raise ValueError(f"model.refine.noc_noise must be >= 0 and noc_dropout in [0, 1] (got {self.noise}, {self.dropout})")

    @property
    def name(self) -> str:
        return f"noc={self.source},noise={self.noise:g},dropout={self.dropout:g}"

    def __call__(self, inputs: RefineInputs, batch: dict) -> RefineInputs:
        noc = refinement_noc(inputs.noc.detach(), batch, self.source, self.noise, self.dropout)
        weight = inputs.noc_weight
        if self.source == "lidar":  # the lidar cells are the cost volume's NOC confidence
            weight = _lidar(batch, tuple(noc.shape[-2:]))[1].to(noc.device, noc.dtype)
        return replace(inputs, noc=noc, noc_weight=weight)
