"""The refinement network learns depth from a perfect geometric cue (monojsg.diagnostics.refine_probe)."""

from __future__ import annotations

import torch

from monojsg.diagnostics.refine_probe import learn_perfect_cue, random_scenes
from monojsg.models.config import RefineConfig

torch.set_num_threads(1)

SMALL = dict(features="geo", num_candidates=16, roi_size=(8, 8), hidden_channels=16, num_conv3d=1)


def test_scenes_have_an_exact_cue():
    """The NOC of the cells inside a car's box, placed at the true pose, project back onto their cells."""
    from monojsg.geometry import bottom_centre, noc_to_camera, project, unproject

    sc = random_scenes(3, torch.Generator().manual_seed(0))
    for i in range(3):
        noc = sc["noc_map"][i].permute(1, 2, 0)  # [Hn, Wn, 3]
        loc = bottom_centre(unproject(sc["centre_uv"][i], sc["depth"][i], sc["P2"][i]), sc["dims"][i])
        uv, _ = project(noc_to_camera(noc, loc, sc["dims"][i], sc["ry"][i]), sc["P2"][i])
        Hn, Wn = noc.shape[:2]
        ys, xs = torch.meshgrid(torch.arange(Hn), torch.arange(Wn), indexing="ij")
        cell = torch.stack([4 * xs + 1.5, 4 * ys + 1.5], -1).float()
        assert (uv - cell).abs().max() < 1e-2


def test_the_step_residual_lets_the_network_learn_a_perfect_cue():
    """With the residual in candidate steps the network halves the prior's median error in 60 steps."""
    r = learn_perfect_cue(RefineConfig(**SMALL, residual_input=True), steps=60, batch=16, train_scenes=64, test_scenes=48)
    assert r["median_rel_change"] < -0.5 and r["frac_improved"] > 0.8


def test_diagnose_refine_net_cli(tmp_path, capsys):
    import json

    from monojsg.cli import main

    out = tmp_path / "net.json"
    args = ["diagnose", "refine-net", "--variant", "paper", "all", "--steps", "3", "--coverage", "0.5", "--batch", "4", "--json", str(out),
            "--set", "num_candidates=8", "--set", "model.refine.roi_size=[6,6]", "--set", "hidden_channels=8"]  # fmt: skip
    assert main(args) == 0
    rows = json.loads(out.read_text())
    assert [r["variant"] for r in rows] == ["paper", "all"] and rows[1]["residual_input"] is True
    assert rows[0]["median_abs_err_before_m"] == rows[1]["median_abs_err_before_m"] > 0  # the same held-out priors
    assert "paper" in capsys.readouterr().out
    assert main(["diagnose", "refine-net", "--set", "no_such_option=1"]) == 2
    assert "model.refine option" in capsys.readouterr().err
