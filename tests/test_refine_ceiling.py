"""The 2D–3D constraint's ceiling (``monojsg.diagnostics.refine_ceiling``) and ``monojsg diagnose refine``."""

from __future__ import annotations

import json

import pytest
import torch

from monojsg.diagnostics.refine_ceiling import CEILING_ROWS, CeilingReport, format_ceiling, object_noc_points
from monojsg.models.cost_volume import Proposals
from monojsg.testing.fake_batch import make_fake_batch

torch.set_num_threads(1)


def test_object_noc_points_picks_the_objects_cells():
    noc_obj = torch.full((2, 3, 4), -1)
    noc_obj[0, 0, 1] = noc_obj[0, 2, 3] = 1
    noc_obj[0, 1, 1] = 0
    noc_obj[1, 2, 0] = 1
    mask = (noc_obj >= 0).float()[:, None]
    mask[0, 0, 2, 3] = 0  # a cell of object 1 without a lidar sample
    noc_map = torch.arange(2 * 3 * 3 * 4, dtype=torch.float32).reshape(2, 3, 3, 4)
    uv, noc, valid = object_noc_points(noc_map, mask, noc_obj, torch.tensor([0, 1, 0]), torch.tensor([1, 1, 0]), stride=4)
    assert valid.tolist() == [[True], [True], [True]]
    # cell (row 0, col 1) of image 0 sits at pixel (4·1 + 1.5, 4·0 + 1.5)
    assert uv[0, 0].tolist() == [5.5, 1.5] and uv[1, 0].tolist() == [1.5, 9.5] and uv[2, 0].tolist() == [5.5, 5.5]
    assert noc[0, 0].tolist() == noc_map[0, :, 0, 1].tolist()
    assert noc[1, 0].tolist() == noc_map[1, :, 2, 0].tolist()
    # more cells than max_points: evenly spaced, all valid
    big = torch.zeros(1, 10, 10, dtype=torch.long)
    uv, _, valid = object_noc_points(torch.zeros(1, 3, 10, 10), torch.ones(1, 1, 10, 10), big, torch.tensor([0]), torch.tensor([0]), 1, max_points=10)
    assert valid.all() and uv.shape == (1, 10, 2) and uv[0, :, 1].tolist() == [float(i) for i in range(10)]


def _gt_proposals(batch: dict, depth_offset: float = 1.0, dims_scale: float = 1.0) -> Proposals:
    mask = batch["mask"].bool()
    b, k = torch.nonzero(mask, as_tuple=True)
    n = b.shape[0]
    return Proposals(
        batch_idx=b,
        box2d=batch["boxes2d"][b, k],
        centre_uv=batch["center_3d"][b, k],
        depth=batch["depth"][b, k] + depth_offset,
        sigma=torch.ones(n),
        dims=batch["dims"][b, k] * dims_scale,
        ry=batch["boxes3d"][b, k, 6],
        cls=batch["cls_ids"][b, k],
        score=torch.ones(n),
    )


def test_ceiling_is_exact_with_perfect_inputs_and_scales_with_the_dims():
    batch = make_fake_batch(batch_size=2, height=96, width=320, objects_per_image=3, seed=4, lidar_fraction=1.0)
    rep = CeilingReport(span_m=3.0, step_m=0.02)
    assert rep.update(_gt_proposals(batch), batch["noc_map"], 4, batch, 4) > 0
    s = rep.summary()
    assert s["prior_median_abs_err_m"] == pytest.approx(1.0, abs=1e-4)
    for name in CEILING_ROWS:  # every input is the truth: each row finds the GT depth
        assert s["rows"][name]["median_abs_err_m"] <= 0.021, name
        assert s["rows"][name]["best_blend_weight"] == 1.0
    assert s["inputs"]["noc_median_l1"] == pytest.approx(0.0, abs=1e-5)
    # dims 10 % too large: the same pixels fit an object 10 % farther (exact scale equivariance)
    rep = CeilingReport(span_m=8.0, step_m=0.02)
    props = _gt_proposals(batch, depth_offset=0.0, dims_scale=1.1)
    rep.update(props, batch["noc_map"], 4, batch, 4)
    a = rep.arrays()
    rel = (a["pred. dims"] - a["target"]) / a["target"]
    assert abs(float(torch.tensor(rel).median()) - 0.1) < 0.01
    assert abs(a["all GT"] - a["target"]).max() <= 0.021
    assert "pred. dims" in format_ceiling(rep.summary())


def test_ceiling_without_matches():
    batch = make_fake_batch(batch_size=1, height=64, width=128, objects_per_image=1, seed=1)
    props = _gt_proposals(batch)
    props.box2d = props.box2d + 500.0  # nowhere near a GT
    rep = CeilingReport()
    assert rep.update(props, batch["noc_map"], 4, batch, 4) == 0
    assert rep.summary()["matched"] == 0 and "no matched" in format_ceiling(rep.summary())


def test_diagnose_refine_cli(tmp_path, capsys):
    from monojsg.preprocessing.kitti import preprocess_kitti
    from monojsg.train.checkpoint import save_checkpoint
    from monojsg.train.config import DataConfig, ExperimentConfig, to_dict

    from monojsg.cli import main
    from monojsg.models import ModelConfig, build_model
    from monojsg.models.config import BackboneConfig, HeadConfig
    from monojsg.synth import generate_kitti

    root = tmp_path / "synth"
    generate_kitti(root, frames=2, seed=5, val_fraction=0.0, image_size=(621, 188), progress=False)
    preprocess_kitti(root, tmp_path / "shards", progress=False)
    mcfg = ModelConfig(backbone=BackboneConfig(channels=(8, 8, 16, 16, 32, 32)), heads=HeadConfig(head_conv=16))
    cfg = ExperimentConfig(model=mcfg, data=DataConfig(loader={"input_size": [96, 320]}))
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "s1.pt", {"model": build_model(mcfg).state_dict(), "config": to_dict(cfg)})
    out = tmp_path / "ceiling.json"
    # an untrained detector: match any proposal to the best GT of its image (IoU ≥ 0)
    args = ["diagnose", "refine", str(ckpt), "--shards", str(tmp_path / "shards"), "--no-progress", "--match-iou", "0",
            "--noc-stride", "2", "--span", "4", "--step", "0.1", "--json", str(out)]
    assert main(args) == 0
    s = json.loads(out.read_text())
    assert s["matched"] > 0 and s["noc_stride"] == 2 and set(s["rows"]) == set(CEILING_ROWS)
    # the GT row is the resolution bound: far better than an untrained detector's depth
    assert s["rows"]["all GT"]["median_abs_err_m"] < s["prior_median_abs_err_m"]
    assert "ceiling of the 2D–3D constraint" in capsys.readouterr().out
    assert main(["diagnose", "refine", str(tmp_path / "missing.pt"), "--shards", str(tmp_path / "shards")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
