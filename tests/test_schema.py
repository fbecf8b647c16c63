"""Schema v1: records <-> Parquet, version stamping and refusal, RLE, manifest, random access."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from monojsg.schema import (
    COLUMNS,
    SCHEMA_VERSION_KEY,
    FrameRecord,
    Manifest,
    ShardEntry,
    ShardError,
    ShardReader,
    ShardWriter,
    arrow_schema,
    check_schema_version,
    find_manifest,
    mask_to_rle,
    records_to_table,
    rle_area,
    rle_to_mask,
    table_to_records,
    write_shard,
)


def _record(i: int, n_obj: int, n_noc: int, lidar: bool, rng) -> FrameRecord:
    H, W = 6, 8
    masks = [rng.uniform(size=(H, W)) > 0.5 for _ in range(n_obj)]
    return FrameRecord(
        dataset="kitti", split="train", frame_id=f"{i:06d}", image=bytes(rng.integers(0, 255, 50, dtype=np.uint8)),
        image_format="png", image_height=H, image_width=W,
        P2=rng.normal(size=(3, 4)), lidar_to_cam=rng.normal(size=(4, 4)),
        obj_class=np.array(["Car", "DontCare", "Pedestrian"][:n_obj], dtype=object),
        obj_truncated=rng.uniform(size=n_obj), obj_occluded=rng.integers(0, 3, n_obj).astype(np.int8),
        obj_alpha=rng.uniform(size=n_obj), obj_box2d=rng.uniform(size=(n_obj, 4)),
        obj_dims_hwl=rng.uniform(size=(n_obj, 3)), obj_location=rng.uniform(size=(n_obj, 3)),
        obj_rotation_y=rng.uniform(size=n_obj), obj_num_noc=rng.integers(0, 9, n_obj).astype(np.int32),
        obj_num_lidar_points=rng.integers(0, 9, n_obj).astype(np.int32),
        obj_mask_rle=[mask_to_rle(m) for m in masks],
        noc_obj_index=rng.integers(0, max(n_obj, 1), n_noc).astype(np.int16) if n_obj else np.zeros(0, np.int16),
        noc_uv=rng.uniform(size=(n_noc, 2)).astype(np.float32), noc_xyz=rng.uniform(size=(n_noc, 3)).astype(np.float32),
        noc_depth=rng.uniform(size=n_noc).astype(np.float32),
        lidar_xyz=rng.uniform(size=(17, 3)).astype(np.float32) if lidar else None,
    )


def _assert_same(a: FrameRecord, b: FrameRecord) -> None:
    for name in COLUMNS:
        x, y = getattr(a, name), getattr(b, name)
        if name == "obj_mask_rle":
            assert len(x) == len(y) and all(np.array_equal(u, v) for u, v in zip(x, y))
        elif x is None or y is None:
            assert x is None and y is None, name
        elif isinstance(x, np.ndarray):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y).reshape(np.shape(x)), err_msg=name)
        else:
            assert x == y, name


def test_rle_column_major_coco():
    m = np.array([[0, 1], [1, 1]], dtype=bool)  # column-major: 0 1 1 1
    assert mask_to_rle(m).tolist() == [1, 3]
    m = np.array([[1, 0], [0, 0]], dtype=bool)  # starts with a one: a zero-length run of zeros first
    assert mask_to_rle(m).tolist() == [0, 1, 3]
    assert mask_to_rle(np.zeros((3, 2), bool)).tolist() == [6]
    rng = np.random.default_rng(0)
    for _ in range(20):
        m = rng.uniform(size=(7, 5)) > 0.6
        c = mask_to_rle(m)
        assert c.dtype == np.int32 and c.sum() == m.size and rle_area(c) == m.sum()
        np.testing.assert_array_equal(rle_to_mask(c, 7, 5), m)
    with pytest.raises(ValueError, match="sum to"):
        rle_to_mask([1, 2], 3, 3)


def test_round_trip_and_determinism(tmp_path):
    rng = np.random.default_rng(0)
    recs = [_record(i, n, m, lidar, rng) for i, (n, m, lidar) in enumerate([(3, 10, True), (0, 0, False), (2, 4, True)])]
    sha = write_shard(tmp_path / "a.parquet", recs, row_group_frames=2)
    assert sha == write_shard(tmp_path / "b.parquet", recs, row_group_frames=2)
    assert not list(tmp_path.glob("*.tmp"))
    assert pq.ParquetFile(tmp_path / "a.parquet").metadata.num_row_groups == 2
    check_schema_version(tmp_path / "a.parquet")
    back = table_to_records(pq.read_table(tmp_path / "a.parquet"))
    for a, b in zip(recs, back):
        _assert_same(a, b)
    # streamed writer == list writer
    with ShardWriter(tmp_path / "c.parquet", row_group_frames=2) as w:
        for r in recs:
            w.write(r)
        assert w.close() == sha
    # a reader through the manifest, with projection
    Manifest("kitti", "train", {"m": 0.1}, "0", shards=[ShardEntry("a.parquet", [r.frame_id for r in recs], 3, sha)]).write(tmp_path)
    reader = ShardReader(tmp_path)
    assert len(reader) == 3 and reader.frame_ids == ["000000", "000001", "000002"]
    _assert_same(reader.by_frame_id("000002"), recs[2])
    _assert_same(reader[-1], recs[2])
    proj = ShardReader(tmp_path, columns=["obj_class", "noc_uv"])[0]
    assert list(proj.obj_class) == ["Car", "DontCare", "Pedestrian"] and proj.noc_uv.shape == (10, 2)
    with pytest.raises(KeyError):
        reader.by_frame_id("999999")


def test_empty_shard_and_abort(tmp_path):
    sha = write_shard(tmp_path / "e.parquet", [])
    assert len(sha) == 64 and pq.read_table(tmp_path / "e.parquet").num_rows == 0
    with pytest.raises(RuntimeError):
        with ShardWriter(tmp_path / "x.parquet") as w:
            w.write(_record(0, 1, 1, True, np.random.default_rng(0)))
            raise RuntimeError("boom")
    assert not (tmp_path / "x.parquet").exists() and not (tmp_path / "x.parquet.tmp").exists()


def test_flat_nested_lists_are_accepted(tmp_path):
    rng = np.random.default_rng(1)
    rec = _record(0, 2, 5, True, rng)
    table = records_to_table([rec])
    flat = pa.array([rec.noc_uv.reshape(-1)], type=pa.list_(pa.float32()))
    table = table.set_column(table.schema.get_field_index("noc_uv"), "noc_uv", flat)
    out = table_to_records(table)[0]
    np.testing.assert_array_equal(out.noc_uv, rec.noc_uv)


def test_version_refusal(tmp_path):
    rng = np.random.default_rng(2)
    table = records_to_table([_record(0, 1, 1, False, rng)])
    pq.write_table(table.replace_schema_metadata({SCHEMA_VERSION_KEY: b"2"}), tmp_path / "v2.parquet")
    with pytest.raises(ShardError, match=r"v2\.parquet: shard schema version 2 is not supported.*expects 1"):
        check_schema_version(tmp_path / "v2.parquet")
    pq.write_table(table.replace_schema_metadata({}), tmp_path / "none.parquet")
    with pytest.raises(ShardError, match="not a monojsg shard"):
        check_schema_version(tmp_path / "none.parquet")
    (tmp_path / "junk.parquet").write_bytes(b"nope")
    with pytest.raises(ShardError, match="not a readable Parquet"):
        check_schema_version(tmp_path / "junk.parquet")
    assert arrow_schema().metadata[SCHEMA_VERSION_KEY] == b"1"
    m = Manifest("kitti", "train", {}, "0")
    m.write(tmp_path)
    data = json.loads(Path(find_manifest(tmp_path)).read_text())
    data["schema_version"] = 7
    Path(find_manifest(tmp_path)).write_text(json.dumps(data))
    with pytest.raises(ShardError, match="schema version 7 is not supported"):
        Manifest.read(tmp_path)


def test_validate_names_the_frame():
    rec = _record(3, 2, 4, True, np.random.default_rng(3))
    rec.obj_alpha = rec.obj_alpha[:1]
    with pytest.raises(ValueError, match="frame 000003: obj_alpha has 1 entries for 2 objects"):
        rec.validate()


def test_shards_on_s3_byte_identical_and_checked(s3_env, tmp_path):
    """Shards, manifest and reader against a real S3-compatible server (moto on 127.0.0.1)."""
    from monojsg import storage

    _, bucket = s3_env
    rng = np.random.default_rng(5)
    recs = [_record(i, 2, 6, i % 2 == 0, rng) for i in range(5)]
    local_sha = write_shard(tmp_path / "a.parquet", recs, row_group_frames=2)
    uri = storage.join(bucket, "set", "a.parquet")
    with ShardWriter(uri, row_group_frames=2) as w:
        for r in recs:
            w.write(r)
        remote_sha = w.close()
        size = w.num_bytes
    assert remote_sha == local_sha and storage.read_bytes(uri) == (tmp_path / "a.parquet").read_bytes()
    assert size == (tmp_path / "a.parquet").stat().st_size
    entry = ShardEntry("a.parquet", [r.frame_id for r in recs], 5, remote_sha, 3, num_bytes=size)
    Manifest("kitti", "train", {}, "0", shards=[entry]).write(storage.join(bucket, "set"))
    back = Manifest.read(storage.join(bucket, "set"))
    assert back.shards[0].num_bytes == size and back.shard_paths(storage.join(bucket, "set")) == [uri]
    reader = ShardReader(storage.join(bucket, "set"), columns=["obj_class", "noc_uv"])
    assert reader.frame_ids == [r.frame_id for r in recs]
    np.testing.assert_array_equal(reader[3].noc_uv, recs[3].noc_uv)
    check_schema_version(uri)
    # a replaced (truncated) object is refused by its recorded size, naming it
    storage.write_bytes(uri, storage.read_bytes(uri)[:-10])
    with pytest.raises(ShardError, match=r"a\.parquet: .* bytes, the manifest says"):
        ShardReader(storage.join(bucket, "set"))
    # an aborted remote write leaves no object behind
    with pytest.raises(RuntimeError):
        with ShardWriter(storage.join(bucket, "set", "b.parquet"), row_group_frames=1) as w:
            w.write(recs[0])
            w.write(recs[1])
            raise RuntimeError("boom")
    assert storage.stat(storage.join(bucket, "set", "b.parquet")) is None
    with pytest.raises(ShardError, match="manifest not found"):
        Manifest.read(storage.join(bucket, "nothing-here"))
