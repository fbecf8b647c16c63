"""The CPU presets beside the paper configs: the paper's model and losses, with a small input, batch,
iteration count and thread count (the minutes they take on 2 cores: README)."""

from __future__ import annotations

import dataclasses

import pytest
from monojsg.train.config import load_config, resolve_config_path

#: preset → (paper config it reduces, input size (H, W))
PRESETS = {"kitti_cpu": ("kitti_monojsg", [128, 416]), "waymo_cpu": ("waymo_monojsg", [192, 288])}


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_cpu_preset_is_the_paper_model_made_small(name):
    paper_name, size = PRESETS[name]
    cfg, paper = load_config(resolve_config_path(name)), load_config(resolve_config_path(paper_name))
    assert cfg.data.loader["input_size"] == size and all(s % 32 == 0 for s in size)
    assert cfg.data.batch_size == 2 and cfg.data.num_workers == 1 and cfg.train.max_iters == 200
    assert cfg.train.threads == 2 and paper.train.threads == 0
    # the paper's classes, backbone, losses and data (shards, depth range, flip); lighter heads only
    assert cfg.model.classes == paper.model.classes and cfg.model.backbone == paper.model.backbone
    assert dataclasses.asdict(cfg.model.loss) == dataclasses.asdict(paper.model.loss)
    assert cfg.data.train_shards == paper.data.train_shards and cfg.data.val_shards == paper.data.val_shards
    for key in ("depth_range", "flip_prob"):
        assert cfg.data.loader[key] == paper.data.loader[key]
    assert not cfg.model.refine.enabled
