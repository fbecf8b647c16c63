"""`monojsg diagnose refine-curve`: stage 2 per NOC quality on a fixed stage 1 (tiny smoke run, resumable)."""

from __future__ import annotations

import json

import pytest
import torch

from monojsg.cli import main
from monojsg.testing.shards import write_synthetic_shards

torch.set_num_threads(1)

TINY = ["model.heads.head_conv=8", "model.backbone.channels=[8,8,16,16,32,32]", "data.loader.input_size=[64,256]",
        "data.batch_size=2", "data.num_workers=0", "data.val_batch_size=2", "train.log_every=1",
        "train.tensorboard=false", "train.progress=false", "optim.warmup_iters=1", "model.refine.num_candidates=8",
        "model.refine.roi_size=[6,6]", "model.refine.hidden_channels=8", "model.refine.semantic_channels=4",
        "model.refine.top_k=5", "train.ckpt_every=1"]  # fmt: skip


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("curve")
    write_synthetic_shards(root / "train", 4, frames_per_shard=4, row_group_frames=2, seed=1, width=256, height=78)
    write_synthetic_shards(root / "val", 2, frames_per_shard=2, row_group_frames=2, seed=2, width=256, height=78)
    return root


def test_refine_curve_smoke_and_resume(shards, tmp_path, capsys):
    s1 = tmp_path / "s1"
    assert main(["train", "synth", "--work-dir", str(s1), "--set", *TINY, "train.max_iters=1",
                 f"data.train_shards={shards / 'train'}", "data.val_shards=null"]) == 0  # fmt: skip
    out = tmp_path / "curve"
    args = ["diagnose", "refine-curve", "synth_refine", "--init-from", str(s1 / "last.pt"), "--out-dir", str(out),
            "--noise", "0", "0.3", "--iters", "2", "--train-shards", str(shards / "train"), "--val-shards",
            str(shards / "val"), "--set", *TINY]  # fmt: skip
    assert main(args) == 0
    curve = json.loads((out / "curve.json").read_text())
    names = [p["name"] for p in curve["points"]]
    assert names == ["lidar_noise0_drop0", "lidar_noise0.3_drop0", "predicted"]
    p0, p3, pr = curve["points"]
    assert p0["noc_l1"] == 0.0 and p3["noc_l1"] == pytest.approx(0.3 * 0.798, rel=0.35)  # σ·√(2/π)
    assert pr["noc_l1"] == pytest.approx(pr["head_noc_l1"]) and curve["head_noc_l1"] > 0
    # the detector is frozen and shared: every point has the same unrefined depth error
    assert p0["median_before_m"] == p3["median_before_m"] == pr["median_before_m"]
    assert (out / "curve.png").stat().st_size > 0
    for n in names:
        r = json.loads((out / "points" / n / "result.json").read_text())
        assert r["iterations"] == 2 and r["point"]["name"] == n and "Car_3d_moderate_R40_loose" in r["ap_unrefined"]
    # resumable per point: finished points are reused; a point without its result is evaluated again
    # from its finished run (no retraining), and the curve is the same
    (out / "points" / names[1] / "result.json").unlink()
    before = (out / "points" / names[0] / "last.pt").stat().st_mtime_ns
    capsys.readouterr()
    assert main(args) == 0
    text = capsys.readouterr().out
    assert text.count("reused") == 2 and "training stage 2" not in text
    assert (out / "points" / names[0] / "last.pt").stat().st_mtime_ns == before
    again = json.loads((out / "curve.json").read_text())
    assert again["points"][1]["median_after_m"] == p3["median_after_m"]
    # --plot-only draws the finished points of a larger set and trains nothing
    capsys.readouterr()
    assert main(args[:-len(TINY) - 1] + ["--noise", "0", "0.3", "0.6", "--plot-only", "--set", *TINY]) == 0
    text = capsys.readouterr().out
    assert "lidar_noise0.6_drop0] not finished" in text and "training stage 2" not in text
    assert [p["name"] for p in json.loads((out / "curve.json").read_text())["points"]] == names


def test_refine_curve_points_per_box_source():
    from monojsg.diagnostics.refine_curve import curve_points

    pts = curve_points([0.0, 0.1], 0.0, True, ["predicted", "gt"])
    assert [p["name"] for p in pts] == ["lidar_noise0_drop0", "lidar_noise0.1_drop0", "predicted",
                                        "lidar_noise0_drop0_gtbox", "lidar_noise0.1_drop0_gtbox", "predicted_gtbox"]
    assert [p["box"] for p in pts] == ["predicted"] * 3 + ["gt"] * 3
    assert [p["name"] for p in curve_points([0.0, 0.1], 0.0, False, ["gt"])] == ["lidar_noise0_drop0_gtbox", "lidar_noise0.1_drop0_gtbox"]
