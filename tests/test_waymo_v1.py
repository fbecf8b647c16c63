"""Waymo v1 input without TensorFlow: TFRecord framing + CRC32C, the wire-format decoder, the real frame."""

from __future__ import annotations

import json
import os
import shutil
import zlib
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from monojsg.preprocessing.waymo import (
    SegmentReader,
    WaymoJobError,
    decode_frame,
    preprocess_waymo,
)
from monojsg.preprocessing.waymo.protobuf import (
    WireFormatError,
    WireMessage,
    decode_packed_varints,
    encode_varint,
    f_bytes,
    f_double,
    f_doubles_unpacked,
    f_float,
    f_packed_floats,
    f_packed_varints,
    f_varint,
)
from monojsg.preprocessing.waymo.tfrecord import (
    TFRecordError,
    _crc_python,
    crc32c,
    masked_crc32c,
    read_records,
    write_records,
)

from monojsg.schema import Manifest, ShardReader, find_manifest
from monojsg.synth.waymo import SyntheticConfig, write_synthetic_segment

REAL = "v1/pvps_data_one_frame.tfrecord"
REAL_SEGMENT = "1024360143612057520_3580_000_3600_000"


def test_crc32c_vector_and_fast_path():
    assert crc32c(b"123456789") == 0xE3069283
    assert crc32c(b"") == 0
    rng = np.random.default_rng(0)
    for n in (1, 31, 4095, 4096, 70_001, 333_333):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc32c(data) == _crc_python(0xFFFFFFFF, data) ^ 0xFFFFFFFF, n
        assert crc32c(data, lanes=64) == crc32c(data, lanes=0)


def test_tfrecord_round_trip(tmp_path):
    recs = [b"", b"abc", os.urandom(10_000)]
    write_records(tmp_path / "x.tfrecord", recs)
    assert list(read_records(tmp_path / "x.tfrecord")) == recs
    raw = (tmp_path / "x.tfrecord").read_bytes()
    assert raw[8:12] == masked_crc32c(raw[:8]).to_bytes(4, "little")
    (tmp_path / "t.tfrecord").write_bytes(raw[:-3])
    with pytest.raises(TFRecordError, match="record 2: truncated"):
        list(read_records(tmp_path / "t.tfrecord"))


def test_wire_format_decoder():
    inner = f_varint(1, 7) + f_bytes(2, "hi")
    msg = (f_varint(1, 150) + f_varint(2, -5) + f_double(3, 2.5) + f_float(4, -1.25) + f_bytes(5, inner)
           + f_bytes(5, f_varint(1, 8)) + f_doubles_unpacked(6, [1.0, 2.0]) + f_bytes(6, np.array([3.0], "<f8").tobytes())
           + f_packed_floats(7, np.array([0.5, -2.0], np.float32)) + f_packed_varints(8, [1, -1, 300, 2**31 - 1]))
    m = WireMessage(msg)
    assert m.int(1) == 150 and m.int(2) == -5 and m.double(3) == 2.5 and m.float(4) == -1.25
    subs = m.messages(5)
    assert [s.int(1) for s in subs] == [7, 8] and subs[0].string(2) == "hi"
    np.testing.assert_array_equal(m.doubles(6), [1.0, 2.0, 3.0])  # unpacked and packed mixed
    np.testing.assert_array_equal(m.floats(7), [0.5, -2.0])
    np.testing.assert_array_equal(m.varints(8), [1, -1, 300, 2**31 - 1])
    assert m.int(99, default=-3) == -3 and m.message(99) is None
    with pytest.raises(WireFormatError):
        WireMessage(msg[:-1])
    with pytest.raises(WireFormatError, match="expected a varint"):
        m.int(3)
    vals = np.array([0, 1, 127, 128, 16384, -7, 2**40], dtype=np.int64)
    np.testing.assert_array_equal(decode_packed_varints(b"".join(encode_varint(int(v)) for v in vals)), vals)


def _front_projected_boxes(record: bytes) -> dict[str, np.ndarray]:
    f = WireMessage(record)
    cam = next(m for m in f.messages(9) if m.int(1) == 1)
    out = {}
    for lab in cam.messages(2):
        b = lab.message(1)
        cx, cy, w, l = b.double(1), b.double(2), b.double(4), b.double(5)  # length along u, width along v
        out[lab.string(4)[: -len("_FRONT")]] = np.array([cx - l / 2, cy - w / 2, cx + l / 2, cy + w / 2])
    return out


def test_real_v1_frame_converts(waymo_sample_root, tmp_path):
    src = waymo_sample_root / REAL
    (tmp_path / "validation").mkdir()
    shutil.copy(src, tmp_path / "validation" / src.name)
    s = preprocess_waymo(tmp_path, tmp_path / "out", "validation", fmt="v1", progress=False)
    assert s["frames"] == 1 and s["objects"] == {"Car": 5, "Pedestrian": 3}
    rec = ShardReader(tmp_path / "out")[0]
    assert rec.frame_id == f"{REAL_SEGMENT}/1553735853462203" and rec.split == "validation"
    assert (rec.image_width, rec.image_height) == (1920, 1280) and rec.image[:2] == b"\xff\xd8"
    np.testing.assert_allclose(rec.P2[:, :3], [[2044.50836, 0, 949.574645], [0, 2044.50836, 633.242246], [0, 0, 1]],
                               rtol=1e-8)
    np.testing.assert_allclose(rec.distortion[:4], [4.03583639e-02, -3.30016622e-01, 1.04027027e-03, -1.56690208e-03],
                               rtol=1e-6)
    # the FRONT image, byte for byte
    f = WireMessage(next(read_records(src)))
    assert rec.image == next(m.bytes(2) for m in f.messages(4) if m.int(1) == 1)
    # camera-frame boxes: in front, on the ground (~ camera height 2.1 m below the camera), sensible sizes
    assert (rec.obj_location[:, 2] > 5).all()
    near = rec.obj_location[:, 2] < 20  # far boxes sit on the rising street (San Francisco)
    assert near.sum() == 2
    np.testing.assert_allclose(rec.obj_location[near, 1], 2.05, atol=0.1)
    h = rec.obj_dims_hwl[:, 0]
    assert ((h[rec.obj_class == "Pedestrian"] > 1.4) & (h[rec.obj_class == "Pedestrian"] < 2.0)).all()
    # our global-shutter projection of every box matches Waymo's rolling-shutter 2D box within a few pixels
    waymo2d = list(_front_projected_boxes(next(read_records(src))).values())
    for b in rec.obj_box2d:
        assert min(np.abs(b - w).max() for w in waymo2d) < 5.0
    assert set(rec.obj_source_type) == {"TYPE_VEHICLE", "TYPE_PEDESTRIAN"}
    assert rec.noc_obj_index.size == 0  # this sample ships without range images


def test_real_v1_box2d_is_the_image_box_of_the_true_box(waymo_sample_root):
    """obj_box2d is the image box of the true Waymo box, like Waymo's own projected_lidar_labels (issue
    16): on the real frame the 6 boxes beyond 30 m match Waymo's box of the same id within 0.5 px (the
    extent of the KITTI-style box does not); the two near ones (8 m) differ by up to ~4 px there
    (Waymo's boxes model the rolling shutter, ours are global-shutter and distortion-free)."""
    from monojsg.preprocessing.waymo.frame import frame_objects

    record = next(read_records(waymo_sample_root / REAL))
    frame = decode_frame(record)
    objects, _, _, idx = frame_objects(frame.labels, frame.camera, frame.visible_ids)
    waymo2d = _front_projected_boxes(record)
    err = np.array([np.abs(b - waymo2d[str(i)]).max() for b, i in zip(objects.box2d, frame.labels.id[idx])])
    far = objects.location[:, 2] > 30
    assert len(err) == 8 and far.sum() == 6
    assert (err[far] < 0.5).all() and err.max() < 5.0, np.round(err, 2)


def test_corrupt_crc_names_segment_and_component(waymo_sample_root, tmp_path):
    raw = bytearray((waymo_sample_root / REAL).read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / "training").mkdir()
    bad = tmp_path / "training" / f"segment-{REAL_SEGMENT}_with_camera_labels.tfrecord"
    bad.write_bytes(bytes(raw))
    with pytest.raises(TFRecordError, match="record 0: data CRC32C mismatch"):
        list(read_records(bad))
    with pytest.raises(WaymoJobError, match=f"segment {REAL_SEGMENT}, component tfrecord.*CRC32C"):
        preprocess_waymo(tmp_path, tmp_path / "o", "training", fmt="v1", progress=False)
    s = preprocess_waymo(tmp_path, tmp_path / "o2", "training", fmt="v1", on_error="skip", progress=False)
    assert s["segments_skipped"] == 1 and s["frames"] == 0
    sk = json.loads(Path(find_manifest(tmp_path / "o2")).read_text())["skipped"][0]
    assert sk["segment"] == REAL_SEGMENT and sk["component"] == "tfrecord" and Path(sk["file"]) == bad
    assert Manifest.read(tmp_path / "o2").shards == []


# --- a v1 frame with range images, encoded from a v2 fixture: both readers give the same points -----


def _matrix_float(a: np.ndarray) -> bytes:
    return zlib.compress(f_packed_floats(1, a.reshape(-1)) + f_bytes(2, f_varints_unpacked_dims(a.shape)))


def _matrix_int(a: np.ndarray) -> bytes:
    return zlib.compress(f_packed_varints(1, a.reshape(-1).astype(np.int64)) + f_bytes(2, f_varints_unpacked_dims(a.shape)))


def f_varints_unpacked_dims(shape) -> bytes:
    return b"".join(f_varint(1, int(d)) for d in shape)


def _transform(T: np.ndarray) -> bytes:
    return f_doubles_unpacked(1, np.asarray(T, np.float64).reshape(-1))


def _v1_frame_from_v2(root: Path, seg: str, ts: int) -> bytes:
    reader = SegmentReader(root, "training", seg)
    cam = reader.camera_calibration()
    lasers = reader.laser_calibrations()
    F = reader.vehicle_poses()[ts]
    L = reader.labels()[ts]

    def rows(comp, cls, ret):
        t = pq.read_table(root / "training" / comp / f"{seg}.parquet")
        out = {}
        for i in range(t.num_rows):
            if t.column("key.frame_timestamp_micros")[i].as_py() != ts:
                continue
            v = np.asarray(t.column(f"[{cls}].range_image_return{ret}.values")[i].as_py(), np.float32)
            out[int(t.column("key.laser_name")[i].as_py())] = v.reshape(t.column(f"[{cls}].range_image_return{ret}.shape")[i].as_py())
        return out

    ctx = f_bytes(1, seg) + f_bytes(2, f_varint(1, 1) + f_doubles_unpacked(2, cam.intrinsic) + f_bytes(3, _transform(cam.extrinsic))
                                   + f_varint(4, cam.width) + f_varint(5, cam.height))
    for name, c in lasers.items():
        incl = b"" if c.beam_inclinations is None else f_doubles_unpacked(2, c.beam_inclinations)
        ctx += f_bytes(3, f_varint(1, name) + incl + f_double(3, c.inclination_min) + f_double(4, c.inclination_max)
                       + f_bytes(5, _transform(c.extrinsic)))
    msg = f_bytes(1, ctx) + f_varint(2, ts) + f_bytes(3, _transform(F))
    img = pq.read_table(root / "training" / "camera_image" / f"{seg}.parquet")
    k = next(i for i in range(img.num_rows) if img.column("key.frame_timestamp_micros")[i].as_py() == ts
             and img.column("key.camera_name")[i].as_py() == 1)
    msg += f_bytes(4, f_varint(1, 1) + f_bytes(2, img.column("[CameraImageComponent].image")[k].as_py()))
    pose = rows("lidar_pose", "LiDARPoseComponent", 1)
    for name in lasers:
        laser = f_varint(1, name)
        for ret in (1, 2):
            ri = rows("lidar", "LiDARComponent", ret)[name]
            cp = rows("lidar_camera_projection", "LiDARCameraProjectionComponent", ret)[name].astype(np.int32)
            body = f_bytes(2, _matrix_float(ri)) + f_bytes(3, _matrix_int(cp))
            if name == 1 and ret == 1:
                body += f_bytes(4, _matrix_float(pose[1]))
            laser += f_bytes(1 + ret, body)
        msg += f_bytes(5, laser)
    for i in range(len(L)):
        box = b"".join(f_double(n, v) for n, v in zip((1, 2, 3, 5, 4, 6, 7), [*L.center[i], *L.size[i], L.heading[i]]))
        msg += f_bytes(6, f_bytes(1, box) + f_varint(3, int(L.type[i])) + f_bytes(4, str(L.id[i]))
                       + f_varint(7, int(L.num_lidar_points[i])))
    return msg


def test_v1_range_images_match_v2(tmp_path):
    write_synthetic_segment(tmp_path, "training", "segv1", SyntheticConfig(seed=4, num_frames=2))
    ts = int(next(SegmentReader(tmp_path, "training", "segv1").frames()).timestamp_micros)
    v2 = next(SegmentReader(tmp_path, "training", "segv1").frames())
    v1 = tmp_path / "v1" / "segment-segv1_with_camera_labels.tfrecord"
    v1.parent.mkdir()
    write_records(v1, [_v1_frame_from_v2(tmp_path, "segv1", ts)])
    fr = decode_frame(next(read_records(v1)))
    assert fr.frame_id == v2.frame_id and fr.image == v2.image and fr.visible_ids is None
    a = np.unique(np.round(fr.points_vehicle, 9), axis=0)
    b = np.unique(np.round(v2.points_vehicle, 9), axis=0)
    assert a.shape == b.shape and a.shape[0] > 100
    np.testing.assert_allclose(a, b, atol=1e-8)
    np.testing.assert_allclose(fr.labels.size, v2.labels.size)  # width/length field order handled
    s = preprocess_waymo(v1.parent, tmp_path / "o", "training", fmt="v1", progress=False)
    assert s["frames"] == 1 and s["noc_samples"] > 50
    assert ShardReader(tmp_path / "o").frame_ids == [f"segv1/{ts}"]
