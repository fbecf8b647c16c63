"""The GT-box diagnostic (model.refine.box_source=gt): the matched GT's dims, yaw and centre place the NOC."""

from __future__ import annotations

import pytest
import torch
from test_refine_model import tiny_cfg

from monojsg.diagnostics.box_source import with_gt_box
from monojsg.diagnostics.test_time import from_config
from monojsg.geometry.iou import box_iou_2d_torch
from monojsg.models import build_model
from monojsg.models.cost_volume import Proposals
from monojsg.testing.fake_batch import make_fake_batch

torch.set_num_threads(1)


def _capture(model):
    """Run the model and return (outputs, the Proposals the refiner received)."""
    seen = {}
    inner = model.refiner.forward

    def spy(features, noc, P2, props, **kw):
        seen["props"] = props
        return inner(features, noc, P2, props, **kw)

    model.refiner.forward = spy
    try:
        with torch.no_grad():
            out = model(model._batch)
    finally:
        model.refiner.forward = inner
    return out, seen["props"]


def test_gt_box_replaces_dims_yaw_and_centre_of_the_matched_proposals_only():
    batch = make_fake_batch(2, 64, 128, seed=4, lidar_fraction=1.0)
    torch.manual_seed(0)
    cfg = tiny_cfg(top_k=5)
    model = build_model(cfg).train()  # training: detections + jittered GT proposals
    model._batch = batch
    torch.manual_seed(3)
    out_pred, p_pred = _capture(model)
    cfg.refine.box_source = "gt"
    model.test_time_inputs = from_config(cfg.refine)  # the diagnostics' input, plugged in as the CLI does
    torch.manual_seed(3)
    out_gt, p_gt = _capture(model)
    # the same proposals (2D boxes, depth prior, σ) and the same targets: only the placing geometry moved
    assert torch.equal(p_pred.box2d, p_gt.box2d) and torch.equal(p_pred.depth, p_gt.depth)
    assert torch.equal(out_pred["refine_target"], out_gt["refine_target"])
    valid = out_gt["refine_valid"]
    assert valid.any() and (~valid).any()
    mask = batch["mask"].bool()
    for i in range(len(p_gt)):
        b = int(p_gt.batch_idx[i])
        gt = mask[b].nonzero(as_tuple=True)[0]
        iou = box_iou_2d_torch(p_gt.box2d[i : i + 1], batch["boxes2d"][b, gt].float())[0]
        g = int(gt[iou.argmax()])
        if valid[i]:
            assert torch.allclose(p_gt.dims[i], batch["dims"][b, g].float())
            assert float(p_gt.ry[i]) == pytest.approx(float(batch["boxes3d"][b, g, 6]))
            assert torch.allclose(p_gt.centre_uv[i], batch["center_3d"][b, g].float())
            assert float(iou.max()) >= cfg.refine.iou_threshold
        else:
            assert torch.equal(p_gt.dims[i], p_pred.dims[i]) and torch.equal(p_gt.ry[i], p_pred.ry[i])
    # the jittered GT proposals lose their dims / yaw / centre jitter where matched
    jit = ~out_gt["refine_is_detection"] & valid
    assert jit.any() and not torch.allclose(p_pred.dims[jit], p_gt.dims[jit])


def test_gt_box_needs_labels_and_a_known_value():
    batch = make_fake_batch(1, 64, 128, seed=1)
    cfg = tiny_cfg(top_k=3)
    cfg.refine.box_source = "gt"
    model = build_model(cfg, from_config(cfg.refine)).eval()
    unlabelled = {k: v for k, v in batch.items() if k not in ("mask", "boxes2d")}
    with pytest.raises(KeyError, match="box_source=gt needs shards with labels"):
        with torch.no_grad():
            model(unlabelled)
    n = 2
    props = Proposals(batch_idx=torch.zeros(n, dtype=torch.long), box2d=torch.zeros(n, 4), centre_uv=torch.zeros(n, 2),
                      depth=torch.ones(n), sigma=torch.ones(n), dims=torch.ones(n, 3), ry=torch.zeros(n),
                      cls=torch.zeros(n, dtype=torch.long), score=torch.ones(n))  # fmt: skip
    with pytest.raises(KeyError, match="labels"):
        with_gt_box(props, {"dims": batch["dims"]}, torch.zeros(n, dtype=torch.long), torch.ones(n, dtype=torch.bool))
    cfg.refine.box_source = "oracle"
    with pytest.raises(ValueError, match="box_source must be one of"):
        from_config(cfg.refine)
    with pytest.raises(ValueError, match="box_source"):
        build_model(cfg)
