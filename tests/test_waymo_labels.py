"""Waymo labels as the benchmark defines them (issue 16): 2D boxes of the true 3D boxes, the one official
difficulty rule, the dataset's own point counts in the shards and the official GT of `eval waymo --shards`,
and the warning for frames without lidar."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pyarrow.parquet as pq
import pytest
from monojsg.preprocessing.engine import ShardTask, run_task
from monojsg.preprocessing.noc import NEAR_PLANE
from monojsg.preprocessing.waymo import preprocess_waymo
from monojsg.preprocessing.waymo.frame import CameraCalibration, WaymoLabels, frame_objects
from monojsg.preprocessing.waymo.job import SegmentSource
from monojsg.preprocessing.waymo.v2 import CAM, OBJ, TS, col

from monojsg.cli import main
from monojsg.evaluation.waymo import BoxTable, write_box_table
from monojsg.evaluation.waymo.metrics import effective_levels
from monojsg.geometry import KittiObjects, read_kitti_label, write_kitti_label
from monojsg.geometry.waymo import detection_level, kitti_boxes_to_waymo, vehicle_to_camera
from monojsg.schema import FrameRecord, Manifest, ShardEntry, ShardReader
from monojsg.synth.waymo import SyntheticConfig, camera_setup, write_synthetic_segment

SEG = "11004685739714500220_2300_000_2320_000"


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """A synthetic v2 segment (true boxes known) and its shards, 0-point boxes kept."""
    root = tmp_path_factory.mktemp("waymo_labels")
    seg = write_synthetic_segment(root / "v2", "validation", SEG, SyntheticConfig(num_frames=12, seed=7))
    out = root / "shards"
    preprocess_waymo(root / "v2", out, "validation", min_lidar_points=0, progress=False)
    return root, seg, out


def _true_corners(c, size, heading) -> np.ndarray:
    """The 8 corners ``[8, 3]`` of an upright Waymo box, written out by hand (vehicle frame)."""
    l, w, h = size
    ch, sh = math.cos(heading), math.sin(heading)
    out = []
    for dx in (-l / 2, l / 2):
        for dy in (-w / 2, w / 2):
            for dz in (-h / 2, h / 2):
                out.append([c[0] + ch * dx - sh * dy, c[1] + sh * dx + ch * dy, c[2] + dz])
    return np.array(out)


def test_box2d_is_the_image_box_of_the_true_corners(converted):
    _, seg, out = converted
    W, H = SyntheticConfig().image_size
    intrinsic, E = camera_setup(W, H)
    T = vehicle_to_camera(E)
    fu, fv, cu, cv = intrinsic[:4]
    reader = ShardReader(out)
    checked, near_or_truncated, worst = 0, 0, 0.0
    for i in range(len(reader)):
        rec = reader[i]
        ids, types, centres, sizes, headings = seg.boxes[rec.timestamp_micros]
        back, _, _ = kitti_boxes_to_waymo(rec.obj_location, rec.obj_dims_hwl, rec.obj_rotation_y, rec.lidar_to_cam)
        for k in range(rec.num_objects):
            j = int(np.argmin(np.linalg.norm(centres - back[k], axis=1)))
            assert np.linalg.norm(centres[j] - back[k]) < 1e-6
            pc = _true_corners(centres[j], sizes[j], headings[j]) @ T[:3, :3].T + T[:3, 3]
            if (pc[:, 2] < NEAR_PLANE).any():
                continue  # crosses the near plane: cut there (not checked against the corners)
            u, v = fu * pc[:, 0] / pc[:, 2] + cu, fv * pc[:, 1] / pc[:, 2] + cv
            truth = np.clip([u.min(), v.min(), u.max(), v.max()], 0, [W - 1, H - 1, W - 1, H - 1])
            err = float(np.abs(rec.obj_box2d[k] - truth).max())
            worst = max(worst, err)
            assert err <= 1.0, (rec.frame_id, k, rec.obj_box2d[k], truth)
            checked += 1
            near_or_truncated += int(pc[:, 2].min() < 12 or u.min() < 0 or u.max() > W - 1)
    assert checked >= 10 and near_or_truncated >= 2
    assert worst < 1e-6  # the same box, up to rounding


def test_one_difficulty_rule_in_preprocessing_and_evaluation():
    # a human LEVEL_1 with ≤ 5 points stays LEVEL_1 (compute_detection_metrics_main.cc)
    n, human = np.array([3, 3, 3, 6, 0, 5]), np.array([1, 2, 0, 0, 0, 0])
    assert detection_level(n, human).tolist() == [1, 2, 2, 1, 2, 2]
    rng = np.random.default_rng(0)
    n, human = rng.integers(0, 12, 500), rng.integers(0, 3, 500)
    np.testing.assert_array_equal(effective_levels(n, human), detection_level(n, human))
    # the preprocessing labels a frame with the same rule
    W, H = 480, 320
    intrinsic, E = camera_setup(W, H)
    cam = CameraCalibration(1, intrinsic, E, W, H)
    m = 6
    labels = WaymoLabels(
        id=np.array([f"o{i}" for i in range(m)], dtype=object), type=np.ones(m, np.int64),
        center=np.stack([np.linspace(10, 35, m), np.linspace(-4, 4, m), np.full(m, 1.0)], 1),
        size=np.tile([4.5, 2.0, 1.6], (m, 1)), heading=np.zeros(m),
        num_lidar_points=np.array([3, 3, 3, 6, 40, 1]), num_top_lidar_points=np.array([2, 3, 0, 6, 30, 1]),
        difficulty=np.array([1, 2, 0, 0, 0, 1]),
    )
    objects, difficulty, _, idx = frame_objects(labels, cam)
    assert idx.tolist() == list(range(m))
    assert difficulty.tolist() == [1, 2, 2, 1, 1, 1]


def test_shards_keep_the_datasets_point_counts(converted):
    root, _, out = converted
    t = pq.read_table(root / "v2" / "validation" / "lidar_box" / f"{SEG}.parquet")
    key = {(int(a), str(b)): (int(c), int(d)) for a, b, c, d in zip(
        t.column(TS).to_pylist(), t.column(OBJ).to_pylist(),
        t.column(col("lidar_box", "num_lidar_points_in_box")).to_pylist(),
        t.column(col("lidar_box", "num_top_lidar_points_in_box")).to_pylist())}
    truth = _neutral_gt(root)
    reader = ShardReader(out)
    n_zero = n_diff = 0
    for i in range(len(reader)):
        rec = reader[i]
        assert rec.obj_num_lidar_points_in_box.dtype == np.int32
        sel = truth.timestamp_micros == rec.timestamp_micros
        # the shard's objects are the dataset's in-camera boxes, with the dataset's counts
        assert sorted(rec.obj_num_lidar_points_in_box.tolist()) == sorted(truth.num_lidar_points[sel].tolist())
        assert sorted(rec.obj_num_top_lidar_points_in_box.tolist()) == sorted(
            [key[(rec.timestamp_micros, s)][1] for s in _ids_in_camera(root)[rec.timestamp_micros]])
        n_zero += int((rec.obj_num_lidar_points_in_box == 0).sum())
        n_diff += int((rec.obj_num_lidar_points_in_box != rec.obj_num_lidar_points).sum())
        np.testing.assert_array_equal(rec.obj_difficulty, detection_level(rec.obj_num_lidar_points_in_box,
                                                                          _human_levels(root, rec)))
    assert n_diff > 0  # the project's own in-camera count is a different number
    assert n_zero > 0  # --min-lidar-points 0 keeps the 0-point boxes (the evaluation drops them)


def _ids_in_camera(root) -> dict[int, list[str]]:
    """Per frame, the ids of vehicles / pedestrians / cyclists Waymo projects into FRONT."""
    v2 = root / "v2" / "validation"
    p = pq.read_table(v2 / "projected_lidar_box" / f"{SEG}.parquet")
    b = pq.read_table(v2 / "lidar_box" / f"{SEG}.parquet")
    typ = {(int(a), str(o)): int(t) for a, o, t in zip(b.column(TS).to_pylist(), b.column(OBJ).to_pylist(),
                                                        b.column(col("lidar_box", "type")).to_pylist())}
    out: dict[int, list[str]] = {}
    for ts, cam, o in zip(p.column(TS).to_pylist(), p.column(CAM).to_pylist(), p.column(OBJ).to_pylist()):
        if int(cam) == 1 and typ[(int(ts), str(o))] in (1, 2, 4):
            out.setdefault(int(ts), []).append(str(o))
    return out


def _human_levels(root, rec: FrameRecord) -> np.ndarray:
    """The human levels of a shard row's objects, matched to lidar_box by their counts' multiset order."""
    b = pq.read_table(root / "v2" / "validation" / "lidar_box" / f"{SEG}.parquet").to_pylist()
    c = lambda p: col("lidar_box", p)  # noqa: E731
    rows = [r for r in b if r[TS] == rec.timestamp_micros]
    T = rec.lidar_to_cam
    back, _, _ = kitti_boxes_to_waymo(rec.obj_location, rec.obj_dims_hwl, rec.obj_rotation_y, T)
    centres = np.array([[r[c(f"box.center.{a}")] for a in "xyz"] for r in rows])
    return np.array([rows[int(np.argmin(np.linalg.norm(centres - x, axis=1)))][c("difficulty_level.detection")]
                     for x in back], dtype=np.int64)


def _neutral_gt(root, counts: str = "num_lidar_points_in_box", human: bool = True) -> BoxTable:
    """The neutral GT table of the segment's FRONT camera, straight from its lidar_box (true boxes, the
    dataset's own counts and human levels)."""
    c = lambda p: col("lidar_box", p)  # noqa: E731
    b = pq.read_table(root / "v2" / "validation" / "lidar_box" / f"{SEG}.parquet").to_pylist()
    inside = {(ts, o) for ts, ids in _ids_in_camera(root).items() for o in ids}
    rows = [r for r in b if (r[TS], r[OBJ]) in inside]
    return BoxTable.from_arrays(
        segment=[SEG] * len(rows), timestamp_micros=[r[TS] for r in rows], type=np.array([r[c("type")] for r in rows], np.int64),
        center=[[r[c(f"box.center.{a}")] for a in "xyz"] for r in rows],
        size=[[r[c(f"box.size.{a}")] for a in "xyz"] for r in rows], heading=[r[c("box.heading")] for r in rows],
        num_lidar_points=[r[c(counts)] for r in rows],
        difficulty=[r[c("difficulty_level.detection")] if human else 0 for r in rows],
    )


def _predictions(out, res_dir) -> BoxTable:
    """Noisy detections of the shard GT written as `monojsg infer` result files, and the same boxes (as
    read back from the files) in the vehicle frame."""
    rng = np.random.default_rng(3)
    reader = ShardReader(out)
    parts = []
    res_dir.mkdir()
    for i in range(len(reader)):
        rec = reader[i]
        o = rec.objects()
        n = len(o)
        keep = rng.random(n) > 0.15
        o = o[keep]
        m = len(o)
        o.location = o.location + rng.normal(0, 0.15, (m, 3)) * [1, 0.2, 1]
        o.rotation_y = o.rotation_y + rng.normal(0, 0.1, m)
        o.score = rng.uniform(0.05, 0.99, m)
        fp = KittiObjects(cls=np.array(["Car"], dtype=object), truncated=np.zeros(1), occluded=np.zeros(1, np.int64),
                          alpha=np.zeros(1), box2d=np.zeros((1, 4)), dims_hwl=np.array([[1.5, 1.8, 4.2]]),
                          location=np.array([[3.0, 1.6, 25.0 + i]]), rotation_y=np.array([0.3]),
                          score=np.array([0.5]))
        path = res_dir / f"{rec.frame_id.replace('/', '_')}.txt"
        write_kitti_label(path, KittiObjects.concat([o, fp]), with_score=True)
        d = read_kitti_label(path, with_score=True)
        center, size, heading = kitti_boxes_to_waymo(d.location, d.dims_hwl, d.rotation_y, rec.lidar_to_cam)
        types = [{"Car": 1, "Pedestrian": 2, "Cyclist": 4}[str(x)] for x in d.cls]
        parts.append(BoxTable.from_arrays([SEG] * len(d), [rec.timestamp_micros] * len(d), np.array(types, np.int64), center, size,
                                          heading, score=d.score))
    return BoxTable.concat(parts)


def _report(capsys) -> str:
    text = capsys.readouterr().out
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("Waymo "))
    return "\n".join(lines[start:])


@pytest.mark.parametrize("mode", ["3d", "let"])
def test_eval_from_shards_equals_eval_from_the_datasets_own_tables(converted, tmp_path, capsys, mode):
    root, _, out = converted
    pred = _predictions(out, tmp_path / "results")
    if mode == "3d":
        gt = _neutral_gt(root)
    else:  # the LET tool: top-lidar counts, levels from them alone
        gt = _neutral_gt(root, "num_top_lidar_points_in_box", human=False)
    assert (gt.num_lidar_points == 0).any() and (gt.num_lidar_points > 5).any()
    write_box_table(tmp_path / "gt.parquet", gt, "gt")
    write_box_table(tmp_path / "pred.parquet", pred, "pred")
    capsys.readouterr()
    assert main(["eval", "waymo", "--shards", str(out), "--results", str(tmp_path / "results"), "--mode", mode]) == 0
    from_shards = _report(capsys)
    assert main(["eval", "waymo", "--gt", str(tmp_path / "gt.parquet"), "--pred", str(tmp_path / "pred.parquet"),
                 "--mode", mode]) == 0
    from_tables = _report(capsys)
    assert from_shards == from_tables
    assert "0.00    0.00    0.00" not in from_shards.splitlines()[3]  # vehicles were found


def test_old_shard_reads_and_eval_names_the_missing_column(converted, tmp_path, capsys):
    _, _, out = converted
    rec = ShardReader(out)[0]
    rec.obj_num_lidar_points_in_box = rec.obj_num_top_lidar_points_in_box = None
    old = tmp_path / "old"
    old.mkdir()
    import pyarrow as pa

    from monojsg.schema import records_to_table

    table = records_to_table([rec]).drop_columns(["obj_num_lidar_points_in_box", "obj_num_top_lidar_points_in_box"])
    table = table.replace_schema_metadata(pa.schema(table.schema, metadata={b"monojsg.schema_version": b"1"}).metadata)
    pq.write_table(table, old / "validation-00000.parquet")
    from monojsg.schema import sha256_file

    Manifest("waymo", "validation", {}, "test", shards=[ShardEntry(
        "validation-00000.parquet", [rec.frame_id], 1, sha256_file(old / "validation-00000.parquet"))]).write(old)
    back = ShardReader(old)[0]  # an old shard still reads
    assert back.obj_num_lidar_points_in_box is None and back.num_objects == rec.num_objects
    (tmp_path / "r").mkdir()
    assert main(["eval", "waymo", "--shards", str(old), "--results", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "validation-00000.parquet" in err and "obj_num_lidar_points_in_box" in err and "re-run" in err


def test_v1_frame_without_range_images_warns_once_and_is_counted(waymo_sample_root, tmp_path, capsys):
    src = waymo_sample_root / "v1" / "pvps_data_one_frame.tfrecord"
    seg = SegmentSource(fmt="v1", root=str(src.parent), split="training", segment="pvps", source=str(src),
                        camera_name=1, frame_stride=1, returns=(1, 2), margin=0.1, min_lidar_points=1,
                        keep_lidar=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a message on stderr, not a Python warning
        res = run_task(ShardTask("s.parquet", "segment pvps", seg, seg.inputs()), str(tmp_path))
    assert res.failure is None and res.entry is not None and res.entry.num_rows == 1
    assert res.counts["frames_without_lidar"] == 1
    msgs = [m for m in capsys.readouterr().err.splitlines() if "no lidar point" in m]
    assert len(msgs) == 1 and "pvps" in msgs[0] and msgs[0].startswith("warning: ")


def test_no_lidar_warning_is_once_per_segment(capsys):
    from monojsg.preprocessing.waymo.frame import NoLidarFrames

    rec = FrameRecord(dataset="waymo", split="s", frame_id="seg/1", image=b"", image_format="jpeg", image_height=2,
                      image_width=2, P2=np.zeros((3, 4)), lidar_to_cam=np.eye(4), obj_class=np.zeros(0, object),
                      obj_truncated=np.zeros(0), obj_occluded=np.zeros(0, np.int8), obj_alpha=np.zeros(0),
                      obj_box2d=np.zeros((0, 4)), obj_dims_hwl=np.zeros((0, 3)), obj_location=np.zeros((0, 3)),
                      obj_rotation_y=np.zeros(0), obj_num_noc=np.zeros(0, np.int32),
                      obj_num_lidar_points=np.zeros(0, np.int32), obj_mask_rle=[], noc_obj_index=np.zeros(0, np.int16),
                      noc_uv=np.zeros((0, 2), np.float32), noc_xyz=np.zeros((0, 3), np.float32),
                      noc_depth=np.zeros(0, np.float32), lidar_xyz=np.zeros((0, 3), np.float32))
    c = NoLidarFrames("seg")
    for _ in range(3):
        c.observe(rec, 0)
    c.observe(rec, 10)
    assert c.count == 3 and capsys.readouterr().err.count("no lidar point") == 1


def test_eval_refuses_shards_of_another_dataset(tmp_path, capsys):
    from monojsg.testing.shards import write_synthetic_shards

    out = tmp_path / "other"
    write_synthetic_shards(out, num_frames=2)
    (tmp_path / "r").mkdir()
    assert main(["eval", "waymo", "--shards", str(out), "--results", str(tmp_path / "r")]) == 2
    assert "not a Waymo one" in capsys.readouterr().err
