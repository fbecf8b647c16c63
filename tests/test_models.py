"""Detector: DLA-34 structure and pretrained-key mapping, losses, exact decoding, freezing."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from monojsg.geometry import camera_to_noc, unproject
from monojsg.models import DETECTOR_PREFIXES, BackboneConfig, HeadConfig, ModelConfig, build_model
from monojsg.models.dla import DLA, DLASeg, load_pretrained_dla
from monojsg.models.losses import cell_centres, focal_loss, gather_at, laplacian_depth_loss, noc_losses
from monojsg.testing.fake_batch import fake_batch_ground_truth, make_fake_batch, ray_box_hits

torch.set_num_threads(1)

DLA34 = dict(levels=(1, 1, 1, 2, 2, 1), channels=(16, 32, 64, 128, 256, 512))


def small_cfg(**kw) -> ModelConfig:
    return ModelConfig(heads=HeadConfig(head_conv=16), **kw)


def test_dla34_published_key_names_and_shapes():
    sd = DLA(**DLA34).state_dict()
    # names and shapes of the ucbdrive/dla ImageNet checkpoint (dla34-ba72cf86.pth)
    expected = {
        "base_layer.0.weight": (16, 3, 7, 7),
        "base_layer.1.running_var": (16,),
        "level0.0.weight": (16, 16, 3, 3),
        "level1.0.weight": (32, 16, 3, 3),
        "level2.tree1.conv1.weight": (64, 32, 3, 3),
        "level2.tree2.conv2.weight": (64, 64, 3, 3),
        "level2.root.conv.weight": (64, 128, 1, 1),
        "level2.project.0.weight": (64, 32, 1, 1),
        "level3.tree1.tree1.conv1.weight": (128, 64, 3, 3),
        "level3.tree1.root.conv.weight": (128, 256, 1, 1),
        "level3.tree2.root.conv.weight": (128, 448, 1, 1),  # 3·128 + 64 (level root)
        "level4.tree2.root.conv.weight": (256, 896, 1, 1),
        "level5.root.conv.weight": (512, 1280, 1, 1),  # 2·512 + 256
        "level5.project.1.weight": (512,),
    }
    for k, shape in expected.items():
        assert tuple(sd[k].shape) == shape, k
    n = sum(v.numel() for k, v in sd.items() if not k.endswith(("running_mean", "running_var", "num_batches_tracked")))
    # DLA-34 has 15.74 M parameters with its 1000-class classifier (0.51 M), so ≈ 15.2–15.3 M without
    assert 15.1e6 < n < 15.4e6


def test_pretrained_mapping_loads_published_naming():
    torch.manual_seed(0)
    ref = DLA(**DLA34).state_dict()
    published = {f"module.{k}": torch.randn_like(v.float()).to(v.dtype) for k, v in ref.items()
                 if not k.endswith("num_batches_tracked")}  # fmt: skip
    published["module.fc.weight"] = torch.randn(1000, 512, 1, 1)
    published["module.fc.bias"] = torch.randn(1000)
    # the published checkpoints also hold the never-used projections of the two-level trees
    published["module.level3.project.0.weight"] = torch.randn(128, 64, 1, 1)
    published["module.level4.project.1.weight"] = torch.randn(256)
    model = build_model(small_cfg())
    report = model.load_backbone_pretrained({"state_dict": published}, "dla34-test.pth")
    assert not report["missing"] and not report["mismatched"]
    assert report["unexpected"] == []
    got = model.backbone.base.state_dict()
    for k in ("base_layer.0.weight", "level2.tree1.conv1.weight", "level5.root.conv.weight", "level3.tree2.tree2.bn2.running_mean"):
        assert torch.equal(got[k], published[f"module.{k}"])
    with pytest.raises(ValueError, match="dla34-bad.pth"):
        load_pretrained_dla(DLA(**DLA34), {"conv.weight": torch.zeros(3)}, "dla34-bad.pth")


def test_forward_shapes_and_multiple_of_32():
    model = build_model(small_cfg()).eval()
    batch = make_fake_batch(1, 64, 128, seed=1)
    out = model(batch)
    assert out["features"].shape == (1, 64, 16, 32)
    assert out["heatmap"].shape == (1, 3, 16, 32)
    assert out["noc"].shape == (1, 3, 16, 32) and out["noc_log_scale"].shape == (1, 1, 16, 32)
    assert out["heading"].shape == (1, 24, 16, 32)
    assert (out["depth"] > 0).all()
    with pytest.raises(ValueError, match="multiple of 32"):
        DLASeg(**DLA34)(torch.zeros(1, 3, 60, 128))


def test_focal_and_laplacian_losses_by_hand():
    target = torch.zeros(1, 1, 1, 2)
    target[0, 0, 0, 0] = 1.0
    target[0, 0, 0, 1] = 0.5
    p = torch.tensor([0.8, 0.3])
    logits = torch.log(p / (1 - p)).reshape(1, 1, 1, 2)
    pos = math.log(0.8) * 0.2**2
    neg = math.log(0.7) * 0.3**2 * 0.5**4
    assert focal_loss(logits, target).item() == pytest.approx(-(pos + neg), rel=1e-5)
    z, s, t = torch.tensor([10.0]), torch.tensor([0.5]), torch.tensor([12.0])
    assert laplacian_depth_loss(z, s, t).item() == pytest.approx(math.sqrt(2) * math.exp(-0.5) * 2 + 0.5, rel=1e-6)


def _exact_noc_map(batch):
    """The exact NOC of every foreground cell (ray–box intersection), ``[B, 3, h, w]``."""
    b, _, h, w = batch["noc_map"].shape
    out = torch.zeros(b, 3, h, w)
    cuv = cell_centres(h, w, 4).reshape(-1, 2).double().numpy()
    for i in range(b):
        m = batch["mask"][i].numpy()
        box = batch["boxes3d"][i].numpy()[m].astype(np.float64)
        obj, noc, _ = ray_box_hits(cuv, batch["P2"][i].double().numpy(), box[:, :3], box[:, 3:6], box[:, 6])
        assert np.array_equal(obj.reshape(h, w), batch["fg_obj"][i].numpy())
        out[i] = torch.from_numpy(noc.T.reshape(3, h, w)).float()
    return out


def test_noc_losses_zero_for_exact_noc_and_positive_otherwise():
    batch = make_fake_batch(2, 64, 128, seed=3, lidar_fraction=0.4, flip=(False, True))
    exact = _exact_noc_map(batch)
    assert batch["noc_mask"].sum() > 0 and ((batch["fg_obj"] >= 0) & (batch["noc_mask"][:, 0] == 0)).sum() > 0
    lidar, reproj = noc_losses(exact, None, batch)
    assert lidar.item() < 1e-5 and reproj.item() < 1e-3  # cells; exact NOC reprojects onto its own pixel
    lidar2, reproj2 = noc_losses(exact + 0.3, None, batch)
    assert lidar2.item() == pytest.approx(0.3, abs=1e-4) and reproj2.item() > 0.05
    noisy = (exact + 0.3).requires_grad_(True)
    _, r = noc_losses(noisy, torch.zeros(2, 1, 16, 32), batch)
    r.backward()
    assert noisy.grad.abs().sum() > 0  # the reprojection term trains the NOC head


def _oracle_outputs(batch, cfg: ModelConfig):
    """Head outputs that encode the batch's GT exactly at the GT centres."""
    b, c, h, w = batch["heatmap"].shape
    hm = batch["heatmap"].clamp(1e-6, 1 - 1e-6)
    out = {"heatmap": torch.log(hm / (1 - hm)), "offset_3d": torch.zeros(b, 2, h, w), "size_2d": torch.zeros(b, 2, h, w),
           "offset_2d": torch.zeros(b, 2, h, w), "depth": torch.ones(b, 1, h, w), "log_sigma_z": torch.full((b, 1, h, w), -5.0),
           "dims": torch.zeros(b, 3, h, w), "heading": torch.zeros(b, 24, h, w)}  # fmt: skip
    mean = torch.tensor(cfg.mean_dims_table())
    for i in range(b):
        for k in torch.nonzero(batch["mask"][i])[:, 0]:
            y, x = divmod(int(batch["indices"][i, k]), w)
            out["offset_3d"][i, :, y, x] = batch["offset_3d"][i, k]
            out["size_2d"][i, :, y, x] = batch["size_2d"][i, k]
            out["offset_2d"][i, :, y, x] = batch["offset_2d"][i, k]
            out["depth"][i, 0, y, x] = batch["depth"][i, k]
            out["dims"][i, :, y, x] = torch.log(batch["dims"][i, k] / mean[batch["cls_ids"][i, k]])
            hb = int(batch["heading_bin"][i, k])
            out["heading"][i, hb, y, x] = 10.0
            out["heading"][i, 12 + hb, y, x] = batch["heading_res"][i, k]
    return out


@pytest.mark.parametrize("flip", [(False, False), (True, False)])
def test_decoding_recovers_ground_truth_in_original_image(flip):
    cfg = small_cfg()
    batch = make_fake_batch(2, 64, 128, seed=5, objects_per_image=3, flip=flip)
    model = build_model(cfg)
    dets = model.predict(batch, _oracle_outputs(batch, cfg))
    for d, g in zip(dets, fake_batch_ground_truth(batch)):
        d = d[d.score > 0.5]
        assert len(d) == len(g) > 0
        for j in range(len(g)):
            i = int(np.argmin(np.linalg.norm(d.location - g.location[j], axis=1)))
            assert np.allclose(d.location[i], g.location[j], atol=2e-3)
            assert np.allclose(d.dims_hwl[i], g.dims_hwl[j], atol=1e-4)
            assert abs(math.remainder(d.rotation_y[i] - g.rotation_y[j], 2 * math.pi)) < 1e-4
            assert abs(math.remainder(d.alpha[i] - g.alpha[j], 2 * math.pi)) < 1e-4
            assert np.allclose(d.box2d[i], g.box2d[j], atol=1e-2)
            assert d.cls[i] == g.cls[j]


def test_loss_terms_named_and_gradients_reach_all_heads():
    cfg = small_cfg()
    model = build_model(cfg)
    batch = make_fake_batch(2, 64, 128, seed=7)
    total, terms = model.loss(model(batch), batch)
    names = {"heatmap", "offset_3d", "size_2d", "offset_2d", "depth", "dims", "heading_cls", "heading_res", "noc", "noc_reproj"}
    assert names <= set(terms)
    assert torch.isclose(total, sum(terms[n] for n in names))
    total.backward()
    for name in ("heatmap", "offset_3d", "size_2d", "offset_2d", "depth", "depth_logstd", "dims", "heading", "noc"):
        assert getattr(model.heads, name)[-1].weight.grad.abs().sum() > 0, name
    # weights are applied as named
    cfg2 = small_cfg()
    cfg2.loss.noc = 0.0
    model2 = build_model(cfg2)
    model2.load_state_dict(model.state_dict())
    _, terms2 = model2.loss(model2(batch), batch)
    assert terms2["noc"].item() == 0.0 and terms2["depth"].item() == pytest.approx(terms["depth"].item(), rel=1e-5)


def test_gather_and_unproject_agree_with_targets():
    batch = make_fake_batch(1, 64, 128, seed=11)
    k = batch["mask"][0]
    uv = batch["center_3d"][0, k].double()
    centre = unproject(uv, batch["depth"][0, k].double(), batch["P2"][0].double())
    box = batch["boxes3d"][0, k].double()
    noc = camera_to_noc(centre, box[:, :3], box[:, 3:6], box[:, 6])
    assert noc.abs().max() < 1e-4  # the projected gravity centre at its depth is the box centre
    hm = gather_at(batch["heatmap"], batch["indices"])[0, k]
    assert (hm.max(-1).values == 1).all()


def test_freeze_detector_by_prefix():
    cfg = small_cfg(freeze_detector=True)
    model = build_model(cfg)
    assert all(not p.requires_grad for n, p in model.named_parameters() if n.startswith(DETECTOR_PREFIXES))
    cfg = small_cfg(freeze_prefixes=("backbone.base.",))
    model = build_model(cfg)
    assert not model.backbone.base.base_layer[0].weight.requires_grad
    assert model.heads.heatmap[0].weight.requires_grad


def test_backbone_config_is_dla34_by_default():
    assert BackboneConfig().levels == DLA34["levels"] and BackboneConfig().channels == DLA34["channels"]


def test_object_cells_lists_valid_slots_and_resamples():
    from monojsg.models.losses import object_cells

    fg = torch.full((1, 4, 6), -1)
    fg[0, 1:3, 2:4] = 0
    fg[0, 0, 0] = 1  # slot 1 is not a valid object
    mask = torch.tensor([[True, False]])
    b, y, x, o = object_cells(fg, mask)
    assert sorted(zip(y.tolist(), x.tolist())) == [(1, 2), (1, 3), (2, 2), (2, 3)] and o.tolist() == [0] * 4
    b2, y2, x2, _ = object_cells(fg, mask, (8, 12))  # a finer grid: 4 cells per source cell
    assert len(b2) == 16 and set(y2.tolist()) == {2, 3, 4, 5}


@pytest.mark.parametrize("dense", [True, False])
def test_heading_loss_dense_covers_every_visible_cell(dense):
    cfg = small_cfg()
    cfg.loss.heading_dense = dense
    model = build_model(cfg)
    batch = make_fake_batch(2, 64, 128, seed=3, objects_per_image=3)
    out = _oracle_outputs(batch, cfg)
    ce_centre, res_centre = model._heading_loss(out["heading"], batch)
    # the oracle encodes the heading at the centre cells only: centre-only loss ~0, dense loss not
    assert (ce_centre.item() > 0.5) == dense and (res_centre.item() > 1e-3) == dense
    # write each object's bin / residual on all its visible cells: the dense loss vanishes too
    heading = out["heading"].clone()
    fg = batch["fg_obj"]
    for i in range(fg.shape[0]):
        ys, xs = torch.nonzero(fg[i] >= 0, as_tuple=True)
        for y, x in zip(ys.tolist(), xs.tolist()):
            k = int(fg[i, y, x])
            if not batch["mask"][i, k]:
                continue
            hb = int(batch["heading_bin"][i, k])
            heading[i, :, y, x] = 0.0
            heading[i, hb, y, x] = 20.0
            heading[i, 12 + hb, y, x] = batch["heading_res"][i, k]
    w = heading.shape[-1]
    for i in range(fg.shape[0]):  # centre cells keep their own object's code (a centre may lie on a nearer object)
        for k in torch.nonzero(batch["mask"][i])[:, 0]:
            y, x = divmod(int(batch["indices"][i, k]), w)
            heading[i, :, y, x] = out["heading"][i, :, y, x]
            heading[i, int(batch["heading_bin"][i, k]), y, x] = 20.0
    ce, res = model._heading_loss(heading, batch)
    assert ce.item() < 1e-6 and res.item() < 1e-6


def test_heading_roi_head_trains_and_decodes():
    cfg = small_cfg()
    cfg.heads.heading_roi = True
    model = build_model(cfg)
    assert not hasattr(model.heads, "heading") and hasattr(model.heads, "heading_roi")
    batch = make_fake_batch(2, 64, 128, seed=4, objects_per_image=3)
    out = model(batch)
    assert "heading" not in out
    total, terms = model.loss(out, batch)
    assert terms["heading_cls"].item() == pytest.approx(math.log(12), abs=0.3)
    total.backward()
    g = [p.grad for p in model.heads.heading_roi.parameters()]
    assert all(x is not None for x in g) and sum(x.abs().sum() for x in g) > 0
    # decoding takes the heading from crops of the decoded 2D boxes: the alpha of each detection is the
    # head's own output for that box
    model.eval()
    with torch.no_grad():
        out = model(batch)
        dec = model.decode(out, batch, k=5)
        bidx = torch.arange(2).repeat_interleave(5)
        logits = model.heads.heading_roi(batch["image"], dec["box2d"].reshape(10, 4), bidx).reshape(2, 5, 24)
    from monojsg.geometry import decode_heading

    hb = logits[..., :12].argmax(-1)
    alpha = decode_heading(hb.float(), logits[..., 12:].gather(-1, hb[..., None])[..., 0], 12)
    assert torch.allclose(dec["alpha"], alpha, atol=1e-5)
    dets = model.predict(batch)
    assert len(dets) == 2


def test_heading_roi_head_learns_a_fixed_batch():
    from monojsg.models.heading_roi import RoiHeadingHead

    torch.manual_seed(0)
    head = RoiHeadingHead(12, (16, 32))
    image = torch.randn(2, 3, 64, 128)
    boxes = torch.tensor([[4.0, 4, 40, 30], [50, 10, 120, 60], [10, 30, 60, 62], [70, 2, 100, 20]])
    bidx = torch.tensor([0, 0, 1, 1])
    target = torch.tensor([1, 5, 7, 11])
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    for _ in range(60):
        loss = torch.nn.functional.cross_entropy(head(image, boxes, bidx)[:, :12], target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    head.eval()
    assert (head(image, boxes, bidx)[:, :12].argmax(1) == target).all()
    assert head(image, boxes[:0], bidx[:0]).shape == (0, 24)
