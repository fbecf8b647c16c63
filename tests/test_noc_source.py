"""Controlled NOC quality for the cost volume (model.refine.noc_source / noc_noise / noc_dropout)."""

from __future__ import annotations

import pytest
import torch
from test_refine_model import tiny_cfg

from monojsg.diagnostics.noc_source import NocInput, refinement_noc
from monojsg.diagnostics.test_time import from_config
from monojsg.models import build_model
from monojsg.models.losses import lidar_noc_on_grid, noc_l1
from monojsg.testing.fake_batch import make_fake_batch

torch.set_num_threads(1)


def _batch():
    return make_fake_batch(2, 64, 128, seed=4, lidar_fraction=1.0)


def test_lidar_source_takes_the_lidar_cells_and_the_head_elsewhere():
    batch = _batch()
    pred = torch.full((2, 3, 16, 32), 0.7)  # 64×128 at stride 4
    lidar, cells = lidar_noc_on_grid(batch, (16, 32))
    assert cells.any() and not cells.all()
    noc = refinement_noc(pred, batch, "lidar")
    c = cells.expand_as(noc)
    assert torch.equal(noc[c], batch["noc_map"].float()[c]) and torch.all(noc[~c] == 0.7)
    assert torch.equal(refinement_noc(pred, batch, "predicted"), pred)
    s, n = noc_l1(noc, batch)
    assert float(s) == 0.0 and int(n) == int(cells.sum())
    # on another grid: a mask-normalised resampling, so a constant target stays that constant
    batch2 = dict(batch, noc_map=torch.full_like(batch["noc_map"], 0.25))
    up, ok = lidar_noc_on_grid(batch2, (32, 64))
    assert ok.any() and torch.allclose(up.expand(2, 3, 32, 64)[ok.expand(2, 3, 32, 64)], torch.tensor(0.25))
    with pytest.raises(KeyError, match="lidar NOC"):
        refinement_noc(pred, {"image": batch["image"]}, "lidar")
    with pytest.raises(ValueError, match="noc_source"):
        refinement_noc(pred, batch, "gt")


def test_noise_and_dropout_have_the_asked_size():
    g = torch.Generator().manual_seed(0)
    pred = torch.zeros(1, 3, 200, 200)
    noisy = refinement_noc(pred, {}, "predicted", noise=0.2, generator=g)
    assert noisy.std().item() == pytest.approx(0.2, rel=0.02)
    dropped = refinement_noc(pred, {}, "predicted", dropout=0.3, generator=g)
    share = (dropped != 0).all(1).float().mean().item()
    assert share == pytest.approx(0.3, abs=0.02) and dropped.abs().max() <= 1.0


def test_monojsg_uses_the_lidar_noc_in_the_cost_volume_and_logs_its_quality():
    batch = _batch()
    torch.manual_seed(0)
    cfg = tiny_cfg(top_k=5)
    model = build_model(cfg).eval()
    torch.nn.init.normal_(model.refiner.net.fc[-1].weight, std=0.3)  # a refinement that reads its input
    with torch.no_grad():
        pred = model(batch)
        cfg.refine.noc_source = "lidar"
        model.test_time_inputs = from_config(cfg.refine)  # the diagnostics' input, plugged in as the CLI does
        lid = model(batch)
        cfg.refine.noc_noise = 0.1
        model.test_time_inputs = from_config(cfg.refine)
        noisy = model(batch)
    assert float(pred["refine_noc_l1"][0]) == pytest.approx(float(pred["head_noc_l1"][0]))
    assert float(lid["refine_noc_l1"][0]) == 0.0 and float(lid["head_noc_l1"][0]) > 0
    sm, n = noisy["refine_noc_l1"]
    assert float(sm / n) == pytest.approx(0.1 * (2 / torch.pi) ** 0.5, rel=0.3)  # E|N(0, σ)| = σ·√(2/π)
    assert torch.equal(pred["refine_prior_depth"], lid["refine_prior_depth"])  # the detector did not change
    # the jittered GT proposals (training) sit on the objects, whose lidar cells the cost volume now sees
    model.train()
    outs = []
    for source in ("predicted", "lidar"):
        cfg.refine.noc_source, cfg.refine.noc_noise = source, 0.0
        model.test_time_inputs = from_config(cfg.refine)
        torch.manual_seed(1)
        with torch.no_grad():
            o = model(batch)
        outs.append(o["refine_depth"][~o["refine_is_detection"]])
    assert outs[0].numel() > 0 and (outs[0] - outs[1]).abs().max() > 1e-5
    _, terms = model.loss(model(batch), batch)
    assert {"refine_noc_l1", "head_noc_l1"} <= set(terms)
    cfg2 = tiny_cfg(top_k=5)
    cfg2.refine.noc_source = "stereo"
    with pytest.raises(ValueError, match="noc_source must be one of"):
        from_config(cfg2.refine)
    with pytest.raises(ValueError, match="noc_source"):  # a diagnostic key with no input plugged in is refused
        build_model(cfg2)
    cfg2.refine.noc_source, cfg2.refine.noc_dropout = "predicted", 1.5
    with pytest.raises(ValueError, match="noc_dropout"):
        from_config(cfg2.refine)


def test_from_config_gives_no_input_for_the_method_and_the_asked_ones_in_order():
    cfg = tiny_cfg(top_k=5)
    assert from_config(cfg.refine) == () and cfg.refine.test_time_settings() == {}
    cfg.refine.box_source, cfg.refine.noc_noise = "gt", 0.2
    inputs = from_config(cfg.refine)
    assert [x.name for x in inputs] == ["box=gt", "noc=predicted,noise=0.2,dropout=0"]
    assert inputs[1] == NocInput("predicted", 0.2, 0.0)
    cfg.refine.enabled = False
    assert from_config(cfg.refine) == ()  # the detector alone has no refinement to feed
