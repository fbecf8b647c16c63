"""ONNX export of the whole model (detector + decoding + cost-volume refinement), run in onnxruntime."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from monojsg.train.checkpoint import save_checkpoint
from monojsg.train.config import load_config, to_dict

from monojsg.cli import main
from monojsg.models import build_model
from monojsg.models.roi import roi_align, sample_points
from monojsg.testing.fake_batch import make_fake_batch

torch.set_num_threads(1)

#: a narrow DLA-34 at 64×128 with the crop heading head and a small refinement (seconds on a CPU)
TINY = ["model.heads.head_conv=8", "model.backbone.channels=[8,8,16,16,32,32]", "model.refine.enabled=true",
        "model.heads.heading_roi=true", "model.refine.top_k=8", "model.decode.max_detections=10",
        "model.refine.roi_size=[7,7]", "model.refine.num_candidates=8", "model.refine.hidden_channels=8",
        "model.refine.residual_input=true", "model.decode.score_threshold=0.0",
        "data.loader.input_size=[64,128]"]  # fmt: skip


def test_per_image_sampling_equals_the_per_image_loop():
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(3, 5, 8, 16, generator=g)
    k = 4
    pts = torch.rand(3 * k, 6, 7, 2, generator=g) * torch.tensor([70.0, 40.0]) - 3
    bidx = torch.arange(3).repeat_interleave(k)
    ref = sample_points(feats, pts, bidx, 4)
    assert torch.allclose(sample_points(feats, pts, bidx, 4, per_image=k), ref, atol=1e-6)
    boxes = torch.tensor([[2.0, 3.0, 30.0, 20.0]]).repeat(3 * k, 1) + torch.rand(3 * k, 4, generator=g) * 5
    a = roi_align(feats, boxes, bidx, (5, 5), 4, sampling_ratio=2)
    assert torch.allclose(roi_align(feats, boxes, bidx, (5, 5), 4, sampling_ratio=2, per_image=k), a, atol=1e-6)
    with pytest.raises(ValueError, match="per_image"):
        sample_points(feats, pts[:5], bidx[:5], 4, per_image=k)


def _checkpoint(tmp_path):
    cfg = load_config(None, TINY)
    torch.manual_seed(0)
    model = build_model(cfg.model).eval()
    with torch.no_grad():  # distinct peaks and a refinement that moves the depth (the init's is uniform)
        torch.nn.init.normal_(model.heads.heatmap[-1].weight, std=0.3)
        torch.nn.init.normal_(model.refiner.net.fc[-1].weight, std=0.3)
    path = tmp_path / "last.pt"
    save_checkpoint(path, {"iteration": 0, "epoch": 0, "model": model.state_dict(), "config": to_dict(cfg)})
    return model, cfg, path


def test_onnx_export_matches_pytorch_in_onnxruntime(tmp_path, capsys):
    ort = pytest.importorskip("onnxruntime")
    from monojsg.models.export import OUTPUT_NAMES, outputs_to_kitti

    model, cfg, ckpt = _checkpoint(tmp_path)
    out = tmp_path / "m.onnx"
    assert main(["export", str(ckpt), "--onnx", str(out), "--batch-size", "2", "--check"]) == 0
    assert "same top-K True" in capsys.readouterr().out
    meta = json.loads((tmp_path / "m.onnx.json").read_text())
    assert meta["refine"] and meta["inputs"]["image"] == [2, 3, 64, 128] and meta["outputs"] == list(OUTPUT_NAMES)

    batch = make_fake_batch(2, 64, 128, seed=3, flip=(False, True))  # two frames, one of them mirrored
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    got = dict(zip(OUTPUT_NAMES, sess.run(None, {"image": batch["image"].numpy(), "P2": batch["P2"].float().numpy()})))
    with torch.no_grad():
        outputs = model(batch)
        ref = model.predict(batch, outputs)  # the PyTorch path: MonoJSG.forward + predict
        dec = model.decode(outputs, batch, k=got["score"].shape[1])
    # the same top-K peaks, and the refinement is in the graph (it moved the depth of the top-K)
    assert np.array_equal(got["indices"], dec["indices"].numpy())
    kk = cfg.model.refine.top_k
    assert np.abs(got["depth"][:, :kk] - got["prior_depth"][:, :kk]).min() > 1e-4
    np.testing.assert_allclose(got["prior_depth"], dec["depth"].numpy(), rtol=1e-4)
    assert np.array_equal(got["depth"][:, kk:], got["prior_depth"][:, kk:])
    onnx_objs = outputs_to_kitti(got, batch, cfg.model.classes, cfg.model.decode.score_threshold)
    for a, b in zip(onnx_objs, ref):
        assert len(a) == len(b) > 0
        assert list(a.cls) == list(b.cls)
        np.testing.assert_allclose(a.score, b.score, rtol=1e-3)
        np.testing.assert_allclose(a.box2d, b.box2d, rtol=1e-3, atol=1e-3)
        np.testing.assert_allclose(a.location, b.location, rtol=1e-3, atol=1e-3)
        np.testing.assert_allclose(a.dims_hwl, b.dims_hwl, rtol=1e-3)
        np.testing.assert_allclose(a.rotation_y, b.rotation_y, rtol=1e-3, atol=1e-3)


def test_export_refuses_lidar_noc_bad_sizes_and_missing_files(tmp_path, capsys):
    _, _, ckpt = _checkpoint(tmp_path)
    assert main(["export", str(ckpt), "--onnx", str(tmp_path / "x.onnx"), "--set", "model.refine.noc_source=lidar"]) == 2
    assert "diagnostic" in capsys.readouterr().err
    assert main(["export", str(ckpt), "--onnx", str(tmp_path / "x.onnx"), "--set", "model.refine.box_source=gt"]) == 2
    assert "diagnostic" in capsys.readouterr().err
    assert main(["export", str(ckpt), "--onnx", str(tmp_path / "x.onnx"), "--input-size", "60", "128"]) == 2
    assert "multiples of 32" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "missing.pt"), "--onnx", str(tmp_path / "x.onnx")]) == 2
    assert "missing.pt" in capsys.readouterr().err
