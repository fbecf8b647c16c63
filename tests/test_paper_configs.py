"""The paper configs (KITTI and Waymo, stage 1 and 2) load, build their model and a batch from real shards."""

from __future__ import annotations

import pytest
import torch
from monojsg.train.config import load_config, resolve_config_path
from monojsg.train.data import build_loader
from monojsg.train.distributed import DistInfo

from monojsg.models import build_model
from monojsg.testing.shards import write_synthetic_shards

torch.set_num_threads(1)

#: name → (input size, stage-1 iterations or stage-2 iterations, refine on)
PAPER = {
    "kitti_monojsg": ([384, 1280], 41760, False),  # paper: 1280×384, 90 epochs × 3,712 / batch 8
    "kitti_monojsg_stage2": ([384, 1280], 46400, True),
    "waymo_monojsg": ([640, 960], 98220, False),  # paper: 960×640, 15 epochs × 52,386 / batch 8
    "waymo_monojsg_stage2": ([640, 960], 32740, True),
}


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("paper_shards")
    # KITTI-sized (1242×375) and Waymo-FRONT-sized (1920×1280) frames
    write_synthetic_shards(root / "kitti", 2, frames_per_shard=2, row_group_frames=2, seed=1, width=1242, height=375)
    write_synthetic_shards(root / "waymo", 2, frames_per_shard=2, row_group_frames=2, seed=2, width=1920,
                                   height=1280, dataset="waymo")  # fmt: skip
    return root


@pytest.mark.parametrize("name", sorted(PAPER))
def test_paper_config_builds_the_model_and_a_batch(name, shards):
    size, iters, refine = PAPER[name]
    cfg = load_config(resolve_config_path(name))
    assert cfg.data.loader["input_size"] == size and cfg.data.batch_size == 8 and cfg.train.max_iters == iters
    assert cfg.model.refine.enabled == refine and cfg.model.backbone.name == "dla34"
    assert cfg.data.loader["flip_prob"] == 0.5 and not cfg.data.loader.get("photometric", False)
    if refine:
        assert cfg.model.refine.num_candidates == 32 and cfg.model.refine.sampling == "adaptive"
        assert cfg.model.refine.iou_threshold == 0.5 and cfg.model.init_from and not cfg.model.freeze_detector
        assert cfg.model.refine.residual_input  # issue 19: the network does not read the NOC without it
    else:
        assert cfg.optim.lr == 4e-3  # paper
    model = build_model(cfg.model)  # the configured model, full size
    assert sum(p.numel() for p in model.parameters()) > 15e6
    src = shards / ("waymo" if name.startswith("waymo") else "kitti")
    # one batch at the configured input size, through the training loader (augmentation on)
    cfg.data.train_shards, cfg.data.batch_size, cfg.data.num_workers = str(src), 2, 0
    batch = next(iter(build_loader(cfg, "train", DistInfo())))
    assert tuple(batch["image"].shape) == (2, 3, *size) and batch["mask"].sum() > 0
    # a forward + loss at a reduced resolution (the configured 384×1280 / 640×960 takes seconds per image on a CPU)
    small = [s // 4 // 32 * 32 for s in size]
    cfg.data.loader["input_size"] = small
    batch = next(iter(build_loader(cfg, "train", DistInfo())))
    model.train()
    total, terms = model.loss(model(batch), batch)
    assert torch.isfinite(total) and ("refine" in terms) == refine
