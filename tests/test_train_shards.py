"""`monojsg train` end to end on real Parquet shards: loader, validation hook, KITTI metrics, resume."""

from __future__ import annotations

import json

import pytest
import torch

from monojsg.cli import main
from monojsg.testing.shards import write_synthetic_shards

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny_shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("shards")
    write_synthetic_shards(root / "train", 4, frames_per_shard=4, row_group_frames=2, seed=1, width=256, height=78)
    write_synthetic_shards(root / "val", 2, frames_per_shard=2, row_group_frames=2, seed=2, width=256, height=78)
    return root


def _args(tiny_shards, work, *extra):
    return ["train", "synth", "--work-dir", str(work), "--set", f"data.train_shards={tiny_shards / 'train'}",
            f"data.val_shards={tiny_shards / 'val'}", "data.loader.input_size=[64,256]", "data.batch_size=2",
            "data.num_workers=0", "data.val_batch_size=2", "model.heads.head_conv=8",
            "model.backbone.channels=[8,8,16,16,32,32]", "train.log_every=1", "train.progress=false",
            "train.tensorboard=true", "optim.warmup_iters=1", "data.loader.shuffle_row_groups=2",
            "data.loader.shuffle_buffer=4", *extra]  # fmt: skip


def test_cli_train_on_shards_with_validation_and_resume(tiny_shards, tmp_path, capsys):
    work = tmp_path / "run"
    assert main(_args(tiny_shards, work, "train.max_iters=3", "train.ckpt_every=2")) == 0
    out = capsys.readouterr().out
    assert "trained 3 iterations" in out
    log = [json.loads(x) for x in (work / "log.jsonl").read_text().splitlines()]
    train_recs = [r for r in log if "loss" in r]
    assert [r["iter"] for r in train_recs] == [1, 2, 3] and all(r["loss"] == r["loss"] for r in train_recs)
    assert {"loss/heatmap", "loss/depth", "loss/noc", "loss/noc_reproj", "lr", "samples_per_s"} <= set(train_recs[0])
    assert train_recs[0]["loss/noc"] > 0  # the shards carry lidar NOC samples
    val = [r for r in log if any(k.startswith("val/") for k in r)]
    assert val and val[-1]["val/frames"] == 2
    assert "val/Car_bev_moderate_R40_loose" in val[-1]  # Car BEV AP|R40 @ 0.5 from the KITTI evaluator
    vdir = work / "val" / "iter_0000003"
    assert sorted(p.name for p in (vdir / "data").iterdir()) == ["000000.txt", "000001.txt"]
    assert "Car AP_R40@" in (vdir / "report.txt").read_text()
    assert (work / "config.yaml").is_file() and list((work / "tb").iterdir())
    ck = torch.load(work / "last.pt", weights_only=True)
    assert ck["loader"]["position"] == 2 and ck["epoch"] == 1  # 4 frames / batch 2: epoch 1, batch 1
    assert ck["loader"]["canonical_partitions"] == 2 and ck["loader"]["shuffle_buffer"] == 4  # from data.loader (M = 2 x 1 process)
    # continue the same run to 4 iterations
    assert main(_args(tiny_shards, work, "train.max_iters=4", "train.ckpt_every=2") + ["--resume"]) == 0
    log = [json.loads(x) for x in (work / "log.jsonl").read_text().splitlines()]
    assert [r["iter"] for r in log if "loss" in r] == [1, 2, 3, 4]
    assert torch.load(work / "last.pt", weights_only=True)["iteration"] == 4


def test_cli_train_reports_config_errors(tmp_path, capsys):
    assert main(["train", "synth", "--work-dir", str(tmp_path), "--set", "optim.nope=1"]) == 2
    assert "unknown key" in capsys.readouterr().err
    assert main(["train", "synth", "--work-dir", str(tmp_path), "--set", f"data.train_shards={tmp_path / 'none'}",
                 "data.val_shards=null"]) == 2  # fmt: skip
    assert str(tmp_path / "none") in capsys.readouterr().err


def test_cli_train_on_train_and_val_in_one_folder(tiny_shards, tmp_path, capsys):
    """data.train_split / data.val_split pick the splits of a folder that holds both."""
    from monojsg.schema import Manifest

    both = tmp_path / "both"
    both.mkdir()
    for split in ("train", "val"):
        m = Manifest.read(tiny_shards / split)
        for e in m.shards:
            (both / f"{split}-{e.file}").symlink_to(tiny_shards / split / e.file)
            e.file = f"{split}-{e.file}"
        m.split = split
        m.write(both)
    args = [a.replace(str(tiny_shards / "train"), str(both)).replace(str(tiny_shards / "val"), str(both))
            for a in _args(tiny_shards, tmp_path / "run", "train.max_iters=1")]
    assert main(args) != 0
    assert "holds several splits (synthetic/train, synthetic/val)" in capsys.readouterr().err
    assert main(args + ["data.train_split=train", "data.val_split=val"]) == 0
    log = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r for r in log if any(k.startswith("val/") for k in r)][-1]["val/frames"] == 2
