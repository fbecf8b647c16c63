"""Tests of the MonoJSG refinement: ROI align, candidate geometry, cost volume, constraint modes, flip."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from monojsg.geometry import (
    camera_to_noc,
    flip_boxes2d,
    flip_noc,
    flip_projection,
    flip_uv,
    flip_yaw,
    gravity_centre,
    project,
    project_box_corners,
    unproject,
)
from monojsg.models.config import RefineConfig
from monojsg.models.cost_volume import Proposals, assemble_cost_volume, candidate_offsets
from monojsg.models.losses import laplacian_depth_loss
from monojsg.models.refine import DepthRefiner
from monojsg.models.roi import roi_align, sample_points

torch.set_num_threads(1)

STRIDE = 4
H_IN, W_IN = 96, 320  # a small input keeps the tests fast
# KITTI's P2 (training/calib/000000) at half resolution, principal point moved into the small image.
P2_SMALL = np.array([[360.77, 0.0, 150.0, 22.43], [0.0, 360.77, 40.0, 0.108], [0.0, 0.0, 1.0, 0.002745884]])

def _scene(dtype=torch.float64, loc=(1.2, 1.6, 14.0), dims=(1.5, 1.6, 3.9), ry=0.6):
    """One car and a *perfect* NOC map: every cell's NOC puts it on its own viewing ray at the true pose."""
    P = torch.tensor(P2_SMALL, dtype=dtype)
    loc_t = torch.tensor(loc, dtype=dtype)
    dims_t = torch.tensor(dims, dtype=dtype)
    ry_t = torch.tensor(ry, dtype=dtype)
    centre = gravity_centre(loc_t, dims_t)
    uv_c, _ = project(centre, P)
    corners_uv, _ = project_box_corners(loc_t, dims_t, ry_t, P)
    box = torch.cat([corners_uv.min(0).values, corners_uv.max(0).values])
    Hn, Wn = H_IN // STRIDE, W_IN // STRIDE
    ys, xs = torch.meshgrid(torch.arange(Hn, dtype=dtype), torch.arange(Wn, dtype=dtype), indexing="ij")
    cell_uv = torch.stack([STRIDE * xs + (STRIDE - 1) / 2, STRIDE * ys + (STRIDE - 1) / 2], -1)
    # Points on the rays through the cell centres, on the fronto-parallel plane through the centre:
    # NOC is then affine in the pixel position, so bilinear ROI align of the map is exact.
    pts = unproject(cell_uv, torch.full((Hn, Wn), float(centre[2]), dtype=dtype), P)
    noc = camera_to_noc(pts, loc_t, dims_t, ry_t)  # [Hn, Wn, 3]
    noc_map = noc.permute(2, 0, 1)[None].contiguous()
    g = torch.Generator().manual_seed(0)
    feats = torch.nn.functional.avg_pool2d(torch.randn(1, 8, Hn, Wn, generator=g, dtype=dtype), 3, 1, 1)
    return dict(P=P, loc=loc_t, dims=dims_t, ry=ry_t, centre=centre, uv_c=uv_c, box=box, noc_map=noc_map, feats=feats)


def _proposals(sc, depth, sigma=1.0) -> Proposals:
    dt = sc["P"].dtype
    return Proposals(
        batch_idx=torch.zeros(1, dtype=torch.long),
        box2d=sc["box"][None].clone(),
        centre_uv=sc["uv_c"][None].clone(),
        depth=torch.tensor([depth], dtype=dt),
        sigma=torch.tensor([sigma], dtype=dt),
        dims=sc["dims"][None].clone(),
        ry=sc["ry"].reshape(1).clone(),
        cls=torch.zeros(1, dtype=torch.long),
        score=torch.ones(1, dtype=dt),
    )


def _cfg(**kw) -> RefineConfig:
    base = dict(enabled=True, num_candidates=16, roi_size=(8, 8), semantic_channels=4, hidden_channels=8,
                num_conv2d=1, num_conv3d=1, sampling="uniform", uniform_step=0.25)
    base.update(kw)
    return RefineConfig(**base)


def test_sample_points_matches_pixel_centres():
    f = torch.arange(2 * 3 * 4 * 5, dtype=torch.float64).reshape(2, 3, 4, 5)
    # cell (x=2, y=1) of a stride-4 map is centred on input pixel (4·2 + 1.5, 4·1 + 1.5)
    pts = torch.tensor([[[9.5, 5.5]], [[13.5, 1.5]]], dtype=torch.float64)
    out = sample_points(f, pts, torch.tensor([1, 0]), stride=4)
    assert torch.allclose(out[0, :, 0], f[1, :, 1, 2])
    assert torch.allclose(out[1, :, 0], f[0, :, 0, 3])
    # half-way between two cells: the bilinear mean
    mid = sample_points(f, torch.tensor([[[11.5, 5.5]]], dtype=torch.float64), torch.tensor([0]), 4)
    assert torch.allclose(mid[0, :, 0], 0.5 * (f[0, :, 1, 2] + f[0, :, 1, 3]))


def test_roi_align_of_an_affine_map_is_exact():
    Hn, Wn = 12, 20
    ys, xs = torch.meshgrid(torch.arange(Hn, dtype=torch.float64), torch.arange(Wn, dtype=torch.float64), indexing="ij")
    u, v = 4 * xs + 1.5, 4 * ys + 1.5
    fmap = torch.stack([u, v])[None]  # the map stores its own input-pixel coordinates
    boxes = torch.tensor([[10.0, 8.0, 50.0, 30.0], [20.0, 4.0, 30.0, 40.0]], dtype=torch.float64)
    out = roi_align(fmap, boxes, torch.tensor([0, 0]), (4, 5), stride=4, sampling_ratio=2)
    # bin centres of the first box
    exp_u = 10 + (torch.arange(5, dtype=torch.float64) + 0.5) * 8
    exp_v = 8 + (torch.arange(4, dtype=torch.float64) + 0.5) * 5.5
    assert torch.allclose(out[0, 0], exp_u[None].expand(4, 5))
    assert torch.allclose(out[0, 1], exp_v[:, None].expand(4, 5))


@pytest.mark.parametrize("mode", ["dense-geo", "jsg-constraint", "sparse-geo"])
@pytest.mark.parametrize("sampling", ["uniform", "adaptive"])
def test_constraint_modes_recover_true_depth(mode, sampling):
    sc = _scene()
    z_true = float(sc["centre"][2])
    cfg = _cfg(constraint=mode, sampling=sampling, lam=0.2, num_candidates=32)
    ref = DepthRefiner(cfg, feature_channels=8).double()
    # proposal 1.3 m too far, not on a grid point
    out = ref(sc["feats"], sc["noc_map"], sc["P"][None], _proposals(sc, z_true + 1.3, sigma=1.5))
    step = float(out["step"][0])
    assert abs(float(out["depth"][0]) - z_true) <= step + 1e-9
    if mode != "sparse-geo":
        # energy minimal at the candidate nearest the true depth, and ≈ 0 when a candidate hits it
        i_best = int(out["energy"][0].argmin())
        assert abs(float(out["z_cand"][0, i_best]) - z_true) <= 0.5 * step + 1e-9


def test_geometric_energy_zero_and_minimal_at_true_depth():
    sc = _scene()
    z_true = float(sc["centre"][2])
    cfg = _cfg(constraint="dense-geo", num_candidates=16, uniform_step=0.25)
    ref = DepthRefiner(cfg, feature_channels=8).double()
    out = ref(sc["feats"], sc["noc_map"], sc["P"][None], _proposals(sc, z_true + 3 * 0.25))
    e = out["energy"][0]
    i_true = 16 // 2 - 3
    assert abs(float(out["z_cand"][0, i_true]) - z_true) < 1e-9
    assert float(e[i_true]) < 1e-6
    assert int(e.argmin()) == i_true
    # the energy grows monotonically away from the true depth on both sides
    assert torch.all(e[:i_true].diff() < 0) and torch.all(e[i_true:].diff() > 0)


def _random_refiner(cfg, seed=0, feature_channels=8):
    torch.manual_seed(seed)
    ref = DepthRefiner(cfg, feature_channels=feature_channels).double()
    with torch.no_grad():
        for prm in ref.parameters():
            prm.copy_(torch.randn_like(prm) * 0.3)
    return ref


def test_gradients_reach_features_through_both_samplings():
    sc = _scene()
    z_true = float(sc["centre"][2])
    cfg = _cfg(features="geo+semantic")
    ref = _random_refiner(cfg)
    props = _proposals(sc, z_true + 0.4)
    fmap = sc["feats"].clone().requires_grad_(True)
    proj = ref.proj(fmap)
    zc = ref.candidates(props)[1]
    geo = ref.geometry(sc["noc_map"], sc["P"][None], props, zc)
    fp, fq = ref.sample_features(proj, 4, props, geo)
    vol = assemble_cost_volume(fp, fq, geo["p_n"], geo["phat_n"])
    logits, _ = ref.net(vol)
    loss = (logits.softmax(1) * candidate_offsets(cfg.num_candidates, logits)).sum()
    g_fp, g_fq, g_map = torch.autograd.grad(loss, [fp, fq, fmap])
    assert g_fp.abs().sum() > 0 and g_fq.abs().sum() > 0 and g_map.abs().sum() > 0
    # and the full forward trains F end-to-end through the Laplacian loss
    fmap2 = sc["feats"].clone().requires_grad_(True)
    out = ref(fmap2, sc["noc_map"], sc["P"][None], props)
    laplacian_depth_loss(out["depth"], out["log_sigma"], torch.tensor([z_true], dtype=torch.float64)).sum().backward()
    assert fmap2.grad.abs().sum() > 0


def _flipped(sc, props):
    W = W_IN
    noc_f = sc["noc_map"].flip(-1)
    noc_f = flip_noc(noc_f.permute(0, 2, 3, 1)).permute(0, 3, 1, 2).contiguous()
    P_f = flip_projection(sc["P"], W)
    pf = Proposals(
        batch_idx=props.batch_idx, box2d=flip_boxes2d(props.box2d, W), centre_uv=flip_uv(props.centre_uv, W),
        depth=props.depth, sigma=props.sigma, dims=props.dims, ry=flip_yaw(props.ry), cls=props.cls,
        score=props.score,
    )
    return sc["feats"].flip(-1).contiguous(), noc_f, P_f, pf


@pytest.mark.parametrize("mode,extra", [("none", {}), ("none", {"roi_scale_input": True}),
                                        ("none", {"residual_input": True, "roi_scale_input": True}),
                                        ("dense-geo", {}), ("jsg-constraint", {}), ("sparse-geo", {})])  # fmt: skip
@pytest.mark.parametrize("features", ["geo+semantic", "all"])
def test_flip_gives_the_same_refined_depth(mode, extra, features):
    sc = _scene()
    z_true = float(sc["centre"][2])
    cfg = _cfg(constraint=mode, features=features, sampling="adaptive", lam=0.15, **extra)
    ref = _random_refiner(cfg).eval()
    props = _proposals(sc, z_true - 0.7, sigma=2.0)
    g = torch.Generator().manual_seed(3)
    image = torch.nn.functional.avg_pool2d(torch.randn(1, 3, H_IN, W_IN, generator=g, dtype=torch.float64), 5, 1, 2)
    out = ref(sc["feats"], sc["noc_map"], sc["P"][None], props, image=image)
    feats_f, noc_f, P_f, props_f = _flipped(sc, props)
    out_f = ref(feats_f, noc_f, P_f[None], props_f, image=image.flip(-1))
    assert torch.allclose(out["depth"], out_f["depth"], atol=1e-9)
    assert abs(float(out["depth"][0].detach()) - (z_true - 0.7)) > 1e-6
    if mode == "none":
        assert torch.allclose(out["prob"], out_f["prob"], atol=1e-9)
        assert torch.allclose(out["log_sigma"], out_f["log_sigma"], atol=1e-9)


def test_soft_argmax_is_a_sum_and_reaches_the_grid_ends():
    """A one-hot distribution at candidate i moves the depth by the full Δz·(i − D/2) (official code: /D)."""
    sc = _scene()
    cfg = _cfg(features="geo")
    ref = DepthRefiner(cfg, feature_channels=8).double()
    with torch.no_grad():
        ref.net.fc[-1].bias.fill_(0.0)
    hooked = {}

    def fake_net(volume):
        logits = torch.full((volume.shape[0], cfg.num_candidates), -50.0, dtype=volume.dtype)
        logits[:, 0] = 50.0
        hooked["called"] = True
        return logits, torch.zeros(volume.shape[0], dtype=volume.dtype)

    ref.net.forward = fake_net
    out = ref(sc["feats"], sc["noc_map"], sc["P"][None], _proposals(sc, 20.0))
    assert hooked["called"]
    assert abs(float(out["depth"][0]) - (20.0 - cfg.uniform_step * cfg.num_candidates / 2)) < 1e-6


def test_roi_scale_channels_tell_the_network_the_roi_size():
    sc = _scene()
    z_true = float(sc["centre"][2])
    ref = _random_refiner(_cfg(roi_scale_input=True)).eval()
    props = _proposals(sc, z_true)
    seen = []
    inner = ref.net.forward
    ref.net.forward = lambda v: (seen.append(v), inner(v))[1]
    ref(sc["feats"], sc["noc_map"], sc["P"][None], props)
    w, h = (props.box2d[0, 2:] - props.box2d[0, :2]).tolist()
    v = seen[0]
    assert v.shape[1] == ref.net.conv2d[0].conv.in_channels == 2 * (ref.feat_channels + 2) + 2
    assert torch.allclose(v[0, -2], torch.tensor(w / 4).log().to(v.dtype)) and torch.allclose(v[0, -1], torch.tensor(h / 4).log().to(v.dtype))


def test_chunking_gives_the_same_result():
    sc = _scene()
    z_true = float(sc["centre"][2])
    ref = _random_refiner(_cfg()).eval()
    props = Proposals.cat([_proposals(sc, z_true + d) for d in (-1.0, 0.3, 0.9)])
    a = ref(sc["feats"], sc["noc_map"], sc["P"][None], props)
    ref.cfg.chunk_size = 2
    b = ref(sc["feats"], sc["noc_map"], sc["P"][None], props)
    assert torch.allclose(a["depth"], b["depth"], atol=1e-9)


def test_bad_config_values_are_reported():
    with pytest.raises(ValueError, match="refine.sampling"):
        DepthRefiner(_cfg(sampling="log"))
    with pytest.raises(ValueError, match="refine.features"):
        DepthRefiner(_cfg(features="rgb"))
    with pytest.raises(ValueError, match="refine.constraint"):
        DepthRefiner(_cfg(constraint="lidar"))


def test_step_residual_reads_candidate_steps_and_scores_the_true_depth():
    """Exact NOC: at the true depth every bin's residual is ~0 and its score ~1; k steps off, the
    ROI's edge reads about ±k steps, and a zero NOC confidence zeroes the score."""
    from monojsg.models.cost_volume import step_residual

    sc = _scene()
    z_true = float(sc["centre"][2])
    cfg = _cfg(features="geo", residual_input=True)
    ref = DepthRefiner(cfg, feature_channels=8).double()
    props = _proposals(sc, z_true)  # candidate D/2 is the true depth
    step, z_cand = ref.candidates(props)
    geo = ref.geometry(sc["noc_map"], sc["P"][None], props, z_cand)
    res = step_residual(geo["p_n"], geo["phat_n"], step, props.depth, cfg.num_candidates)  # [1, 3, D, H, W]
    i0 = cfg.num_candidates // 2
    assert res[0, :2, i0].abs().max() < 0.05 and res[0, 2, i0].min() > 0.99
    k = 3
    edge_u = res[0, 0, i0 + k][:, [0, -1]].abs().mean()  # the ROI's left and right bin columns
    assert 0.5 * k < float(edge_u) < 1.5 * k and res[0, 2, i0 + k].mean() < res[0, 2, i0].mean()
    w = torch.zeros(1, *cfg.roi_size, dtype=torch.float64)
    assert step_residual(geo["p_n"], geo["phat_n"], step, props.depth, cfg.num_candidates, w)[0, 2].abs().max() == 0
