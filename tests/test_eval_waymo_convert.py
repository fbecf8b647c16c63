"""Waymo evaluation converters (shards + `monojsg infer` result files → vehicle-frame tables) and the
`monojsg eval waymo` / `monojsg bench eval-waymo` commands end to end."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from monojsg.bench.eval_waymo import run_benchmark, synthetic_tables
from monojsg.cli import main
from monojsg.evaluation.waymo import (
    WaymoEvalConfig,
    evaluate_waymo,
    kitti_objects_to_boxes,
    load_shards_and_results,
    read_box_table,
    write_box_table,
)
from monojsg.geometry import KittiObjects, write_kitti_label
from monojsg.geometry.waymo import vehicle_to_camera, waymo_boxes_to_kitti
from monojsg.schema import FrameRecord, Manifest, ShardEntry, write_shard

SEG = "10203656353524179475_7625_000_7645_000"


def front_extrinsic(pitch: float = 0.0, yaw: float = 0.01) -> np.ndarray:
    """A FRONT-camera-like camera → vehicle transform (camera 1.5 m ahead, 2.1 m up)."""
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    R = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = [1.5, -0.02, 2.1]
    return E


def vehicle_boxes(rng, n: int):
    center = np.stack([rng.uniform(8, 60, n), rng.uniform(-8, 8, n), rng.uniform(0.5, 1.2, n)], 1)
    size = np.stack([rng.uniform(3.8, 5, n), rng.uniform(1.7, 2.1, n), rng.uniform(1.4, 1.9, n)], 1)
    heading = rng.uniform(-math.pi, math.pi, n)
    return center, size, heading


def record(frame_id: str, ts: int, T: np.ndarray, center, size, heading, classes, source, npts, diff) -> FrameRecord:
    loc, dims, ry = waymo_boxes_to_kitti(center, size, heading, T)
    n = len(classes)
    return FrameRecord(
        dataset="waymo", split="validation", frame_id=frame_id, image=b"", image_format="jpeg",
        image_height=1280, image_width=1920,
        P2=np.array([[2000.0, 0, 960, 0], [0, 2000, 640, 0], [0, 0, 1, 0]]), lidar_to_cam=T,
        obj_class=np.asarray(classes, dtype=object), obj_truncated=np.zeros(n), obj_occluded=np.zeros(n, np.int8),
        obj_alpha=np.zeros(n), obj_box2d=np.zeros((n, 4)), obj_dims_hwl=dims, obj_location=loc, obj_rotation_y=ry,
        obj_num_noc=np.zeros(n, np.int32), obj_num_lidar_points=np.asarray(npts, np.int32),
        obj_mask_rle=[np.array([1280 * 1920], np.int32)] * n,
        noc_obj_index=np.zeros(0, np.int16), noc_uv=np.zeros((0, 2), np.float32), noc_xyz=np.zeros((0, 3), np.float32),
        noc_depth=np.zeros(0, np.float32), obj_difficulty=np.asarray(diff, np.int8),
        obj_source_type=np.asarray(source, dtype=object), timestamp_micros=ts,
        obj_num_lidar_points_in_box=np.asarray(npts, np.int32), obj_num_top_lidar_points_in_box=np.asarray(npts, np.int32),
    )


@pytest.fixture()
def shard_dir(tmp_path):
    """Two frames of one segment, a level camera and a pitched one, with known vehicle-frame boxes."""
    rng = np.random.default_rng(2)
    recs, truth = [], []
    for k, pitch in enumerate((0.0, 0.03)):
        T = vehicle_to_camera(front_extrinsic(pitch))
        center, size, heading = vehicle_boxes(rng, 4)
        classes = ["Car", "Car", "Pedestrian", "Cyclist"]
        source = ["TYPE_VEHICLE", "TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST"]
        ts = 1550083467346370 + 100000 * k
        recs.append(record(f"{SEG}/{ts}", ts, T, center, size, heading, classes, source, [50, 4, 0, 30], [0, 0, 0, 2]))
        truth.append((ts, T, center, size, heading))
    out = tmp_path / "shards"
    out.mkdir()
    sha = write_shard(out / "validation-00000.parquet", recs)
    Manifest("waymo", "validation", {}, "test",
             shards=[ShardEntry("validation-00000.parquet", [r.frame_id for r in recs], len(recs), sha)]).write(out)
    return out, recs, truth


def test_camera_frame_boxes_map_back_to_the_vehicle_frame(shard_dir):
    _, _, truth = shard_dir
    for _, T, center, size, heading in truth:
        loc, dims, ry = waymo_boxes_to_kitti(center, size, heading, T)
        objs = KittiObjects(cls=np.array(["Car"] * 4, dtype=object), truncated=np.zeros(4), occluded=np.zeros(4, np.int64),
                            alpha=np.zeros(4), box2d=np.zeros((4, 4)), dims_hwl=dims, location=loc, rotation_y=ry,
                            score=np.ones(4))
        c, s, h = kitti_objects_to_boxes(objs, T)
        np.testing.assert_allclose(c, center, atol=1e-9)
        np.testing.assert_allclose(s, size, atol=1e-12)
        dh = np.angle(np.exp(1j * (h - heading)))
        # exact for the level camera and for the pitched one (the inverse solves for the upright heading)
        assert np.abs(dh).max() < 1e-9


def test_shards_and_results_evaluate_to_ap_1(shard_dir, tmp_path):
    out, recs, truth = shard_dir
    res = tmp_path / "results"
    for i, rec in enumerate(recs):
        objs = KittiObjects(cls=rec.obj_class, truncated=np.zeros(4), occluded=np.zeros(4, np.int64), alpha=np.zeros(4),
                            box2d=np.zeros((4, 4)), dims_hwl=rec.obj_dims_hwl, location=rec.obj_location + [0.01, 0, 0],
                            rotation_y=rec.obj_rotation_y, score=np.array([0.9, 0.8, 0.7, 0.6]))
        # the two names `monojsg infer` may produce for a frame id with a '/'
        path = res / f"{rec.frame_id}.txt" if i == 0 else res / f"{rec.frame_id.replace('/', '_')}.txt"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_kitti_label(path, objs, with_score=True)
    gt, pred, summary = load_shards_and_results(out, res)
    assert summary.frames == 2 and summary.gt_boxes == 8 and summary.pred_boxes == 8 and summary.missing_result_files == 0
    assert set(gt.segment) == {SEG} and sorted(set(gt.timestamp_micros)) == [truth[0][0], truth[1][0]]
    np.testing.assert_allclose(gt.center[:4], truth[0][2], atol=1e-9)
    assert gt.type.tolist()[:4] == [1, 1, 2, 4] and gt.num_lidar_points.tolist()[:4] == [50, 4, 0, 30]
    r = evaluate_waymo(gt, pred, WaymoEvalConfig.detection())
    m = r.to_dict()
    assert m["VEHICLE_LEVEL_2"]["AP"] == pytest.approx(1.0, abs=1e-6)
    assert m["VEHICLE_LEVEL_2"]["APH"] == pytest.approx(1.0, abs=1e-3)  # pitched camera: heading off ≤ 2e-3
    assert r.counts["VEHICLE_LEVEL_1"]["num_gt"] == 2  # the 4-point cars are LEVEL_2
    assert r.counts["PEDESTRIAN_LEVEL_2"]["num_gt"] == 0  # 0 lidar points: removed, its prediction an FP
    assert r.counts["CYCLIST_LEVEL_1"]["num_gt"] == 0 and r.counts["CYCLIST_LEVEL_2"]["num_gt"] == 2  # labelled L2

    # the CLI on the shards, and on the tables it saves
    js = tmp_path / "m.json"
    assert main(["eval", "waymo", "--shards", str(out), "--results", str(res), "--json", str(js),
                 "--save-tables", str(tmp_path / "tables")]) == 0
    cli = json.loads(js.read_text())
    assert cli["VEHICLE_LEVEL_2"]["AP"] == pytest.approx(1.0, abs=1e-6)
    assert "VEHICLE_LEVEL_1/RANGE_[0,30)" in cli and "CYCLIST_LEVEL_2/RANGE_[50,+inf)" in cli
    js2 = tmp_path / "m2.json"
    assert main(["eval", "waymo", "--gt", str(tmp_path / "tables/gt.parquet"), "--pred",
                 str(tmp_path / "tables/pred.parquet"), "--json", str(js2), "--vehicle-iou", "0.5"]) == 0
    assert json.loads(js2.read_text())["VEHICLE_LEVEL_2"]["AP"] == pytest.approx(1.0, abs=1e-6)
    js3 = tmp_path / "m3.json"
    assert main(["eval", "waymo", "--gt", str(tmp_path / "tables/gt.parquet"), "--pred",
                 str(tmp_path / "tables/pred.parquet"), "--mode", "let", "--json", str(js3)]) == 0
    let = json.loads(js3.read_text())
    assert set(let["VEHICLE_LEVEL_2"]) == {"AP", "APH", "APL"} and "VEHICLE_LEVEL_1" not in let


def test_missing_result_file_means_no_detections(shard_dir, tmp_path):
    out, _, _ = shard_dir
    (tmp_path / "empty").mkdir()
    gt, pred, summary = load_shards_and_results(out, tmp_path / "empty")
    assert summary.missing_result_files == 2 and len(pred) == 0
    assert evaluate_waymo(gt, pred).to_dict()["VEHICLE_LEVEL_2"]["AP"] == 0.0


def test_cli_errors_name_the_file(tmp_path, capsys):
    assert main(["eval", "waymo", "--gt", str(tmp_path / "nope.parquet"), "--pred", str(tmp_path / "p.parquet")]) == 2
    assert "nope.parquet" in capsys.readouterr().err
    assert main(["eval", "waymo"]) == 2


def test_bench_small_and_synthetic_tables(tmp_path):
    gt, pred = synthetic_tables(200, 10, seed=1)
    assert 1500 < len(gt) < 2500 and len(pred) > len(gt) * 0.8
    write_box_table(tmp_path / "p.parquet", pred, "pred")
    assert len(read_box_table(tmp_path / "p.parquet", "pred")) == len(pred)
    out = run_benchmark(200, 10, "3d", seed=1)
    assert out["frames"] == 200 and out["evaluate_s"] > 0 and 0 < out["metrics"]["VEHICLE_L1_AP"] < 1
    assert main(["bench", "eval-waymo", "--frames", "100", "--mode", "let", "--json", str(tmp_path / "b.json")]) == 0
    assert json.loads((tmp_path / "b.json").read_text())["mode"] == "let"
