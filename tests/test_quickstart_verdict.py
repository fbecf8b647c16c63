"""The quick start's closing verdict (tested on its own: the whole quick start trains for minutes)."""

from __future__ import annotations

import json

from monojsg.cli import main
from monojsg.cli.quickstart import _write_gt_as_predictions, r40_ceiling, verdict


def test_gt_as_predictions_scores_100_and_the_verdict_says_so(tmp_path):
    kitti = tmp_path / "kitti"
    assert main(["synth", "kitti", "--out-dir", str(kitti), "--frames", "4", "--workers", "1",
                 "--val-fraction", "0.5"]) == 0  # fmt: skip
    labels, ids = kitti / "training" / "label_2", kitti / "ImageSets" / "val.txt"
    results = tmp_path / "qs" / "results"
    _write_gt_as_predictions(labels, ids, results / "gt_as_predictions")
    assert main(["eval", "kitti", "--gt-dir", str(labels), "--pred-dir", str(results / "gt_as_predictions"),
                 "--ids", str(ids), "--quiet", "--json", str(results / "eval_gt.json")]) == 0  # fmt: skip
    # a stand-in for the refined results of a barely trained model: nothing detected
    (results / "empty").mkdir()
    assert main(["eval", "kitti", "--gt-dir", str(labels), "--pred-dir", str(results / "empty"), "--ids", str(ids),
                 "--quiet", "--json", str(results / "eval_refined.json")]) == 0  # fmt: skip
    (tmp_path / "qs" / "report").mkdir()
    (tmp_path / "qs" / "report" / "index.html").write_text("<html></html>")
    log = [("1. synthetic KITTI-format scenes", "ok", 1.0), ("3c. report of the supervision", "ok", 2.0),
           ("4. train the proposal detector (stage 1)", "ok", 60.0)]  # fmt: skip
    text = verdict(log, tmp_path / "qs", 63.0, train_iters=300, frames=48)
    lines = text.strip().splitlines()
    assert len(lines) <= 14, text  # a summary, not the evaluation tables
    assert "finished" in lines[0] and "verdict: every stage ran" in lines[-1]
    assert str(tmp_path / "qs" / "report" / "index.html") in text
    ev = json.loads((results / "eval_gt.json").read_text())
    gt_ap, n_gt = ev["flat"]["Car_3d_moderate_R40_strict"], ev["results"]["Car"]["num_gt"]["moderate"]
    assert 0 < n_gt < 41 and gt_ap == r40_ceiling(n_gt)  # the perfect detector, at the devkit's ceiling
    assert f"{gt_ap:6.2f}" in text and "sanity reference" in text and "  0.00" in text
    assert "AP near 0 is expected here: 300 stage-1 iterations on 48 synthetic scenes" in text
    assert "WARNING" not in text and "evaluation path is sound" in text and f"with {n_gt} moderate GT" in text
    assert r40_ceiling(41) == r40_ceiling(500) == 100.0
    bad = verdict([*log, ("7. KITTI evaluation (refined)", "failed (exit 2)", 0.1)], tmp_path / "qs", 1.0, 300, 48)
    assert "FAILED" in bad and bad.strip().endswith("FAILED at 7. KITTI evaluation (refined)")
