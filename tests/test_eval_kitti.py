"""KITTI evaluator: the devkit's rules one at a time, hand-computed AP, GT-vs-GT, files and the CLI.

AP values the devkit gives on small sets follow from its threshold rule: the score thresholds are
the true-positive scores closest to the 41 recall positions, and AP|R40 averages the interpolated
precision at threshold indices 1..40 (index k ↔ recall (k+1)/n). With n ≥ 41 ground truths all
found and no false positive, AP = 100; with exactly 40 it is 97.5.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from monojsg.cli import main as cli_main
from monojsg.evaluation.kitti import evaluate_kitti, evaluate_kitti_dirs
from monojsg.evaluation.kitti.engine import get_thresholds
from monojsg.geometry import DataFormatError, KittiObjects, parse_kitti_label_lines
from monojsg.testing.kitti_eval import synth_dataset, write_dataset


def line(cls="Car", trunc=0.0, occ=0, box=(100.0, 100.0, 200.0, 180.0), loc=(0.0, 1.6, 20.0), ry=0.3, hwl=(1.5, 1.6, 3.9),
         alpha=None, score=None) -> str:
    if alpha is None:
        alpha = ry - math.atan2(loc[0], loc[2])
    s = (f"{cls} {trunc} {occ} {alpha} {box[0]} {box[1]} {box[2]} {box[3]} {hwl[0]} {hwl[1]} {hwl[2]} "
         f"{loc[0]} {loc[1]} {loc[2]} {ry}")
    return s if score is None else f"{s} {score}"


def objs(lines: list[str]) -> KittiObjects:
    return parse_kitti_label_lines(lines, with_score=None)


def one_per_frame(n: int, **kw) -> tuple[dict, dict]:
    """n frames, one easy car each, detected perfectly with descending scores."""
    gt, dt = {}, {}
    for i in range(n):
        gt[f"{i:06d}"] = objs([line(**kw)])
        dt[f"{i:06d}"] = objs([line(score=1.0 - i / (2 * n), **kw)])
    return gt, dt


def ap(res, metric="3d", diff="easy", mode="R40", cls="Car", overlap="strict"):
    return res.value(cls, metric, diff, mode, overlap)


def test_get_thresholds_recall_positions():
    # 40 ground truths, every one a TP: all 40 scores are thresholds; 80 TPs of 80: 41 of them
    s = np.linspace(1, 0.01, 40)
    assert len(get_thresholds(s, 40)) == 40
    t = get_thresholds(np.linspace(1, 0.01, 80), 80)
    assert len(t) == 41 and t[0] == 1.0 and t[-1] == pytest.approx(0.01)
    assert len(get_thresholds(np.linspace(1, 0.5, 20), 40)) == 20
    assert len(get_thresholds(np.zeros(0), 5)) == 0


def test_hand_computed_ap():
    gt, dt = one_per_frame(40)
    res = evaluate_kitti(gt, dt, classes=["Car"])
    # 40 GT: index 40 of the curve stays empty
    assert ap(res) == pytest.approx(97.5) and ap(res, mode="R11") == pytest.approx(10 / 11 * 100)
    gt, dt = one_per_frame(60)
    res = evaluate_kitti(gt, dt, classes=["Car"])
    for metric in ("bbox", "bev", "3d", "aos"):
        for diff in ("easy", "moderate", "hard"):
            assert ap(res, metric, diff) == pytest.approx(100.0)
            assert ap(res, metric, diff, "R11") == pytest.approx(100.0)
    # half of 40 found, no false positive: curve = 1 at indices 0..19
    gt, dt = one_per_frame(40)
    for i in range(20, 40):
        dt[f"{i:06d}"] = KittiObjects.empty()
    res = evaluate_kitti(gt, dt, classes=["Car"])
    assert ap(res) == pytest.approx(19 / 40 * 100) and ap(res, mode="R11") == pytest.approx(5 / 11 * 100)
    # all 40 found + 10 false positives scored above every TP: interpolated precision 40/50 at 0..39
    gt, dt = one_per_frame(40)
    for i in range(10):
        k = f"{i:06d}"
        dt[k] = KittiObjects.concat([dt[k], objs([line(box=(600, 100, 700, 180), loc=(8.0, 1.6, 20.0), score=2.0)])])
    res = evaluate_kitti(gt, dt, classes=["Car"])
    assert ap(res) == pytest.approx(39 * 0.8 / 40 * 100) and ap(res, mode="R11") == pytest.approx(10 * 0.8 / 11 * 100)
    # orientation off by π/2 everywhere: similarity (1 + cos)/2 = 0.5
    gt, dt = one_per_frame(60)
    for k in dt:
        dt[k].alpha = dt[k].alpha + math.pi / 2
    res = evaluate_kitti(gt, dt, classes=["Car"])
    assert ap(res, "aos") == pytest.approx(50.0) and ap(res, "bbox") == pytest.approx(100.0)


def test_difficulty_rules_counts():
    """One rule at a time: height (≤ limit ignored), occlusion, truncation (> limit ignored)."""
    cases = [  # (truncation, occlusion, box height) → counted in (easy, moderate, hard)
        (0.0, 0, 40.0, (0, 1, 1)),
        (0.0, 0, 40.01, (1, 1, 1)),
        (0.0, 0, 25.0, (0, 0, 0)),
        (0.0, 0, 25.01, (0, 1, 1)),
        (0.0, 1, 60.0, (0, 1, 1)),
        (0.0, 2, 60.0, (0, 0, 1)),
        (0.0, 3, 60.0, (0, 0, 0)),
        (0.15, 0, 60.0, (1, 1, 1)),
        (0.16, 0, 60.0, (0, 1, 1)),
        (0.30, 0, 60.0, (0, 1, 1)),
        (0.31, 0, 60.0, (0, 0, 1)),
        (0.50, 0, 60.0, (0, 0, 1)),
        (0.51, 0, 60.0, (0, 0, 0)),
    ]
    for trunc, occ, h, expected in cases:
        gt = {"0": objs([line(trunc=trunc, occ=occ, box=(100.0, 100.0, 200.0, 100.0 + h))])}
        res = evaluate_kitti(gt, {}, classes=["Car"])
        assert tuple(res.num_gt["Car"]) == expected, (trunc, occ, h)


def test_ignored_ground_truth_absorbs_its_detection():
    # 60 easy cars + 20 heavily occluded cars (occ 2: only "hard"), all detected, the occluded ones
    # with the highest scores: for easy they are neither TP nor FP
    gt, dt = one_per_frame(60)
    for i in range(20):
        k = f"{i:06d}"
        extra = dict(occ=2, box=(600.0, 100.0, 700.0, 180.0), loc=(8.0, 1.6, 20.0))
        gt[k] = KittiObjects.concat([gt[k], objs([line(**extra)])])
        dt[k] = KittiObjects.concat([dt[k], objs([line(score=3.0, **extra)])])
    res = evaluate_kitti(gt, dt, classes=["Car"])
    assert ap(res, "3d", "easy") == pytest.approx(100.0)
    assert ap(res, "3d", "hard") == pytest.approx(100.0)
    assert res.num_gt["Car"] == [60, 60, 80]


def test_neighbour_classes():
    gt, dt = one_per_frame(60)
    van = dict(box=(600.0, 100.0, 700.0, 180.0), loc=(8.0, 1.6, 20.0))
    for i in range(20):  # Vans, detected as Car with top scores: ignored for Car
        k = f"{i:06d}"
        gt[k] = KittiObjects.concat([gt[k], objs([line(cls="Van", **van)])])
        dt[k] = KittiObjects.concat([dt[k], objs([line(cls="Car", score=3.0, **van)])])
    assert ap(evaluate_kitti(gt, dt, classes=["Car"])) == pytest.approx(100.0)
    # a Truck is no neighbour of Car: the same detections are false positives
    for i in range(20):
        k = f"{i:06d}"
        gt[k].cls[1] = "Truck"
    assert ap(evaluate_kitti(gt, dt, classes=["Car"])) < 90.0

    ped = dict(box=(100.0, 100.0, 130.0, 180.0), loc=(0.0, 1.6, 15.0), hwl=(1.7, 0.6, 0.8))
    gt, dt = {}, {}
    for i in range(60):
        k = f"{i:06d}"
        gt[k] = objs([line(cls="Pedestrian", **ped)])
        dt[k] = objs([line(cls="Pedestrian", score=1 - i / 200, **ped)])
    sit = dict(box=(400.0, 120.0, 430.0, 180.0), loc=(4.0, 1.6, 15.0), hwl=(1.2, 0.6, 0.8))
    for i in range(20):
        k = f"{i:06d}"
        gt[k] = KittiObjects.concat([gt[k], objs([line(cls="Person_sitting", **sit)])])
        dt[k] = KittiObjects.concat([dt[k], objs([line(cls="Pedestrian", score=3.0, **sit)])])
    res = evaluate_kitti(gt, dt, classes=["Pedestrian", "Cyclist"])
    assert ap(res, cls="Pedestrian") == pytest.approx(100.0)
    # Cyclist has no neighbour class; nothing of it here: AP 0, no crash
    assert ap(res, cls="Cyclist") == 0.0


def test_dontcare_and_small_detections():
    gt, dt = one_per_frame(60)
    for i in range(20):  # 20 top-scored false positives inside DontCare regions
        k = f"{i:06d}"
        gt[k] = KittiObjects.concat([gt[k], objs(["DontCare -1 -1 -10 580 90 720 190 -1 -1 -1 -1000 -1000 -1000 -10"])])
        dt[k] = KittiObjects.concat([dt[k], objs([line(box=(600.0, 100.0, 700.0, 180.0), loc=(8.0, 1.6, 20.0), score=3.0)])])
    res = evaluate_kitti(gt, dt, classes=["Car"])
    assert ap(res, "bbox") == pytest.approx(100.0)
    assert ap(res, "3d") < 90.0 and ap(res, "bev") < 90.0  # the Python port discounts DontCare in 2D only
    res = evaluate_kitti(gt, dt, classes=["Car"], dontcare_all_metrics=True)
    assert ap(res, "3d") == pytest.approx(100.0)

    # detections lower than the minimum height are ignored, never false positives
    gt, dt = one_per_frame(60)
    for i in range(20):
        k = f"{i:06d}"
        small = line(box=(600.0, 100.0, 640.0, 130.0), loc=(8.0, 1.6, 40.0), score=3.0)  # 30 px
        dt[k] = KittiObjects.concat([dt[k], objs([small])])
    res = evaluate_kitti(gt, dt, classes=["Car"])
    assert ap(res, "3d", "easy") == pytest.approx(100.0)  # 30 < 40: ignored for easy
    assert ap(res, "3d", "moderate") < 90.0  # 30 ≥ 25: false positives for moderate


def test_gt_vs_gt_shifted_one_centimetre():
    gt, _ = synth_dataset(500, n_objects=10, seed=7)
    dt = {}
    for k, g in gt.items():
        keep = g[g.cls != "DontCare"]
        d = KittiObjects.concat([keep]) if len(keep) else KittiObjects.empty()
        d.location = d.location + np.array([0.01, 0.0, 0.0])
        d.score = np.random.default_rng(int(k)).uniform(0.1, 1.0, len(d))
        dt[k] = d
    res = evaluate_kitti(gt, dt)
    for cls in res.classes:
        assert min(res.num_gt[cls]) >= 41, res.num_gt
    finite = res.ap[~np.isnan(res.ap)]
    assert finite.size == 3 * 2 * 4 * 3 * 2
    np.testing.assert_allclose(finite, 100.0)


def test_dirs_missing_result_malformed_and_unknown(tmp_path):
    gt_dir, pred_dir = tmp_path / "label_2", tmp_path / "pred"
    gt_dir.mkdir()
    pred_dir.mkdir()
    (gt_dir / "000000.txt").write_text(line() + "\n" + line(cls="Bus", box=(300, 100, 400, 180), loc=(5, 1.6, 20)) + "\n")
    (gt_dir / "000001.txt").write_text(line() + "\n")
    (pred_dir / "000000.txt").write_text(line(score=0.9) + "\n" + line(cls="Lorry", score=0.5) + "\n")
    res = evaluate_kitti_dirs(gt_dir, pred_dir, classes=["Car"])  # 000001 has no result file
    assert res.missing_predictions == 1 and res.num_frames == 2
    assert res.unknown_classes == {"gt": {"Bus": 1}, "dt": {"Lorry": 1}}
    assert "unknown class names in detections: Lorry ×1" in res.headline()
    (tmp_path / "ids.txt").write_text("000000\n\n")
    assert evaluate_kitti_dirs(gt_dir, pred_dir, ids=tmp_path / "ids.txt", classes=["Car"]).num_frames == 1
    (pred_dir / "000001.txt").write_text(line(score=0.9) + "\n" + line() + "\n")  # line 2: no score
    with pytest.raises(DataFormatError) as err:
        evaluate_kitti_dirs(gt_dir, pred_dir)
    assert "000001.txt:2" in str(err.value)
    (pred_dir / "000001.txt").write_text(line(score="high") + "\n")
    with pytest.raises(DataFormatError, match=r"000001.txt:1: non-numeric"):
        evaluate_kitti_dirs(gt_dir, pred_dir)
    with pytest.raises(ValueError, match="cannot evaluate class"):
        evaluate_kitti({}, {}, classes=["Tram"])


def test_cli_report_and_json(tmp_path, capsys):
    gt, dt = synth_dataset(30, seed=3)
    write_dataset(gt, dt, tmp_path / "gt", tmp_path / "pred")
    out = tmp_path / "res" / "kitti.json"
    rc = cli_main(["eval", "kitti", "--gt-dir", str(tmp_path / "gt"), "--pred-dir", str(tmp_path / "pred"), "--json", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    for header in ("Car AP@0.70, 0.70, 0.70:", "Car AP_R40@0.70, 0.50, 0.50:", "Pedestrian AP@0.50, 0.25, 0.25:",
                   "Cyclist AP_R40@0.50, 0.50, 0.50:", "bbox AP:", "bev  AP:", "3d   AP:", "aos  AP:"):
        assert header in text
    assert text.count("AP_R40@") == 6 and text.count(" AP@") == 6
    d = json.loads(out.read_text())
    res = evaluate_kitti_dirs(tmp_path / "gt", tmp_path / "pred")
    assert d["results"]["Car"]["strict"]["R40"]["3d"]["moderate"] == pytest.approx(res.value("Car", "3d", "moderate"))
    assert d["flat"]["Pedestrian_bev_hard_R11_loose"] == pytest.approx(res.value("Pedestrian", "bev", "hard", "R11", "loose"))
    assert d["results"]["Cyclist"]["loose"]["min_overlap"] == {"bbox": 0.5, "bev": 0.25, "3d": 0.25}
    (tmp_path / "pred" / "000003.txt").write_text("Car 0 0 0 1 2 3\n")
    rc = cli_main(["eval", "kitti", "--gt-dir", str(tmp_path / "gt"), "--pred-dir", str(tmp_path / "pred")])
    assert rc == 2 and "000003.txt:1" in capsys.readouterr().err
