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
from monojsg.testing.jobs import committed_shards, data_checksums, signal_when_committed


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
    from monojsg.preprocessing.waymo.v2 import SegmentReader, list_segments

    from monojsg.synth.waymo import SyntheticConfig, write_synthetic_segment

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


# --- whole jobs: inputs and shards on the server --------------------------------------------------


def _shard_bytes(out: str) -> dict[str, bytes]:
    from monojsg.schema import Manifest

    m = Manifest.read(out)
    return {e.task_key: storage.read_bytes(storage.join(out, e.file)) for e in m.shards}


def test_preprocess_kitti_s3_to_s3_byte_identical(kitti_on_s3, kitti_sample_root, tmp_path):
    from monojsg.preprocessing.kitti import preprocess_kitti

    from monojsg.schema import Manifest, ShardReader

    out = storage.join(kitti_on_s3.rsplit("/", 1)[0], "shards", "train")
    s = preprocess_kitti(kitti_on_s3, out, frames_per_shard=3, workers=2, progress=False)
    preprocess_kitti(kitti_sample_root, tmp_path / "local", frames_per_shard=3, workers=1, progress=False)
    remote = _shard_bytes(out)
    # the same rows, byte for byte (the footers differ: each records its inputs' mtimes, an upload's and a file's)
    assert s["frames"] == 8 and len(remote) == 3 and data_checksums(out) == data_checksums(tmp_path / "local")
    # nothing but the shards and the manifest under the prefix (no temporary objects, no lease, no journal)
    names = sorted(f.rsplit("/", 1)[1] for f in storage.list_files(out))
    assert names == sorted([e.file for e in Manifest.read(out).shards] + ["manifest-kitti-training.json"])
    assert ShardReader(out).frame_ids == ShardReader(tmp_path / "local").frame_ids


def test_preprocess_waymo_v2_from_s3_equals_local(s3_env, tmp_path):
    from monojsg.preprocessing.waymo.job import preprocess_waymo

    from monojsg.synth.waymo import SyntheticConfig, write_synthetic_segment

    _, bucket = s3_env
    write_synthetic_segment(tmp_path / "v2", "training", "segA", SyntheticConfig(seed=5, num_frames=3))
    root = storage.join(bucket, "waymo")
    upload_tree(tmp_path / "v2", root)
    out = storage.join(bucket, "waymo-shards")
    preprocess_waymo(root, out, "training", workers=1, progress=False)
    preprocess_waymo(tmp_path / "v2", tmp_path / "local", "training", workers=1, progress=False)
    assert len(_shard_bytes(out)) == 1 and data_checksums(out) == data_checksums(tmp_path / "local")


def test_preprocess_kitti_resume_after_sigkill_on_s3(s3_env, kitti_sample_root, tmp_path):
    """A job writing to S3 is SIGKILLed mid-way; --resume reuses the committed shards and ends equal to a clean run."""
    import signal
    import subprocess
    import sys

    from monojsg.preprocessing.kitti import preprocess_kitti

    from monojsg.schema import Manifest

    _, bucket = s3_env
    root = tmp_path / "k"
    ids = [f"{i:06d}" for i in range(24)]
    samples = sorted(p.stem for p in (kitti_sample_root / "training" / "image_2").iterdir())
    for sub, ext in (("image_2", ".png"), ("calib", ".txt"), ("label_2", ".txt"), ("velodyne", ".bin")):
        d = root / "training" / sub
        d.mkdir(parents=True)
        for i, fid in enumerate(ids):
            (d / f"{fid}{ext}").symlink_to(kitti_sample_root / "training" / sub / f"{samples[i % len(samples)]}{ext}")
    out = storage.join(bucket, "killed")
    cmd = [sys.executable, "-m", "monojsg", "preprocess", "kitti", "--root-path", str(root), "--out-dir", out,
           "--frames-per-shard", "2", "--workers", "1", "--no-progress"]
    killed_at, rc, err = signal_when_committed(cmd, out, 2)
    assert killed_at is not None and rc == -signal.SIGKILL, err[-2000:]
    assert committed_shards(out) < 12 and not any(u.endswith(".json") for u in storage.list_files(out))
    res = subprocess.run([*cmd, "--resume", "--json"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    preprocess_kitti(root, tmp_path / "clean", frames_per_shard=2, progress=False)
    assert _shard_bytes(out) == _shard_bytes(str(tmp_path / "clean"))
    m = Manifest.read(out)
    assert m.summary["frames_reused"] >= 2 * killed_at and m.summary["frames"] == 24
    names = sorted(f.rsplit("/", 1)[1] for f in storage.list_files(out))
    assert names == sorted([e.file for e in m.shards] + ["manifest-kitti-training.json"])


def test_report_viz_and_eval_read_s3_shards(s3_env, kitti_sample_root, tmp_path):
    """Downstream commands take the shard URI as they take a folder."""
    from monojsg.preprocessing.kitti import preprocess_kitti

    from monojsg.cli import main as cli_main

    _, bucket = s3_env
    out = storage.join(bucket, "shards")
    preprocess_kitti(kitti_sample_root, out, frames_per_shard=4, progress=False)
    assert cli_main(["report", out, "--out-dir", str(tmp_path / "rep"), "--no-progress"]) == 0
    import pyarrow.parquet as pq

    assert pq.read_table(tmp_path / "rep" / "objects.parquet").num_rows > 0 and (tmp_path / "rep" / "index.html").is_file()
    assert cli_main(["viz", "noc", out, "--frame-id", "000007", "--out-dir", str(tmp_path / "viz")]) == 0
    assert list((tmp_path / "viz").glob("*000007*.png"))
