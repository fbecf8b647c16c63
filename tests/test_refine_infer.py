"""`monojsg infer` on real KITTI sample frames (preprocessed into shards) with a tiny stage-2 model."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from monojsg.geometry import read_kitti_label

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def shards(kitti_sample_root, tmp_path_factory):
    from monojsg.preprocessing.kitti import preprocess_kitti

    root = tmp_path_factory.mktemp("kitti2")
    for sub in ("calib", "image_2", "label_2", "velodyne"):
        (root / "training" / sub).mkdir(parents=True)
        for fid in ("000000", "000001"):
            src = next((kitti_sample_root / "training" / sub).glob(f"{fid}.*"))
            shutil.copy(src, root / "training" / sub / src.name)
    out = root / "shards"
    preprocess_kitti(root, out, progress=False, store_lidar=False)
    return out


def _checkpoint(path, refine_enabled=True):
    from monojsg.train.checkpoint import save_checkpoint
    from monojsg.train.config import DataConfig, ExperimentConfig, to_dict
    from test_refine_model import tiny_cfg

    from monojsg.models import build_model

    mcfg = tiny_cfg(top_k=5)
    mcfg.refine.enabled = refine_enabled
    cfg = ExperimentConfig(model=mcfg, data=DataConfig(loader={"input_size": [384, 1280]}))
    torch.manual_seed(0)
    model = build_model(mcfg)
    save_checkpoint(path, {"model": model.state_dict(), "config": to_dict(cfg)})
    return path


def test_infer_writes_results_and_timing(shards, tmp_path):
    from monojsg.cli import main

    ckpt = _checkpoint(tmp_path / "stage2.pt")
    out_r = tmp_path / "refined"
    out_p = tmp_path / "plain"
    assert main(["infer", str(ckpt), "--shards", str(shards), "--out-dir", str(out_r), "--no-progress", "--warmup", "0"]) == 0
    assert main(["infer", str(ckpt), "--shards", str(shards), "--out-dir", str(out_p), "--no-refine", "--no-progress"]) == 0
    files = sorted(p.name for p in out_r.glob("*.txt"))
    assert files == ["000000.txt", "000001.txt"]
    timing = json.loads((out_r / "timing.json").read_text())
    assert timing["refine"] is True and timing["frames"] == 2 and timing["model_ms_mean"] > 0
    assert json.loads((out_p / "timing.json").read_text())["refine"] is False
    r = read_kitti_label(out_r / "000000.txt", with_score=True)
    p = read_kitti_label(out_p / "000000.txt", with_score=True)
    assert len(r) == len(p) > 0
    # same 2D boxes and dimensions; the refined ones moved along their rays
    assert (abs(r.box2d - p.box2d) < 0.01).all() and (abs(r.dims_hwl - p.dims_hwl) < 0.01).all()
    assert (abs(r.location[:, 2] - p.location[:, 2]) > 1e-3).any()
    # resume skips finished frames; a constraint mode by --set
    out_c = tmp_path / "constraint"
    args = ["infer", str(ckpt), "--shards", str(shards), "--out-dir", str(out_c), "--no-progress",
            "--set", "model.refine.constraint=dense-geo", "--max-frames", "1"]
    assert main(args) == 0
    assert json.loads((out_c / "timing.json").read_text())["constraint"] == "dense-geo"
    assert main(args[:-2] + ["--resume"]) == 0
    assert json.loads((out_c / "timing.json").read_text())["frames"] == 1


def test_infer_depth_report(shards, tmp_path, capsys):
    from monojsg.cli import main

    ckpt = _checkpoint(tmp_path / "stage2.pt")
    out = tmp_path / "report"
    # a loose matching threshold so that the untrained model's proposals match the sample's cars
    base = ["infer", str(ckpt), "--shards", str(shards), "--out-dir", str(out), "--no-progress", "--depth-report"]
    assert main(base + ["--match-iou", "0.0"]) == 0
    rep = json.loads((out / "depth_report.json").read_text())
    assert rep["detection_proposals"] == 2 * 5 and rep["matched"] == 10  # top_k = 5 per frame, all match at IoU ≥ 0
    assert rep["median_abs_err_before_m"] >= 0 and rep["sampling"] == "adaptive"
    assert "depth report" in capsys.readouterr().out
    # the detector alone has no refinement to report on
    assert main(base + ["--no-refine"]) == 2
    assert "--depth-report needs the refinement" in capsys.readouterr().err


def test_infer_reports_a_bad_checkpoint(tmp_path, shards, capsys):
    from monojsg.cli import main

    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["infer", str(bad), "--shards", str(shards), "--out-dir", str(tmp_path / "o")]) == 2
    assert "bad.pt" in capsys.readouterr().err


def test_infer_with_lidar_noc_is_the_diagnostic_setting(shards, tmp_path):
    from monojsg.cli import main

    ckpt = _checkpoint(tmp_path / "stage2.pt")
    out = tmp_path / "lidar"
    assert main(["infer", str(ckpt), "--shards", str(shards), "--out-dir", str(out), "--no-progress", "--depth-report",
                 "--noc-source", "lidar", "--noc-noise", "0.0"]) == 0  # fmt: skip
    timing = json.loads((out / "timing.json").read_text())
    assert timing["noc_source"] == "lidar" and timing["noc_noise"] == 0.0
    rep = json.loads((out / "depth_report.json").read_text())
    # the cost volume's NOC equals the lidar targets at the lidar cells; the head's (untrained) does not
    assert rep["noc_source"] == "lidar" and rep["refine_noc_l1"] == 0.0 and rep["head_noc_l1"] > 0.05
    # the GT-box diagnostic (what the refiner receives: tests/test_box_source.py) is recorded; IoU thresholds 0 so that the untrained detector's proposals all count as matched
    reps = {}
    for box in ("predicted", "gt"):
        o = tmp_path / f"lidar_{box}box"
        assert main(["infer", str(ckpt), "--shards", str(shards), "--out-dir", str(o), "--no-progress", "--depth-report",
                     "--match-iou", "0", "--set", "model.refine.iou_threshold=0", "--noc-source", "lidar",
                     "--box-source", box]) == 0  # fmt: skip
        reps[box] = json.loads((o / "depth_report.json").read_text())
        assert reps[box]["box_source"] == box == json.loads((o / "timing.json").read_text())["box_source"]
    assert reps["gt"]["matched"] == reps["predicted"]["matched"] > 0
    assert reps["gt"]["median_abs_err_before_m"] == reps["predicted"]["median_abs_err_before_m"]  # the same prior
