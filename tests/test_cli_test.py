"""``monojsg test CONFIG CKPT``: inference over the config's val shards, then the evaluation against the
labels the shards store — the table ``monojsg eval kitti`` prints on the label files, on the real frames."""

from __future__ import annotations

import json
from importlib.resources import files

import numpy as np
import pytest
import torch
import yaml
from monojsg.preprocessing.kitti import preprocess_kitti
from monojsg.train.checkpoint import save_checkpoint
from monojsg.train.config import load_config, to_dict

from monojsg.cli import main
from monojsg.geometry import read_kitti_label, write_kitti_label
from monojsg.models import build_model

#: A small stage-1 model (the test's input size), so that inference takes a second a frame on a CPU.
SMALL = {"model": {"heads": {"head_conv": 32}, "decode": {"score_threshold": 0.0}},
         "data": {"loader": {"input_size": [64, 192]}}}  # fmt: skip


@pytest.fixture(scope="module")
def kitti_run(kitti_sample_root, tmp_path_factory):
    """Val shards of the 5 sample_val frames beside train shards of the other 3, a config naming them
    and a checkpoint of its (untrained) model."""
    base = tmp_path_factory.mktemp("test_cmd")
    for split in ("sample_train", "sample_val"):
        preprocess_kitti(kitti_sample_root, base / "shards" / split, split=split, progress=False, log=lambda m: None)
    cfg_path = base / "small.yaml"
    kitti_yaml = str(files("monojsg") / "configs" / "kitti.yaml")
    cfg_path.write_text(yaml.safe_dump({"_base_": kitti_yaml, **SMALL, "data": {
        **SMALL["data"], "train_shards": str(base / "shards" / "sample_train"),
        "val_shards": str(base / "shards" / "sample_val")}}))  # fmt: skip
    cfg = load_config(cfg_path)
    torch.manual_seed(0)
    model = build_model(cfg.model).eval()
    ckpt = base / "work" / "last.pt"
    ckpt.parent.mkdir()
    save_checkpoint(ckpt, {"iteration": 0, "epoch": 0, "model": model.state_dict(), "config": to_dict(cfg)})
    return base, cfg_path, ckpt


def _table(text: str) -> str:
    """The compact AP table of an evaluation printout (from its title line)."""
    return text[text.index("KITTI AP|R40") :].split("\nwrote")[0].strip()


def test_test_equals_eval_kitti_on_the_label_files(kitti_run, kitti_sample_root, tmp_path, capsys):
    base, cfg_path, ckpt = kitti_run
    assert main(["test", str(cfg_path), str(ckpt), "--no-progress", "--threads", "1"]) == 0
    out = ckpt.parent / "test" / "sample_val"  # the default: CKPT's folder/test/<shards>
    printed = capsys.readouterr().out
    assert "(kitti sample_val, 5 frames, refine off)" in printed and "Car AP_R40@" in printed
    results = sorted(p.stem for p in (out / "results").glob("*.txt"))
    assert results == ["000001", "000002", "000004", "000005", "000006"]
    timing = json.loads((out / "timing.json").read_text())
    assert timing["frames"] == 5 and timing["input_size"] == [64, 192]
    assert (out / "eval.txt").read_text().strip().endswith(_table(printed))

    def eval_kitti(pred_dir) -> tuple[str, dict]:
        js = tmp_path / "eval.json"
        assert main(["eval", "kitti", "--gt-dir", str(kitti_sample_root / "training" / "label_2"), "--pred-dir",
                     str(pred_dir), "--ids", str(kitti_sample_root / "ImageSets" / "sample_val.txt"),
                     "--json", str(js)]) == 0  # fmt: skip
        return capsys.readouterr().out, json.loads(js.read_text())

    text, ref = eval_kitti(out / "results")
    assert _table(text) == _table(printed) and json.loads((out / "metrics.json").read_text())["flat"] == ref["flat"]

    # predictions that score: the labels moved a little; --resume keeps them and evaluates them
    rng = np.random.default_rng(1)
    for p in (out / "results").glob("*.txt"):
        objs = read_kitti_label(kitti_sample_root / "training" / "label_2" / p.name)
        objs = objs[np.asarray([c != "DontCare" for c in objs.cls], bool)]
        objs.location = objs.location + rng.normal(0, 0.3, objs.location.shape)
        objs.score = rng.uniform(0.2, 1.0, len(objs))
        write_kitti_label(p, objs, with_score=True)
    assert main(["test", str(cfg_path), str(ckpt), "--no-progress", "--resume", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "Car AP_R40@" not in printed  # --quiet: the compact table only
    text, ref = eval_kitti(out / "results")
    assert _table(text) == _table(printed)
    flat = json.loads((out / "metrics.json").read_text())["flat"]
    assert flat == ref["flat"] and 0 < flat["Car_3d_moderate_R40_loose"] <= 100


def test_test_split_shards_and_errors(kitti_run, tmp_path, capsys):
    base, cfg_path, ckpt = kitti_run
    # --shards DIR: another shard set than data.val_shards
    assert main(["test", str(cfg_path), str(ckpt), "--shards", str(base / "shards" / "sample_train"), "--out-dir",
                 str(tmp_path / "t"), "--no-progress", "--quiet"]) == 0  # fmt: skip
    assert "(kitti sample_train, 3 frames" in capsys.readouterr().out
    assert sorted(p.stem for p in (tmp_path / "t" / "results").glob("*.txt")) == ["000000", "000003", "000007"]
    assert main(["test", str(cfg_path), str(ckpt), "--shards", str(tmp_path / "nope")]) == 2
    assert "manifest not found" in capsys.readouterr().err
    other = tmp_path / "other.yaml"  # a config whose model the checkpoint does not fit
    other.write_text(yaml.safe_dump({"_base_": str(cfg_path), "model": {"heads": {"head_conv": 16}}}))
    assert main(["test", str(other), str(ckpt), "--no-progress"]) == 2
    assert "does not fit the config's model" in capsys.readouterr().err


@pytest.mark.filterwarnings("ignore:segment pvps_data_one_frame:UserWarning")  # the sample has no range images
def test_test_on_waymo_shards_is_eval_waymo(waymo_sample_root, tmp_path, capsys):
    """The real v1 frame: `test` evaluates with the official-GT path, the table of `eval waymo --shards`."""
    shards = tmp_path / "waymo"
    assert main(["preprocess", "waymo", "--format", "v1", "--root-path", str(waymo_sample_root / "v1"),
                 "--out-dir", str(shards), "--no-progress"]) == 0  # fmt: skip
    cfg_path = tmp_path / "w.yaml"
    cfg_path.write_text(yaml.safe_dump({"_base_": str(files("monojsg") / "configs" / "waymo.yaml"), **SMALL,
                                        "data": {**SMALL["data"], "val_shards": str(shards)}}))  # fmt: skip
    cfg = load_config(cfg_path)
    torch.manual_seed(0)
    ckpt = tmp_path / "last.pt"
    save_checkpoint(ckpt, {"iteration": 0, "epoch": 0, "model": build_model(cfg.model).state_dict(),
                           "config": to_dict(cfg)})  # fmt: skip
    capsys.readouterr()
    assert main(["test", str(cfg_path), str(ckpt), "--no-progress", "--out-dir", str(tmp_path / "t")]) == 0
    printed = capsys.readouterr().out
    results = list((tmp_path / "t" / "results").glob("*.txt"))
    assert len(results) == 1 and "/" not in results[0].stem and "Waymo 3D detection" in printed
    assert main(["eval", "waymo", "--shards", str(shards), "--results", str(tmp_path / "t" / "results"),
                 "--json", str(tmp_path / "ref.json")]) == 0  # fmt: skip
    ref = capsys.readouterr().out
    table = printed[printed.index("read 1 frames") :].split("\nwrote")[0]
    assert table == ref.split("\nwrote")[0].strip() and "8 GT boxes" in table
    assert json.loads((tmp_path / "t" / "metrics.json").read_text()) == json.loads((tmp_path / "ref.json").read_text())
