"""Targets of the shard loader: geometry after flip / resize, heatmap peaks, NOC and mask maps."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from monojsg.datasets import LoaderConfig, TargetBuilder, gaussian_radius

from monojsg.geometry import (
    apply_image_affine_to_uv,
    flip_image,
    flip_uv,
    gravity_centre,
    noc_to_camera,
    project,
)
from monojsg.schema import rle_to_mask
from monojsg.testing.shards import make_frame_record

torch.set_num_threads(1)

CFG = LoaderConfig(input_size=(192, 640))


@pytest.fixture(scope="module")
def record():
    return make_frame_record("000007", seed=11)


def _reprojection_error(view) -> np.ndarray:
    o, i = view.objects, view.noc_obj_index
    X = noc_to_camera(view.noc_xyz, o.location[i], o.dims_hwl[i], o.rotation_y[i])
    uv, _ = project(X, view.P2)
    return np.abs(uv - view.noc_uv).max(-1)


@pytest.mark.parametrize("flip", [False, True])
def test_noc_samples_reproject_onto_their_pixels(record, flip):
    builder = TargetBuilder(CFG)
    view = builder.augment(record, flip=flip)
    assert view.flipped is flip
    assert len(view.noc_uv) > 100
    assert _reprojection_error(view).max() < 0.5
    # the sample positions are the flipped original positions, computed independently
    uv0 = record.noc_uv.astype(np.float64)
    expected = flip_uv(uv0, record.image_width) if flip else uv0
    np.testing.assert_allclose(view.noc_uv, expected, atol=1e-9)  # KITTI-sized: pad only


def test_flipped_sample_targets_are_consistent(record):
    builder = TargetBuilder(CFG)
    s0, s1 = builder(record, flip=False), builder(record, flip=True)
    W, H = record.image_width, record.image_height
    assert bool(s1["flipped"]) and not bool(s0["flipped"])
    # image content mirrored, padding untouched (0 = the ImageNet mean)
    torch.testing.assert_close(s1["image"][:, :H, :W], s0["image"][:, :H, :W].flip(-1))
    assert s1["image"][:, H:, :].abs().max() == 0 and s1["image"][:, :, W:].abs().max() == 0
    # the Van is not a trained class; the three others are
    assert int(s1["num_objects"]) == 3 and sorted(s1["cls_ids"][:3].tolist()) == [0, 1, 2]

    Ho, Wo = CFG.output_size
    P_orig = record.P2
    centre = gravity_centre(record.obj_location, record.obj_dims_hwl)
    uv_c, _ = project(centre, P_orig)
    uv_flip = flip_uv(uv_c, W)  # flipped projected centre, from the original geometry
    for j in range(int(s1["num_objects"])):
        # which record object is this? match by depth and dims
        rec_j = int(np.argmin(np.abs(centre[:, 2] - float(s1["depth"][j])) + np.abs(record.obj_dims_hwl - s1["dims"][j].numpy()).sum(-1)))
        np.testing.assert_allclose(s1["center_3d"][j].numpy(), uv_flip[rec_j], atol=1e-3)
        ctr = np.floor(uv_flip[rec_j] / 4).astype(int)
        assert int(s1["indices"][j]) == ctr[1] * Wo + ctr[0]
        hm = s1["heatmap"][int(s1["cls_ids"][j])]
        assert float(hm[ctr[1], ctr[0]]) == pytest.approx(1.0)
        assert float(hm[max(0, ctr[1] - 2) : ctr[1] + 3, max(0, ctr[0] - 2) : ctr[0] + 3].max()) == pytest.approx(1.0)
        np.testing.assert_allclose(
            s1["offset_3d"][j].numpy(), uv_flip[rec_j] / 4 - ctr, atol=1e-4
        )
        # 3D box: x mirrored, ry ↦ π − ry; 3D centre projects with the flipped P2 to the flipped centre
        b = s1["boxes3d"][j].double().numpy()
        assert b[0] == pytest.approx(-record.obj_location[rec_j, 0], abs=1e-5)
        uv_p, _ = project(gravity_centre(b[:3], b[3:6]), s1["P2"].double().numpy())
        np.testing.assert_allclose(uv_p, uv_flip[rec_j], atol=1e-2)
        # 2D box mirrored
        x1, y1, x2, y2 = record.obj_box2d[rec_j]
        np.testing.assert_allclose(s1["boxes2d"][j].numpy(), [W - 1 - x2, y1, W - 1 - x1, y2], atol=1e-4)
        # heading of the flipped alpha
        assert 0 <= int(s1["heading_bin"][j]) < 12


def test_noc_map_cells_reproject_into_their_cell(record):
    builder = TargetBuilder(CFG)
    view = builder.augment(record, flip=True)
    s = builder.targets(view)
    st = CFG.noc_stride
    ys, xs = np.nonzero(s["noc_mask"][0].numpy())
    assert len(ys) > 50
    obj = s["noc_obj"][ys, xs].numpy()
    assert (obj >= 0).all() and (obj < int(s["num_objects"])).all()
    b = s["boxes3d"].double().numpy()[obj]
    noc = s["noc_map"][:, ys, xs].T.double().numpy()
    X = noc_to_camera(noc, b[:, :3], b[:, 3:6], b[:, 6])
    uv, _ = project(X, s["P2"].double().numpy())
    # the mean NOC of a cell's samples lands in that cell (pixels s·x − ½ … s·x + s − ½)
    assert (uv[:, 0] >= st * xs - 0.5 - 0.25).all() and (uv[:, 0] <= st * xs + st - 0.5 + 0.25).all()
    assert (uv[:, 1] >= st * ys - 0.5 - 0.25).all() and (uv[:, 1] <= st * ys + st - 0.5 + 0.25).all()
    assert (s["noc_obj"][s["noc_mask"][0] == 0] == -1).all()


def test_fg_obj_follows_the_flipped_masks(record):
    builder = TargetBuilder(CFG)
    s = builder(record, flip=True)
    H, W = record.image_height, record.image_width
    st = CFG.noc_stride
    fg = s["fg_obj"].numpy()
    assert (fg >= 0).sum() > 50
    centre = gravity_centre(record.obj_location, record.obj_dims_hwl)
    for j in range(int(s["num_objects"])):
        rec_j = int(np.argmin(np.abs(centre[:, 2] - float(s["depth"][j]))))
        mask = flip_image(rle_to_mask(record.obj_mask_rle[rec_j], H, W))  # flipped independently
        ys, xs = np.nonzero(fg == j)
        assert len(ys) > 0
        u = np.floor(st * xs + (st - 1) / 2 + 0.5).astype(int)
        v = np.floor(st * ys + (st - 1) / 2 + 0.5).astype(int)
        assert mask[v, u].all()
        # and every cell centre inside that mask is labelled (with this or a nearer object)
        gy, gx = np.mgrid[0 : CFG.noc_size[0], 0 : CFG.noc_size[1]]
        cu = np.floor(st * gx + (st - 1) / 2 + 0.5).astype(int)
        cv = np.floor(st * gy + (st - 1) / 2 + 0.5).astype(int)
        ok = (cu < W) & (cv < H)
        inside = np.zeros_like(ok)
        inside[ok] = mask[cv[ok], cu[ok]]
        assert (fg[inside] >= 0).all()


def test_resize_and_flip_waymo_like():
    rec = make_frame_record("w0", seed=5, width=1280, height=640, per_face=60, dataset="waymo")
    cfg = LoaderConfig(input_size=(320, 640))
    builder = TargetBuilder(cfg)
    for flip in (False, True):
        view = builder.augment(rec, flip=flip)
        assert view.image.shape == (320, 640, 3)
        assert _reprojection_error(view).max() < 0.5
        A = view.img_affine
        uv0 = rec.noc_uv.astype(np.float64)
        np.testing.assert_allclose(apply_image_affine_to_uv(uv0, A), view.noc_uv, atol=1e-6)
        s = builder.targets(view)
        k = int(s["num_objects"])
        assert k >= 2
        uv_c, _ = project(gravity_centre(s["boxes3d"][:k, :3].double().numpy(), s["boxes3d"][:k, 3:6].double().numpy()), s["P2"].double().numpy())
        np.testing.assert_allclose(uv_c, s["center_3d"][:k].numpy(), atol=1e-2)


def test_filters_and_padding(record):
    builder = TargetBuilder(LoaderConfig(input_size=(192, 640), max_objects=2, classes=("Car", "Van")))
    s = builder(record)
    assert int(s["num_objects"]) == 2 and s["mask"].tolist() == [True, True]
    assert s["depth"][0] <= s["depth"][1]  # nearest first
    near = TargetBuilder(LoaderConfig(input_size=(192, 640), depth_range=(1.0, 2.0)))(record)
    assert int(near["num_objects"]) == 0 and near["heatmap"].max() == 0 and (near["noc_obj"] == -1).all()


def test_gaussian_radius_matches_centernet_rule():
    # h = w = 10 px at min_overlap 0.7: the third case (one corner in, one out) is the smallest
    assert gaussian_radius(np.array([10.0]), np.array([10.0]), 0.7)[0] == pytest.approx(2.7335, abs=1e-3)
    r = gaussian_radius(np.array([5.0, 10.0, 40.0]), np.array([5.0, 10.0, 40.0]), 0.7)
    assert (np.diff(r) > 0).all()


def test_photometric_jitter_is_deterministic(record):
    builder = TargetBuilder(LoaderConfig(input_size=(192, 640), photometric=True))
    a = builder(record, rng=np.random.default_rng(3))
    b = builder(record, rng=np.random.default_rng(3))
    plain = TargetBuilder(CFG)(record, flip=bool(a["flipped"]))
    torch.testing.assert_close(a["image"], b["image"])
    assert not torch.equal(a["image"], plain["image"])
    torch.testing.assert_close(a["heatmap"], plain["heatmap"])


def test_transport_form_matches_the_contract_sample(record):
    from monojsg.datasets import collate, finish_batch

    for flip in (False, True):
        ref = collate([TargetBuilder(CFG)(record, flip=flip)])
        raw = TargetBuilder(CFG, normalize=False)(record, flip=flip)
        assert raw["image"].dtype == torch.uint8 and raw["image"].shape == (3, 192, 640)
        assert raw["fg_obj"].dtype == torch.int16 and raw["noc_mask"].dtype == torch.uint8
        b = finish_batch(collate([raw]), CFG)
        assert b.keys() == ref.keys()
        for k, v in ref.items():
            if torch.is_tensor(v):
                assert b[k].dtype == v.dtype and b[k].shape == v.shape, k
                torch.testing.assert_close(b[k], v, atol=1e-5, rtol=0)
