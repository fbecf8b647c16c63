"""``monojsg preprocess kitti`` end to end: the done-when checks on the real frames, bad inputs,
determinism across workers, resume after SIGKILL, the test split and the object/ nesting."""

from __future__ import annotations

import json
import shutil
import signal
import sys
from pathlib import Path

import numpy as np
import pytest
from monojsg.preprocessing.engine import JobError
from monojsg.preprocessing.kitti import inspect_image, preprocess_kitti, resolve_split

from monojsg.cli import main as cli_main
from monojsg.geometry import DataFormatError, noc_to_camera, project
from monojsg.schema import Manifest, ShardReader, rle_to_mask
from monojsg.testing.jobs import committed_shards, folder_keys, shard_contents, signal_when_committed
from monojsg.testing.kitti_tree import repeated_kitti_tree

SAMPLE_IDS = [f"{i:06d}" for i in range(8)]
SUBDIRS = {"image_2": ".png", "calib": ".txt", "label_2": ".txt", "velodyne": ".bin"}


def _replace(path: Path, data: bytes | str) -> None:
    path.unlink()
    path.write_bytes(data) if isinstance(data, bytes) else path.write_text(data)


def _shas(out: Path) -> list[tuple[str, list[str], str]]:
    return shard_contents(out)


@pytest.fixture(scope="module")
def sample_out(kitti_sample_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("kitti_out")
    summary = preprocess_kitti(kitti_sample_root, out, frames_per_shard=3, progress=False)
    return out, summary


def _label_rows(path: Path):
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    return [r[0] for r in rows], np.array([[float(v) for v in r[1:15]] for r in rows]).reshape(-1, 14)


def test_done_when_real_frames(kitti_sample_root, sample_out):
    out, summary = sample_out
    reader = ShardReader(out)
    assert reader.frame_ids == SAMPLE_IDS and summary["frames"] == 8 and summary["skipped"] == 0
    margin = Manifest.read(out).config["box_margin"]
    assert margin == 0.1
    total_noc = 0
    for fid in SAMPLE_IDS:
        r = reader.by_frame_id(fid)
        tr = kitti_sample_root / "training"
        # image bytes untouched, size from the header
        assert r.image == (tr / "image_2" / f"{fid}.png").read_bytes() and r.image_format == "png"
        import cv2

        img = cv2.imread(str(tr / "image_2" / f"{fid}.png"))
        assert (r.image_height, r.image_width) == img.shape[:2]
        # every labelled object present with its fields equal to the label file
        names, vals = _label_rows(tr / "label_2" / f"{fid}.txt")
        assert list(r.obj_class) == names
        np.testing.assert_array_equal(r.obj_truncated, vals[:, 0])
        np.testing.assert_array_equal(r.obj_occluded, vals[:, 1].astype(np.int8))
        np.testing.assert_array_equal(r.obj_alpha, vals[:, 2])
        np.testing.assert_array_equal(r.obj_box2d, vals[:, 3:7])
        np.testing.assert_array_equal(r.obj_dims_hwl, vals[:, 7:10])
        np.testing.assert_array_equal(r.obj_location, vals[:, 10:13])
        np.testing.assert_array_equal(r.obj_rotation_y, vals[:, 13])
        # every NOC sample reprojects onto its noc_uv, its z is noc_depth, and it lies in the enlarged box
        i = r.noc_obj_index.astype(np.int64)
        total_noc += len(i)
        assert len(i) > 0 or fid == "000002" or all(n == "DontCare" for n in names)
        p = noc_to_camera(r.noc_xyz.astype(np.float64), r.obj_location[i], r.obj_dims_hwl[i], r.obj_rotation_y[i])
        uv, _ = project(p, r.P2)
        assert np.abs(uv - r.noc_uv).max(initial=0) < 0.01
        np.testing.assert_allclose(p[:, 2], r.noc_depth, rtol=0, atol=1e-4)
        half = np.stack([r.obj_dims_hwl[i, 2], r.obj_dims_hwl[i, 0], r.obj_dims_hwl[i, 1]], -1) / 2
        assert (np.abs(r.noc_xyz) <= 1 + (margin / 2) / half + 1e-5).all()
        # bookkeeping: counts, masks, DontCare
        np.testing.assert_array_equal(r.obj_num_noc, np.bincount(i, minlength=len(names)))
        assert (r.obj_num_lidar_points >= r.obj_num_noc).all()
        masks = [rle_to_mask(c, r.image_height, r.image_width) for c in r.obj_mask_rle]
        assert len(masks) == len(names)
        col = np.floor(r.noc_uv[:, 0] + 0.5).astype(int)
        row = np.floor(r.noc_uv[:, 1] + 0.5).astype(int)
        for k, (name, m) in enumerate(zip(names, masks)):
            if name == "DontCare":
                assert not m.any() and r.obj_num_noc[k] == 0
            sel = i == k
            assert m[row[sel], col[sel]].all()
        if masks:
            assert (np.sum(masks, 0) <= 1).all()  # disjoint
        # lidar: one z-buffered point per pixel, all in front of the camera and in the image
        luv, _ = project(r.lidar_xyz.astype(np.float64), r.P2)
        pix = np.floor(luv[:, 1] + 0.5).astype(int) * r.image_width + np.floor(luv[:, 0] + 0.5).astype(int)
        assert len(np.unique(pix)) == len(pix) > 10000 and (r.lidar_xyz[:, 2] > 0).all()
    assert total_noc == summary["noc_samples"] > 1000
    assert summary["objects"]["Car"] == 12 and summary["objects"]["DontCare"] == 19


def test_cli_summary_and_object_nesting(kitti_sample_root, tmp_path, capsys, sample_out):
    root = tmp_path / "kitti"
    repeated_kitti_tree(kitti_sample_root, root / "object", 8)
    (root / "object" / "ImageSets").mkdir()
    (root / "object" / "ImageSets" / "val.txt").write_text("000001\n\n000003\n")
    rc = cli_main(["preprocess", "kitti", "--root-path", str(root), "--out-dir", str(tmp_path / "o"), "--split", "val",
                   "--no-progress"])
    text = capsys.readouterr().out
    assert rc == 0 and "kitti val: 2 frames in 1 shards" in text and "NOC samples per object" in text
    assert "frames/s" in text and "objects without NOC" in text
    assert ShardReader(tmp_path / "o").frame_ids == ["000001", "000003"]
    ref = ShardReader(sample_out[0]).by_frame_id("000003")
    got = ShardReader(tmp_path / "o").by_frame_id("000003")
    np.testing.assert_array_equal(got.noc_xyz, ref.noc_xyz)
    with pytest.raises(Exception, match=r"train\.txt: split file for 'train' not found"):
        resolve_split(root, "train")


def test_test_split_is_lidar_free(kitti_sample_root, tmp_path):
    repeated_kitti_tree(kitti_sample_root, tmp_path, 3, folder="testing", parts=("image_2", "calib"))
    s = preprocess_kitti(tmp_path, tmp_path / "out", split="test", progress=False)
    assert s["frames"] == 3 and s["objects"] == {}
    r = ShardReader(tmp_path / "out")[1]
    assert r.split == "test" and r.num_objects == 0 and r.lidar_xyz is None and len(r.noc_uv) == 0
    assert r.image == (kitti_sample_root / "training/image_2/000001.png").read_bytes()


BAD_CASES = {
    # name: (frame id to break, file to write, content, expected message)
    "label_fields": ("000001", "label_2/000001.txt", "Car 0.00 0 1.0\n", r"label_2/000001\.txt:1: expected 15 fields"),
    "label_number": ("000002", "label_2/000002.txt",
                     "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59\n"
                     "Car 0.00 0 -1.58 587.01 17x.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59\n",
                     r"label_2/000002\.txt:2: non-numeric field '17x\.33'"),
    "calib_no_p2": ("000003", "calib/000003.txt", "P0: " + " ".join(["1"] * 12) + "\nR0_rect: 1 0 0 0 1 0 0 0 1\n",
                    r"calib/000003\.txt: missing P2"),
    "velodyne_size": ("000004", "velodyne/000004.bin", b"\0" * 40, r"velodyne/000004\.bin: size 40 bytes is not a multiple of 16"),
    "image_corrupt": ("000005", "image_2/000005.png", None, r"image_2/000005\.png: corrupt PNG"),
    "image_missing": ("000006", "image_2/000006.png", "", r"image_missing\.txt: 1 of 2 ids have no image_2 file "
                                                          r"\(.*image_2; first: 000006\)"),
}
#: Found before any work, from the folder listings (a DataFormatError naming the split file).
UP_FRONT = {"image_missing"}
#: With --on-error skip the job goes on and the frame's own error is recorded.
SKIP_MSG = {"000006": r"image_2/000006\.png: image file not found"}


@pytest.fixture
def bad_tree(kitti_sample_root, tmp_path):
    root = tmp_path / "bad"
    repeated_kitti_tree(kitti_sample_root, root, 8)
    for _fid, rel, content, _ in BAD_CASES.values():
        p = root / "training" / rel
        if content is None:  # a PNG cut in the middle of its data
            _replace(p, (kitti_sample_root / "training" / rel).read_bytes()[:300000])
        elif content == "":
            p.unlink()
        else:
            _replace(p, content)
    return root


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_fails_naming_the_file(bad_tree, tmp_path, case, capsys):
    fid, _, _, msg = BAD_CASES[case]
    split = tmp_path / f"{case}.txt"
    split.write_text(f"000000\n{fid}\n")
    with pytest.raises(DataFormatError if case in UP_FRONT else JobError, match=msg):
        preprocess_kitti(bad_tree, tmp_path / "o", split=str(split), progress=False)
    rc = cli_main(["preprocess", "kitti", "--root-path", str(bad_tree), "--out-dir", str(tmp_path / "o2"),
                   "--split", str(split), "--no-progress"])
    err = capsys.readouterr().err
    assert rc != 0 and err.startswith("error: ") and len(__import__("re").findall(msg, err)) == 1


def test_bad_input_skip_records_and_goes_on(bad_tree, tmp_path):
    split = tmp_path / "all.txt"  # the missing image is not listed by the folder scan: name every frame
    split.write_text("".join(f"{i:06d}\n" for i in range(8)))
    s = preprocess_kitti(bad_tree, tmp_path / "o", split=str(split), on_error="skip", frames_per_shard=3, progress=False)
    m = Manifest.read(tmp_path / "o")
    assert s["skipped"] == 6 and s["frames"] == 2
    assert [x["frame_id"] for x in m.skipped] == [f"{i:06d}" for i in range(1, 7)]
    for x, (fid, rel, _, msg) in zip(m.skipped, sorted(BAD_CASES.values())):
        msg = SKIP_MSG.get(fid, msg)
        assert x["frame_id"] == fid and __import__("re").search(msg, x["reason"]) and x["file"].endswith(rel)
        assert x["shard"].startswith("kitti-all-")
    assert [x["line"] for x in m.skipped][:2] == [1, 2]
    assert ShardReader(tmp_path / "o").frame_ids == ["000000", "000007"]
    # resume keeps everything (skips are part of a shard's record) and changes nothing
    before = _shas(tmp_path / "o")
    s2 = preprocess_kitti(bad_tree, tmp_path / "o", split=str(split), on_error="skip", frames_per_shard=3, progress=False,
                          resume=True)
    assert s2["frames_processed"] == 0 and s2["shards_reused"] == 3 and _shas(tmp_path / "o") == before


def test_deterministic_across_workers(kitti_sample_root, tmp_path, sample_out):
    preprocess_kitti(kitti_sample_root, tmp_path / "w2", frames_per_shard=3, workers=2, progress=False)
    assert _shas(tmp_path / "w2") == _shas(sample_out[0])
    # a config change invalidates resume; a manifest-checked resume redoes a tampered shard only
    s = preprocess_kitti(kitti_sample_root, tmp_path / "w2", frames_per_shard=3, box_margin=0.2, resume=True, progress=False)
    assert s["shards_reused"] == 0
    preprocess_kitti(kitti_sample_root, tmp_path / "w2", frames_per_shard=3, progress=False)
    shard = tmp_path / "w2" / Manifest.read(tmp_path / "w2").shards[1].file
    shard.write_bytes(shard.read_bytes()[:-10])
    s = preprocess_kitti(kitti_sample_root, tmp_path / "w2", frames_per_shard=3, resume=True, progress=False)
    assert s["shards_reused"] == 2 and s["frames_processed"] == 3 and _shas(tmp_path / "w2") == _shas(sample_out[0])


def test_resume_after_sigkill(kitti_sample_root, tmp_path):
    root = tmp_path / "k"
    repeated_kitti_tree(kitti_sample_root, root, 40)
    cmd = [sys.executable, "-m", "monojsg", "preprocess", "kitti", "--root-path", str(root), "--out-dir",
           str(tmp_path / "killed"), "--frames-per-shard", "2", "--no-progress"]
    killed_at, rc, err = signal_when_committed(cmd, tmp_path / "killed", 3)
    assert killed_at is not None and rc == -signal.SIGKILL, err[-2000:]
    assert committed_shards(tmp_path / "killed") < 20  # it really was interrupted
    assert not list((tmp_path / "killed").glob("manifest-*.json"))  # a first run commits only at its end
    rc = cli_main(cmd[3:] + ["--resume", "--json"])
    assert rc == 0
    preprocess_kitti(root, tmp_path / "clean", frames_per_shard=2, progress=False)
    assert _shas(tmp_path / "killed") == _shas(tmp_path / "clean")
    assert folder_keys(tmp_path / "killed") == folder_keys(tmp_path / "clean")
    m = Manifest.read(tmp_path / "killed")
    assert m.summary["frames_reused"] >= 2 * killed_at and m.summary["frames"] == 40


def test_inspect_image_formats(kitti_sample_root):
    png = (kitti_sample_root / "training/image_2/000000.png").read_bytes()
    assert inspect_image(png, "a.png") == ("png", 370, 1224)
    bad = bytearray(png)
    bad[5000] ^= 0xFF
    with pytest.raises(Exception, match="CRC mismatch"):
        inspect_image(bytes(bad), "a.png")
    import cv2

    ok, jpg = cv2.imencode(".jpg", np.zeros((37, 51, 3), np.uint8))
    assert ok and inspect_image(jpg.tobytes(), "a.jpg") == ("jpeg", 37, 51)
    with pytest.raises(Exception, match="no end-of-image"):
        inspect_image(jpg.tobytes()[:-20], "a.jpg")
    with pytest.raises(Exception, match="not a PNG or JPEG"):
        inspect_image(b"GIF89a....", "a.gif")


def test_cleanup_has_no_tmp(sample_out):
    assert not [p for p in sample_out[0].iterdir() if p.suffix == ".tmp"]
    shutil.rmtree(sample_out[0] / "nonexistent", ignore_errors=True)


def test_bench_reports_throughput_and_rss(kitti_sample_root, tmp_path):
    from monojsg.bench.preprocess_kitti import bench_preprocess, format_rows

    rows = bench_preprocess(kitti_sample_root, frames=6, workers=(1,), frames_per_shard=4, work_dir=tmp_path)
    (r,) = rows
    assert r["frames"] == 6 and r["frames_per_s"] > 0 and r["peak_rss_mb"] > 50 and r["shard_mb"] > 1
    assert r["frames_per_worker_cpu_s"] > 0 and "per worker" in format_rows(rows)
    assert not list(tmp_path.iterdir())  # the temporary tree is removed


def test_bad_input_with_worker_processes(bad_tree, tmp_path):
    """The pool path: a bad frame stops the job with the file's name; finished shards stay valid."""
    split = tmp_path / "s.txt"
    split.write_text("000000\n000007\n000003\n")
    with pytest.raises(JobError, match=r"calib/000003\.txt: missing P2"):
        preprocess_kitti(bad_tree, tmp_path / "o", split=str(split), workers=2, frames_per_shard=1, progress=False)
    assert not list((tmp_path / "o").glob("*.tmp")) and not list((tmp_path / "o").glob("manifest-*.json"))
    journal = json.loads(next((tmp_path / "o").glob("*.journal")).read_text())  # the finished shards, for --resume
    assert sorted(e["file"] for e in journal["entries"]) == sorted(p.name for p in (tmp_path / "o").glob("*.parquet"))
    s = preprocess_kitti(bad_tree, tmp_path / "o", split=str(split), workers=2, frames_per_shard=1, progress=False,
                         on_error="skip", resume=True)
    assert s["frames"] == 2 and s["skipped"] == 1


def test_flip_of_real_noc_samples(sample_out):
    """On real samples: mirrored box + flip_noc reprojects with the mirrored P2 onto the mirrored noc_uv."""
    from monojsg.geometry import flip_boxes3d, flip_noc, flip_projection, flip_uv

    r = ShardReader(sample_out[0]).by_frame_id("000007")
    i = r.noc_obj_index.astype(np.int64)
    W = r.image_width
    loc_f, ry_f, _ = flip_boxes3d(r.obj_location, r.obj_rotation_y)
    p = noc_to_camera(flip_noc(r.noc_xyz.astype(np.float64)), loc_f[i], r.obj_dims_hwl[i], ry_f[i])
    uv, _ = project(p, flip_projection(r.P2, W))
    assert len(i) > 100 and np.abs(uv - flip_uv(r.noc_uv.astype(np.float64), W)).max() < 0.01


def _empty_tree(root: Path, ids: list[str]) -> None:
    """A KITTI tree whose files exist but are empty (enough for the checks made before any work)."""
    for sub, ext in SUBDIRS.items():
        (root / "training" / sub).mkdir(parents=True, exist_ok=True)
        for fid in ids:
            (root / "training" / sub / f"{fid}{ext}").touch()


def test_root_path_errors_say_what_is_wrong_and_where_to_point(tmp_path):
    root = tmp_path / "kitti"
    _empty_tree(root, ["000000"])
    (root / "ImageSets").mkdir()
    cases = {
        tmp_path / "nope": r"nope: --root-path does not exist",
        root / "training": rf"training: .*split folder itself .*use its parent, --root-path {root}$",
        root / "training" / "velodyne": rf"velodyne: .*the velodyne/ folder of training/: use --root-path {root}$",
        root / "ImageSets": rf"ImageSets: .*its parent holds them: use --root-path {root}$",
        tmp_path: r"no 'training/' or 'testing/' folder here .*--root-path must be the folder that holds them",
    }
    for given, message in cases.items():
        with pytest.raises(DataFormatError, match=message):
            resolve_split(given, None)
    assert resolve_split(root, None).frame_ids == ("000000",)


def test_missing_ids_error_names_count_first_ids_and_the_two_ways_out(tmp_path, capsys):
    root = tmp_path / "kitti"
    _empty_tree(root, ["000000", "000003", "000007"])
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "train.txt").write_text("".join(f"{i:06d}\n" for i in range(12)))
    (root / "ImageSets" / "sample_train.txt").write_text("000000\n000003\n000007\n")
    assert cli_main(["preprocess", "kitti", "--root-path", str(root), "--out-dir", str(tmp_path / "o"),
                     "--split", "train"]) == 1  # fmt: skip
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "train.txt: 9 of 12 ids have no image_2 file" in err
    assert "first: 000001, 000002, 000004, 000005, 000006, …), nor calib, label_2 or velodyne files" in err
    assert "3 of 12 ids have all their files" in err
    assert "(--split FILE, or the NAME of an ImageSets/NAME.txt: sample_train, train)" in err
    assert "(--on-error skip)" in err and not (tmp_path / "o").exists()
