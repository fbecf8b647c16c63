"""The depth report (``monojsg.diagnostics.refine_eval``) and the batched sparse-geo constraint."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from monojsg.diagnostics.refine_eval import DepthReport, format_depth_report
from monojsg.models.matching import match_proposals

torch.set_num_threads(1)


def _outputs_and_batch():
    # image 0: GT A (box 0..10) at 10 m, GT B (20..30) at 20 m; image 1: GT C (0..10) at 30 m
    batch = {
        "mask": torch.tensor([[True, True], [True, False]]),
        "boxes2d": torch.tensor([[[0.0, 0, 10, 10], [20, 0, 30, 10]], [[0, 0, 10, 10], [0, 0, 0, 0]]]),
        "depth": torch.tensor([[10.0, 20.0], [30.0, 0.0]]),
        "cls_ids": torch.tensor([[0, 2], [0, 0]]),
    }
    # proposals: p0 ≈ A, p1 ≈ B, p2 misses everything (IoU 0), p3 ≈ C in image 1 (not A: other image),
    # p4 a GT-jitter positive (not a detection: left out)
    outputs = {
        "refine_box2d": torch.tensor([[0.0, 0, 10, 9], [21, 0, 30, 10], [50, 50, 60, 60], [0, 0, 10, 10], [0, 0, 10, 10]]),
        "refine_batch_idx": torch.tensor([0, 0, 0, 1, 0]),
        "refine_is_detection": torch.tensor([True, True, True, True, False]),
        "refine_prior_depth": torch.tensor([12.0, 19.0, 5.0, 34.0, 11.0]),
        "refine_depth": torch.tensor([10.5, 19.5, 5.0, 31.0, 10.0]),
        "refine_step": torch.tensor([0.2, 0.2, 0.2, 0.1, 0.2]),
    }
    return outputs, batch


def test_match_proposals_within_the_image():
    out, batch = _outputs_and_batch()
    gi, iou, matched = match_proposals(out["refine_box2d"][:4], out["refine_batch_idx"][:4], batch["boxes2d"], batch["mask"], 0.5)
    assert gi[[0, 1, 3]].tolist() == [0, 1, 0]
    assert matched.tolist() == [True, True, False, True]
    assert iou[0] == pytest.approx(0.9) and iou[1] == pytest.approx(0.9) and iou[3] == pytest.approx(1.0)


def test_depth_report_statistics():
    out, batch = _outputs_and_batch()
    rep = DepthReport(num_candidates=32, class_names=("Car", "Pedestrian", "Cyclist"))
    assert rep.update(out, batch) == 3
    s = rep.summary()
    assert s["detection_proposals"] == 4 and s["matched"] == 3
    before, after = np.array([2.0, 1.0, 4.0]), np.array([0.5, 0.5, 1.0])
    assert s["median_abs_err_before_m"] == pytest.approx(np.median(before))
    assert s["median_abs_err_after_m"] == pytest.approx(np.median(after))
    assert s["mean_abs_err_before_m"] == pytest.approx(before.mean())
    assert s["mean_abs_err_after_m"] == pytest.approx(after.mean())
    assert s["median_rel_change"] == pytest.approx(0.5 / 2.0 - 1.0)
    assert s["frac_improved"] == pytest.approx(1.0)
    # GT offsets in steps: −10, +5 (inside ±16) and −40 (outside) → 2 of 3 inside the grid
    assert s["frac_target_in_grid"] == pytest.approx(2 / 3)
    assert s["per_class"]["Car"]["matched"] == 2 and s["per_class"]["Cyclist"]["matched"] == 1
    assert "matched a GT" in format_depth_report(s)
    # a second batch accumulates
    rep.update(out, batch)
    assert rep.summary()["matched"] == 6


def test_depth_report_needs_refinement_outputs():
    out, batch = _outputs_and_batch()
    del out["refine_depth"]
    with pytest.raises(KeyError, match="refine_depth"):
        DepthReport(32).update(out, batch)
    assert DepthReport(32).summary()["matched"] == 0


def test_sparse_geo_batched_equals_one_by_one():
    """Several proposals at once give the same energies as one at a time (broadcasting of P over D and corners)."""
    from monojsg.models.cost_volume import Proposals, candidate_depths, sparse_box_energy

    P = torch.tensor([[360.77, 0.0, 150.0, 22.43], [0.0, 360.77, 40.0, 0.108], [0.0, 0.0, 1.0, 0.002745884]],
                     dtype=torch.float64)
    n, D = 3, 12
    props = Proposals(
        batch_idx=torch.zeros(n, dtype=torch.long),
        box2d=torch.tensor([[100.0, 30, 160, 60], [10, 20, 50, 50], [200, 35, 230, 55]], dtype=torch.float64),
        centre_uv=torch.tensor([[130.0, 45], [30, 35], [215, 45]], dtype=torch.float64),
        depth=torch.tensor([12.0, 9.0, 25.0], dtype=torch.float64),
        sigma=torch.ones(n, dtype=torch.float64),
        dims=torch.tensor([[1.5, 1.6, 3.9]] * n, dtype=torch.float64),
        ry=torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64),
        cls=torch.zeros(n, dtype=torch.long),
        score=torch.ones(n, dtype=torch.float64),
    )
    z = candidate_depths(props.depth, torch.full((n,), 0.5, dtype=torch.float64), D)
    Pn = P[None].expand(n, 3, 4)
    e = sparse_box_energy(props, z, Pn)
    assert e.shape == (n, D)
    for i in range(n):
        ei = sparse_box_energy(props[i : i + 1], z[i : i + 1], Pn[i : i + 1])
        assert torch.allclose(e[i], ei[0])
