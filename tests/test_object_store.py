"""Datasets and shards in an object store: a real S3-compatible HTTP server (moto, 127.0.0.1).

Inputs (a KITTI tree, Waymo v2 components) are uploaded to the server and read back through
``monojsg.storage``; what comes out must equal what the same inputs give from a local folder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from monojsg import storage
from monojsg.schema import records_to_table


def upload_tree(local: Path, uri: str, parts: tuple[str, ...] | None = None) -> list[str]:
    """Copy every file under ``local`` (or only its sub-folders ``parts``) to ``uri``; returns the keys."""
    keys = []
    roots = [local / p for p in parts] if parts else [local]
    for base in roots:
        for f in sorted(base.rglob("*")):
            if f.is_file():
                rel = f.relative_to(local).as_posix()
                storage.write_bytes(storage.join(uri, rel), f.read_bytes())
                keys.append(rel)
    return keys


@pytest.fixture
def kitti_on_s3(s3_env, kitti_sample_root):
    _, bucket = s3_env
    root = storage.join(bucket, "kitti")
    upload_tree(kitti_sample_root, root, ("training/image_2", "training/calib", "training/label_2", "training/velodyne"))
    storage.write_text(storage.join(root, "ImageSets", "val.txt"), (kitti_sample_root / "ImageSets" / "sample_val.txt").read_text())
    return root


def test_kitti_frames_from_s3_equal_local(kitti_on_s3, kitti_sample_root):
    from monojsg.preprocessing.kitti.pipeline import KittiFrameProcessor, resolve_split

    remote = resolve_split(kitti_on_s3, None)
    local = resolve_split(kitti_sample_root, None)
    assert remote.frame_ids == local.frame_ids and len(remote.frame_ids) == 8
    assert remote.folder == storage.join(kitti_on_s3, "training")
    val = resolve_split(kitti_on_s3, "val")
    assert list(val.frame_ids) == (kitti_sample_root / "ImageSets" / "sample_val.txt").read_text().split()
    for fid in ("000001", "000007"):
        a = records_to_table([KittiFrameProcessor(remote)(fid)])
        b = records_to_table([KittiFrameProcessor(local)(fid)])
        assert a.equals(b)


def test_kitti_missing_file_on_s3_names_the_key(kitti_on_s3):
    from monojsg.preprocessing.kitti.pipeline import KittiFrameProcessor, resolve_split

    from monojsg.geometry import DataFormatError

    storage.delete(storage.join(kitti_on_s3, "training", "calib", "000003.txt"))
    proc = KittiFrameProcessor(resolve_split(kitti_on_s3, None))
    with pytest.raises(DataFormatError, match=r"s3://.*/training/calib/000003\.txt: calibration file not found"):
        proc("000003")


def test_waymo_v2_segment_from_s3_equals_local(s3_env, tmp_path):
    from monojsg.preprocessing.waymo.synthetic import SyntheticConfig, write_synthetic_segment
    from monojsg.preprocessing.waymo.v2 import SegmentReader, list_segments

    _, bucket = s3_env
    write_synthetic_segment(tmp_path / "v2", "training", "segA", SyntheticConfig(seed=5, num_frames=2))
    root = storage.join(bucket, "waymo")
    upload_tree(tmp_path / "v2", root)
    assert list_segments(root, "training") == list_segments(tmp_path / "v2", "training") == ["segA"]
    remote = list(SegmentReader(root, "training", "segA").frames())
    local = list(SegmentReader(tmp_path / "v2", "training", "segA").frames())
    assert len(remote) == len(local) == 2
    for r, loc in zip(remote, local):
        assert r.image == loc.image
        np.testing.assert_array_equal(r.points_vehicle, loc.points_vehicle)
