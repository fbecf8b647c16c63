"""Controlled proposal geometry for the refinement's cost volume (a **diagnostic**, issue 19).

The cost volume places the proposal's NOC with its dims, yaw and projected centre. Lidar NOC alone
therefore does not make the geometric cue good: a dims error ε becomes a depth error of about ε,
because a box ε larger placed ε further away projects the same (the scale ambiguity), and the
detector's dims are 7–20 % off on the synthetic default (``docs/refinement.md``).
``model.refine.box_source`` separates the NOC's share from the box's:

- ``predicted`` (default, the method): the detector's dims, rotation_y and projected centre;
- ``gt``: for every proposal whose best 2D IoU with a GT of its image is ≥ ``refine.iou_threshold``
  (the refinement's own positives), the matched GT's dims, rotation_y and projected gravity centre;
  the others keep the detector's. The depth prior ẑ, σ_z and the 2D box (the ROI) stay the
  proposal's, so the refinement still has to find the depth. **This uses labels at test time**: a
  measuring device, never a result to report.

:class:`GtBoxInput` is the test-time input (:mod:`monojsg.models.refine_inputs`) that does this.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

from monojsg.models.cost_volume import Proposals
from monojsg.models.refine_inputs import RefineInputs

#: ``model.refine.box_source`` values.
BOX_SOURCES = ("predicted", "gt")


def with_gt_box(props: Proposals, batch: dict, gt_index: Tensor, valid: Tensor) -> Proposals:
    """``props`` with the matched GT's dims, rotation_y and projected centre where ``valid``.

    Args:
        props: the proposals (N). batch: the batch contract (``dims [B, M, 3]``, ``boxes3d [B, M, 7]``,
            ``center_3d [B, M, 2]``). gt_index: ``Tensor[N]`` the matched GT slot in its image (any
            value where not ``valid``). valid: ``Tensor[N]`` bool.
    Raises:
        KeyError naming the missing keys when the batch carries no labels.
    """
    missing = [k for k in ("dims", "boxes3d", "center_3d") if k not in batch]
    if missing:
        raise KeyError(f"model.refine.box_source=gt needs shards with labels ({missing} missing)")
    if len(props) == 0:
        return props
    b, g = props.batch_idx, gt_index.clamp(min=0)
    v = valid[:, None]
    dims = torch.where(v, batch["dims"][b, g].to(props.dims), props.dims)
    ry = torch.where(valid, batch["boxes3d"][b, g, 6].to(props.ry), props.ry)
    uv = torch.where(v, batch["center_3d"][b, g].to(props.centre_uv), props.centre_uv)
    return replace(props, dims=dims, ry=ry, centre_uv=uv)


@dataclass(frozen=True)
class GtBoxInput:
    """The test-time input that places the matched proposals' NOC with their GT box (:func:`with_gt_box`)."""

    name: str = "box=gt"

    def __call__(self, inputs: RefineInputs, batch: dict) -> RefineInputs:
        if inputs.gt_index is None or inputs.matched is None:
            raise KeyError("model.refine.box_source=gt needs shards with labels (mask, boxes2d missing)")
        return replace(inputs, proposals=with_gt_box(inputs.proposals, batch, inputs.gt_index, inputs.matched))
