"""monojsg preprocess waymo: geometry, range images, v2 reading, the job end to end, bad input."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from monojsg.preprocessing.waymo import (
    SegmentReader,
    WaymoJobError,
    WaymoSegmentError,
    convert_frame,
    preprocess_waymo,
)
from monojsg.preprocessing.waymo.range_image import (
    TOP,
    range_image_to_points,
    select_pixels,
    vehicle_points_to_pixels,
)

from monojsg.geometry import box_corners, noc_to_camera, project, transform_points
from monojsg.geometry.waymo import (
    detection_level,
    kitti_boxes_to_waymo,
    matrix_to_pose_rpy,
    points_in_waymo_boxes,
    pose_rpy_to_matrix,
    rigid_inverse,
    vehicle_to_camera,
    waymo_box_corners,
    waymo_boxes_to_kitti,
)
from monojsg.schema import Manifest, ShardReader, find_manifest
from monojsg.synth.waymo import SyntheticConfig, write_synthetic_segment

SEG_A = "1000000000000000001_0000_000_0020_000"
SEG_B = "1000000000000000002_0000_000_0020_000"


# --- geometry ------------------------------------------------------------------------------------


def _level_extrinsic(t=(1.5, 0.0, 2.0), yaw=0.0):
    E = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    E[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    E[:3, 3] = t
    return E


def test_box_conversion_hand_computed():
    T = vehicle_to_camera(_level_extrinsic())
    # a box 10 m ahead, 2 m to the left, centre 1 m up; l w h = 4 2 1.5
    centre = np.array([[10.0, 2.0, 1.0], [10.0, 2.0, 1.0], [10.0, 2.0, 1.0]])
    size = np.array([[4.0, 2.0, 1.5]] * 3)
    heading = np.array([0.0, math.pi / 2, -math.pi / 2])
    loc, dims, ry = waymo_boxes_to_kitti(centre, size, heading, T)
    # camera 1.5 m forward and 2 m up: X = -(y) = -2, Y = -(z - 2) = 1 (+h/2 = 1.75), Z = 10 - 1.5
    np.testing.assert_allclose(loc, [[-2.0, 1.75, 8.5]] * 3, atol=1e-12)
    np.testing.assert_allclose(dims, [[1.5, 2.0, 4.0]] * 3)
    # facing forward (away from the camera) is ry = -pi/2 in KITTI; facing left (+y_vehicle, -x_cam) is ±pi;
    # facing right is 0
    np.testing.assert_allclose(np.cos(ry - np.array([-math.pi / 2, math.pi, 0.0])), 1.0, atol=1e-12)


def test_box_conversion_yawed_camera_and_round_trip():
    psi = 0.3
    E = _level_extrinsic((1.2, -0.4, 1.9), psi)
    T = vehicle_to_camera(E)
    rng = np.random.default_rng(0)
    centre = rng.uniform([5, -10, 0.5], [40, 10, 1.5], (20, 3))
    size = rng.uniform([0.5, 0.5, 1.0], [5, 2.5, 2.0], (20, 3))
    heading = rng.uniform(-math.pi, math.pi, 20)
    loc, dims, ry = waymo_boxes_to_kitti(centre, size, heading, T)
    # level camera with yaw psi: ry = -(heading - psi) - pi/2
    np.testing.assert_allclose(np.cos(ry - (-(heading - psi) - math.pi / 2)), 1.0, atol=1e-12)
    # the corners agree corner for corner with the KITTI corner convention
    np.testing.assert_allclose(box_corners(loc, dims, ry), transform_points(T, waymo_box_corners(centre, size, heading)),
                               atol=1e-9)
    c2, s2, h2 = kitti_boxes_to_waymo(loc, dims, ry, T)
    np.testing.assert_allclose(c2, centre, atol=1e-9)
    np.testing.assert_allclose(s2, size)
    np.testing.assert_allclose(np.cos(h2 - heading), 1.0, atol=1e-12)
    # points inside a Waymo box are inside the converted KITTI box (NOC within ±1)
    pts = waymo_box_corners(centre, size * 0.99, heading).reshape(-1, 3)
    inside = points_in_waymo_boxes(pts, centre, size, heading)
    assert inside[np.repeat(np.arange(20), 8), np.arange(160)].all()


def test_pose_rpy_round_trip_and_inverse():
    rng = np.random.default_rng(1)
    rpy = np.concatenate([rng.uniform(-0.3, 0.3, (50, 2)), rng.uniform(-3, 3, (50, 1)), rng.uniform(-1e3, 1e3, (50, 3))], 1)
    T = pose_rpy_to_matrix(rpy)
    np.testing.assert_allclose(matrix_to_pose_rpy(T), rpy, atol=1e-9)
    np.testing.assert_allclose(T @ rigid_inverse(T), np.broadcast_to(np.eye(4), T.shape), atol=1e-9)
    # the rotation is Rz(yaw) Ry(pitch) Rx(roll)
    r, p, y = 0.1, -0.2, 0.7
    Rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    Ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    Rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    np.testing.assert_allclose(pose_rpy_to_matrix(np.array([r, p, y, 0, 0, 0]))[:3, :3], Rz @ Ry @ Rx, atol=1e-12)


def test_difficulty_rule():
    # the official rule: a human level is kept (also LEVEL_1 with ≤ 5 points), unlabelled → by the count
    np.testing.assert_array_equal(detection_level([0, 5, 6, 100, 100, 3], [0, 0, 0, 0, 2, 1]), [2, 2, 1, 1, 2, 1])


# --- fixture, range images, v2 reading -------------------------------------------------------------


@pytest.fixture(scope="module")
def v2_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("waymo_v2")
    segs = {
        SEG_A: write_synthetic_segment(root, "training", SEG_A, SyntheticConfig(seed=0), keep_truth=True),
        SEG_B: write_synthetic_segment(root, "training", SEG_B, SyntheticConfig(seed=3, quirks=True), keep_truth=True),
    }
    return root, segs


def test_fixture_schema_matches_v2(v2_root):
    root, _ = v2_root
    lidar = pq.read_schema(root / "training" / "lidar" / f"{SEG_A}.parquet")
    assert lidar.field("key.segment_context_name").type == pa.string()
    assert lidar.field("key.frame_timestamp_micros").type == pa.int64()
    assert lidar.field("key.laser_name").type == pa.int8()
    assert lidar.field("[LiDARComponent].range_image_return1.values").type == pa.list_(pa.float32())
    assert lidar.field("[LiDARComponent].range_image_return1.shape").type == pa.list_(pa.int32(), 3)
    cal = pq.read_schema(root / "training" / "camera_calibration" / f"{SEG_A}.parquet")
    assert cal.field("[CameraCalibrationComponent].extrinsic.transform").type == pa.list_(pa.float64(), 16)
    assert cal.field("[CameraCalibrationComponent].intrinsic.f_u").type == pa.float64()
    box = pq.read_schema(root / "training" / "lidar_box" / f"{SEG_A}.parquet")
    for name in ("box.center.x", "box.size.z", "box.heading", "type", "num_lidar_points_in_box"):
        assert f"[LiDARBoxComponent].{name}" in box.names
    # quirks: string enum keys, an index column, a float32 vehicle pose (as the real files)
    q_img = pq.read_schema(root / "training" / "camera_image" / f"{SEG_B}.parquet")
    assert q_img.names[0] == "index" and q_img.field("key.camera_name").type == pa.string()
    q_pose = pq.read_schema(root / "training" / "vehicle_pose" / f"{SEG_B}.parquet")
    assert q_pose.field("[VehiclePoseComponent].world_from_vehicle.transform").type == pa.list_(pa.float32(), 16)


def _range_image(root, seg, ts, laser, comp="lidar", ret=1):
    t = pq.read_table(root / "training" / comp / f"{seg}.parquet")
    cls = {"lidar": "LiDARComponent", "lidar_pose": "LiDARPoseComponent"}[comp]
    ts_col = t.column("key.frame_timestamp_micros").to_numpy()
    names = t.column("key.laser_name").to_pylist()
    names = [{"TOP": 1, "FRONT": 2, "SIDE_LEFT": 3, "SIDE_RIGHT": 4, "REAR": 5}.get(n, n) for n in names]
    i = next(k for k in range(t.num_rows) if ts_col[k] == ts and int(names[k]) == laser)
    v = np.asarray(t.column(f"[{cls}].range_image_return{ret}.values")[i].as_py(), np.float32)
    return v.reshape(t.column(f"[{cls}].range_image_return{ret}.shape")[i].as_py())


@pytest.mark.parametrize("seg", [SEG_A, SEG_B])
def test_points_range_image_points_round_trip(v2_root, seg):
    root, segs = v2_root
    info = segs[seg]
    ts = int(info.timestamps[1])
    F = SegmentReader(root, "training", seg).vehicle_poses()[ts]
    for laser, calib in info.lasers.items():
        for ret in (1, 2):
            ri = _range_image(root, seg, ts, laser, ret=ret)
            pix_true, pts_true = info.truth[(ts, laser, ret)]
            pix = select_pixels(ri, drop_nlz=False)
            np.testing.assert_array_equal(pix, pix_true)
            pose = _range_image(root, seg, ts, TOP, comp="lidar_pose") if laser == TOP else None
            pts, _ = range_image_to_points(ri, calib, pix, pose, F if laser == TOP else None)
            np.testing.assert_allclose(pts, pts_true, atol=1e-6)
            if laser != TOP:  # point → pixel recovers every pixel (no motion compensation on these)
                rows, cols, _ = vehicle_points_to_pixels(pts, calib, ri.shape[0], ri.shape[1])
                np.testing.assert_array_equal(rows * ri.shape[1] + cols, pix)
        # NLZ pixels are dropped by default
        ri = _range_image(root, seg, ts, laser)
        nlz = info.nlz_pixels[(ts, laser)]
        assert nlz.size and not np.isin(nlz, select_pixels(ri)).any()


def test_top_lidar_pixel_to_point_to_pixel_without_motion(v2_root):
    root, segs = v2_root
    info = segs[SEG_A]
    calib = info.lasers[TOP]
    ts = int(info.timestamps[0])
    ri = _range_image(root, SEG_A, ts, TOP)
    pts, pix = range_image_to_points(ri, calib, select_pixels(ri, drop_nlz=False))  # no pose: the sensor geometry only
    rows, cols, rng = vehicle_points_to_pixels(pts, calib, *ri.shape[:2])
    np.testing.assert_array_equal(rows * ri.shape[1] + cols, pix)
    np.testing.assert_allclose(rng, ri.reshape(-1, 4)[pix, 0], rtol=1e-6)


def test_quirky_files_read_like_plain_ones(tmp_path):
    a = write_synthetic_segment(tmp_path, "training", "plain", SyntheticConfig(seed=5, num_frames=2))
    write_synthetic_segment(tmp_path, "training", "quirky", SyntheticConfig(seed=5, num_frames=2, quirks=True))
    fa = list(SegmentReader(tmp_path, "training", "plain").frames())
    fb = list(SegmentReader(tmp_path, "training", "quirky").frames())
    assert [f.timestamp_micros for f in fa] == [f.timestamp_micros for f in fb] == [int(t) for t in a.timestamps]
    for x, y in zip(fa, fb):
        assert x.image == y.image
        np.testing.assert_array_equal(x.labels.id, y.labels.id)
        ra, rb = convert_frame(x, "training"), convert_frame(y, "training")
        np.testing.assert_array_equal(ra.obj_class, rb.obj_class)
        np.testing.assert_allclose(ra.obj_location, rb.obj_location, atol=1e-3)  # float32 pose: < 1 mm
        # float32 vehicle pose moves TOP points by < 1 mm (world coordinates in the thousands of metres)
        assert abs(ra.noc_obj_index.size - rb.noc_obj_index.size) <= 2


# --- the job end to end ---------------------------------------------------------------------------


def _check_noc(rec, margin=0.1):
    n = rec.num_objects
    idx = rec.noc_obj_index.astype(np.int64)
    assert n and idx.size
    loc, dims, ry = rec.obj_location[idx], rec.obj_dims_hwl[idx], rec.obj_rotation_y[idx]
    p = noc_to_camera(rec.noc_xyz.astype(np.float64), loc, dims, ry)
    uv, _ = project(p, rec.P2)
    err = np.abs(uv - rec.noc_uv).max()
    assert err <= 0.01, err
    np.testing.assert_allclose(p[:, 2], rec.noc_depth, atol=1e-4)
    half = np.stack([dims[:, 2], dims[:, 0], dims[:, 1]], -1) / 2
    assert (np.abs(rec.noc_xyz) <= 1 + (margin / 2) / half + 1e-5).all()
    return err


def test_job_end_to_end_resume_and_workers(v2_root, tmp_path):
    root, segs = v2_root
    out = tmp_path / "out"
    s = preprocess_waymo(root, out, "training", frame_stride=2, progress=False)
    assert s["segments_converted"] == 2 and s["frames"] == 6 and s["segments_skipped"] == 0
    reader = ShardReader(out)
    assert len(reader) == 6
    ts_a = [int(t) for t in segs[SEG_A].timestamps[::2]]
    assert reader.frame_ids[:3] == [f"{SEG_A}/{t}" for t in ts_a]
    worst = 0.0
    for i in range(len(reader)):
        rec = reader[i]
        assert rec.dataset == "waymo" and rec.image_format == "jpeg" and rec.image[:2] == b"\xff\xd8"
        assert rec.image_width == 480 and rec.image_height == 320
        assert rec.timestamp_micros == int(rec.frame_id.split("/")[1])
        assert rec.distortion.shape == (5,) and rec.distortion[0] != 0
        assert set(rec.obj_class) <= {"Car", "Pedestrian", "Cyclist"}
        assert set(rec.obj_source_type) <= {"TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST"}
        assert set(rec.obj_difficulty.tolist()) <= {1, 2}
        assert (rec.obj_box2d[:, 0] >= 0).all() and (rec.obj_box2d[:, 2] <= 479).all()
        worst = max(worst, _check_noc(rec))
        assert rec.lidar_xyz is not None and len(rec.lidar_xyz) >= len(rec.noc_xyz)
    # the first frame's image is the FRONT JPEG of the fixture, byte for byte
    t = pq.read_table(root / "training" / "camera_image" / f"{SEG_A}.parquet")
    rows = [i for i in range(t.num_rows) if t.column("key.camera_name")[i].as_py() == 1
            and t.column("key.frame_timestamp_micros")[i].as_py() == ts_a[0]]
    assert reader[0].image == t.column("[CameraImageComponent].image")[rows[0]].as_py()

    # resume: nothing to redo; a deleted shard is redone identically
    man = Manifest.read(out)
    s2 = preprocess_waymo(root, out, "training", frame_stride=2, resume=True, progress=False)
    assert s2["segments_reused"] == 2 and s2["segments_converted"] == 0
    (out / man.shards[1].file).unlink()
    s3 = preprocess_waymo(root, out, "training", frame_stride=2, resume=True, progress=False)
    assert s3["segments_reused"] == 1 and s3["segments_converted"] == 1
    assert [e.sha256 for e in Manifest.read(out).shards] == [e.sha256 for e in man.shards]

    # two workers give the same bytes
    out2 = tmp_path / "out2"
    preprocess_waymo(root, out2, "training", frame_stride=2, workers=2, progress=False)
    assert [e.sha256 for e in Manifest.read(out2).shards] == [e.sha256 for e in man.shards]


def _copy_root(root: Path, dst: Path) -> Path:
    shutil.copytree(root, dst)
    return dst


def test_missing_component_names_segment_and_component(v2_root, tmp_path):
    root = _copy_root(v2_root[0], tmp_path / "r")
    (root / "training" / "lidar_box" / f"{SEG_B}.parquet").unlink()
    with pytest.raises(WaymoSegmentError, match=f"segment {SEG_B}, component lidar_box.*missing"):
        SegmentReader(root, "training", SEG_B)
    with pytest.raises(WaymoJobError, match=f"{SEG_B}.*lidar_box"):
        preprocess_waymo(root, tmp_path / "o", "training", progress=False)
    s = preprocess_waymo(root, tmp_path / "o2", "training", on_error="skip", progress=False)
    assert s["segments_skipped"] == 1 and s["segments_converted"] == 1
    skipped = json.loads(Path(find_manifest(tmp_path / "o2")).read_text())["skipped"]
    assert skipped[0]["segment"] == SEG_B and skipped[0]["component"] == "lidar_box"
    assert not (tmp_path / "o2" / f"waymo-training-{SEG_B}.parquet").exists()


def test_components_disagreeing_on_frames(v2_root, tmp_path):
    root = _copy_root(v2_root[0], tmp_path / "r")
    p = root / "training" / "vehicle_pose" / f"{SEG_A}.parquet"
    t = pq.read_table(p)
    pq.write_table(t.slice(0, t.num_rows - 1), p)
    with pytest.raises(WaymoJobError, match=f"segment {SEG_A}, component vehicle_pose: components disagree"):
        preprocess_waymo(root, tmp_path / "o", "training", progress=False)
    s = preprocess_waymo(root, tmp_path / "o2", "training", on_error="skip", progress=False)
    man = Manifest.read(tmp_path / "o2")
    assert s["segments_skipped"] == 1 and man.skipped[0]["component"] == "vehicle_pose"
    assert [e.task_key for e in man.shards] == [f"waymo-training-{SEG_B}.parquet"]


def test_missing_column_and_cli_exit_code(v2_root, tmp_path, capsys):
    from monojsg.cli import main

    root = _copy_root(v2_root[0], tmp_path / "r")
    p = root / "training" / "lidar_calibration" / f"{SEG_A}.parquet"
    t = pq.read_table(p)
    pq.write_table(t.drop_columns(["[LiDARCalibrationComponent].extrinsic.transform"]), p)
    rc = main(["preprocess", "waymo", "--root-path", str(root), "--out-dir", str(tmp_path / "o"),
               "--split", "training", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and SEG_A in err and "lidar_calibration" in err and "extrinsic.transform" in err
    rc = main(["preprocess", "waymo", "--root-path", str(root), "--out-dir", str(tmp_path / "o"),
               "--split", "training", "--no-progress", "--on-error", "skip", "--segments", SEG_A + "," + SEG_B,
               "--frame-stride", "3", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["segments_skipped"] == 1 and out["frames"] == 2


def test_without_optional_components_points_are_projected(tmp_path):
    cfg = SyntheticConfig(seed=2, num_frames=2, with_projection=False, with_projected_boxes=False)
    write_synthetic_segment(tmp_path, "validation", "noproj", cfg)
    frames = list(SegmentReader(tmp_path, "validation", "noproj").frames())
    rec = convert_frame(frames[0], "validation")
    _check_noc(rec)
    assert frames[0].visible_ids is None and set(rec.obj_class) >= {"Car", "Pedestrian"}


def test_real_v2_tables_decode(waymo_sample_root):
    from monojsg.preprocessing.waymo.frame import CAMERA_NAMES
    from monojsg.preprocessing.waymo.v2 import enum_values, fixed_values, int_values

    seg = "10023947602400723454_1120_000_1140_000"
    pose = pq.read_table(waymo_sample_root / "v2" / "vehicle_pose" / f"{seg}.parquet")
    ts = int_values(pose.column("key.frame_timestamp_micros"))
    T = fixed_values(pose.column("[VehiclePoseComponent].world_from_vehicle.transform"), 16).reshape(-1, 4, 4)
    assert ts.size == 199 and np.unique(ts).size == 199
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)  # float32 storage
    np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0, 0, 0, 1], (199, 4)))
    hkp = pq.read_table(waymo_sample_root / "v2" / "camera_hkp" / f"{seg}.parquet", columns=["key.camera_name"])
    names = enum_values(hkp.column("key.camera_name"), CAMERA_NAMES)  # stored as strings in this file
    assert set(names.tolist()) <= set(range(1, 6)) and (names == 1).any()


def test_waymo_shards_through_the_loader(v2_root, tmp_path):
    """Waymo shards written by ``preprocess waymo`` stream through the training loader (Waymo preset,
    2 workers); after the resize and the flip every NOC sample still reprojects onto its pixel and the
    heatmap peaks sit at the projected centres."""
    import torch
    from monojsg.datasets import LoaderConfig, TargetBuilder, build_loader

    from monojsg.geometry import gravity_centre
    from monojsg.schema import ShardReader

    root, _ = v2_root
    out = tmp_path / "shards"
    preprocess_waymo(root, out, "training", frame_stride=2, progress=False)
    # the fixture's 480×320 frames are a quarter of real 1920×1280 ones: allow the 2× upscale to 960×640
    cfg = LoaderConfig.waymo(allow_upscale=True)
    reader = ShardReader(out)
    builder = TargetBuilder(cfg)
    for i in range(len(reader)):
        rec = reader[i]
        for flip in (False, True):
            view = builder.augment(rec, flip=flip)
            assert view.image.shape[:2] == tuple(cfg.input_size)
            o, j = view.objects, view.noc_obj_index
            uv, _ = project(noc_to_camera(view.noc_xyz, o.location[j], o.dims_hwl[j], o.rotation_y[j]), view.P2)
            assert np.abs(uv - view.noc_uv).max() < 0.5
            s = builder.targets(view)
            k = int(s["num_objects"])
            b3 = s["boxes3d"][:k].double().numpy()
            uv_c, _ = project(gravity_centre(b3[:, :3], b3[:, 3:6]), s["P2"].double().numpy())
            np.testing.assert_allclose(uv_c, s["center_3d"][:k].numpy(), atol=1e-2)
            hm = s["heatmap"].numpy()
            w_out = hm.shape[-1]
            for kk in range(k):
                y, x = divmod(int(s["indices"][kk]), w_out)
                assert hm[int(s["cls_ids"][kk]), y, x] == 1.0
    loader = build_loader(out, cfg, batch_size=2, num_workers=2, seed=0, drop_last=False)
    seen = []
    for batch in loader:
        assert batch["image"].shape[1:] == (3, *cfg.input_size) and batch["image"].dtype == torch.float32
        seen += list(batch["frame_id"])
    assert sorted(seen) == sorted(reader.frame_ids)


def test_frame_stride_reads_only_the_row_groups_of_the_converted_frames(tmp_path):
    """The reader's own byte counter: with one frame per row group (the layout waymo-open-dataset#841 asks for)
    a stride of 3 reads about a third of the bytes; with one row group per file nothing can be skipped."""
    from monojsg.preprocessing.waymo.v2 import SegmentReader

    read = {}
    for rgf in (1, 0):
        root = tmp_path / f"v2-{rgf}"
        write_synthetic_segment(root, "training", "segR", SyntheticConfig(num_frames=9, row_group_frames=rgf, quirks=True))
        for k in (1, 3):
            r = SegmentReader(root, "training", "segR")
            frames = list(r.frames(k))
            assert len(frames) == (9 + k - 1) // k
            read[rgf, k] = r.bytes_read
    assert read[1, 3] < 0.55 * read[1, 1]
    assert read[0, 3] > 0.9 * read[0, 1]
    s = preprocess_waymo(tmp_path / "v2-1", tmp_path / "o", "training", frame_stride=3, progress=False)
    assert s["input_mb_read"] == round(read[1, 3] / 2**20, 3) and s["input_mb_read_per_frame"] > 0
