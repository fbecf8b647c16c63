"""The commit protocol (docs/engine.md): nothing an earlier run made is destroyed.

A failed rerun keeps the previous dataset; splits share a folder; an unreadable or corrupt manifest
changes nothing; a ``--segments`` subset keeps the other segments; I/O skips are retried; a task that
kills its worker is skipped under ``skip``; a second job is refused; a dead job's lease is taken
over; a moved tree is reused; a library upgrade rebuilds; a hard kill between any two steps of the
state machine leaves the previous dataset intact and ``--resume`` ends where a clean run does.
Locally and, where it applies, on the local S3 server.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
from pathlib import Path

import pytest
from monojsg.preprocessing.engine import JobError, LeaseHeld, LeaseLost, PreviousStateError, fingerprint
from monojsg.preprocessing.engine.faults import FAULT_ENV, FAULT_EXIT_CODE, STEPS
from monojsg.preprocessing.engine.lease import Lease
from monojsg.preprocessing.kitti import preprocess_kitti
from test_engine import KillOnce

from monojsg import storage
from monojsg.cli import main as cli_main
from monojsg.schema import Manifest, ShardError, ShardReader
from monojsg.testing.jobs import data_checksums, folder_keys, journal_entries, shard_contents
from monojsg.testing.kitti_tree import repeated_kitti_tree

LABEL_000001 = "training/label_2/000001.txt"


def _tree(kitti_sample_root: Path, dst: Path, n: int = 4) -> Path:
    repeated_kitti_tree(kitti_sample_root, dst, n, copy=True)
    (dst / "ImageSets").mkdir()
    (dst / "ImageSets" / "train.txt").write_text("000000\n000001\n")
    (dst / "ImageSets" / "val.txt").write_text("000002\n000003\n")
    return dst


@pytest.fixture
def tree(kitti_sample_root, tmp_path):
    return _tree(kitti_sample_root, tmp_path / "k")


@pytest.fixture(params=["local", "s3"])
def out_dir(request, tmp_path) -> str:
    """An output folder on disk, or under a fresh bucket of the local S3 server."""
    if request.param == "s3":
        _, bucket = request.getfixturevalue("s3_env")
        return storage.join(bucket, "o")
    return str(tmp_path / "o")


def _kitti(root, out, **kw):
    kw.setdefault("frames_per_shard", 1)
    return preprocess_kitti(root, out, progress=False, log=kw.pop("log", lambda m: None), **kw)


def _state(out: str | Path) -> dict[str, bytes]:
    """Every file under ``out`` and its bytes (local folder or URI)."""
    return {u.replace("\\", "/").rsplit("/", 1)[-1]: storage.read_bytes(u) for u in storage.list_files(out)}


def _intact(out: str | Path, split: str | None = None) -> Manifest:
    """The committed dataset is readable: every listed shard is there with its size."""
    m = Manifest.read(out, split=split)
    reader = ShardReader(out, split=split)
    assert len(reader) == m.num_frames
    return m


# --- a failed rerun keeps the previous dataset ----------------------------------------------------


@pytest.mark.parametrize("resume", [False, True])
def test_failed_rerun_keeps_the_previous_dataset(tree, tmp_path, resume):
    out = tmp_path / "o"
    _kitti(tree, out)
    before = _state(out)
    label = tree / LABEL_000001
    label.write_text(label.read_text().replace("599.41", "x99.41", 1))  # a label with a non-number
    with pytest.raises(JobError, match=r"label_2/000001\.txt:1"):
        _kitti(tree, out, resume=resume)
    after = _state(out)
    assert {k: after[k] for k in before} == before  # the manifest and every shard it lists, byte for byte
    # besides them: the failed job's finished shards, listed in its journal for --resume, and nothing else
    assert set(after) - set(before) == (set(journal_entries(out)) - set(before)) | {"manifest-kitti-training.journal"}
    assert _intact(out).num_frames == 4 and not list(out.glob("*.lease"))


def test_failed_rerun_on_s3_keeps_the_previous_dataset(s3_env, tree):
    _, bucket = s3_env
    out = storage.join(bucket, "shards")
    _kitti(tree, out)
    before = _state(out)
    (tree / "training" / "velodyne" / "000002.bin").write_bytes(b"\x00" * 10)  # half-downloaded: not a multiple of 16
    with pytest.raises(JobError, match=r"velodyne/000002\.bin"):
        _kitti(tree, out, resume=True)
    after = _state(out)
    assert {k: after[k] for k in before} == before and _intact(out).num_frames == 4
    assert set(after) - set(before) == (set(journal_entries(out)) - set(before)) | {"manifest-kitti-training.journal"}


# --- splits and datasets share a folder ---------------------------------------------------------------


def test_two_splits_in_one_folder_and_their_readers(tree, tmp_path, capsys):
    out = tmp_path / "o"
    _kitti(tree, out, split="train")
    train = shard_contents(out, "train")
    _kitti(tree, out, split="val")
    assert shard_contents(out, "train") == train  # untouched by the val job
    assert sorted(p.name for p in out.glob("manifest-*")) == ["manifest-kitti-train.json", "manifest-kitti-val.json"]
    assert [r.frame_id for r in map(ShardReader(out, split="val").__getitem__, range(2))] == ["000002", "000003"]
    with pytest.raises(ShardError, match=r"holds several splits \(kitti/train, kitti/val\).*--split"):
        ShardReader(out)
    with pytest.raises(ShardError, match=r"no manifest of split 'test' here; splits present.*kitti/train, kitti/val"):
        Manifest.read(out, split="test")
    # the loader, the report and viz take the folder plus the split
    from monojsg.datasets import ShardFrames, ShardStream

    assert ShardFrames(out, split="train").frame_ids == ["000000", "000001"]
    assert sorted(s["frame_id"] for s in ShardStream(out, split="val", shuffle=False)) == ["000002", "000003"]
    assert cli_main(["report", str(out), "--split", "val", "--out-dir", str(tmp_path / "rep"), "--no-html",
                     "--no-progress"]) == 0
    assert json.loads((tmp_path / "rep" / "summary.json").read_text())["sets"][0]["frames"] == 2
    assert cli_main(["report", str(out), "--out-dir", str(tmp_path / "rep2"), "--no-progress"]) == 2
    assert "kitti/train, kitti/val" in capsys.readouterr().err
    assert cli_main(["viz", "noc", str(out), "--split", "train", "--frame-id", "000001",
                     "--out-dir", str(tmp_path / "viz")]) == 0


def test_legacy_single_manifest_folder_still_reads_and_is_replaced(tree, tmp_path):
    out = tmp_path / "o"
    _kitti(tree, out)
    m = Manifest.read(out)
    legacy = out / "manifest.json"  # what a folder written before per-split manifests holds
    (out / m.file_name).rename(legacy)
    assert ShardReader(out).frame_ids == ["000000", "000001", "000002", "000003"]
    s = _kitti(tree, out, resume=True)  # its shards are reused, and the legacy manifest replaced
    assert s["shards_reused"] == 4 and not legacy.exists() and (out / m.file_name).is_file()


def test_two_splits_in_one_s3_folder(s3_env, tree):
    _, bucket = s3_env
    out = storage.join(bucket, "both")
    _kitti(tree, out, split="train")
    _kitti(tree, out, split="val")
    assert ShardReader(out, split="train").frame_ids == ["000000", "000001"]
    assert ShardReader(out, split="val").frame_ids == ["000002", "000003"]


# --- an unreadable or corrupt manifest changes nothing ---------------------------------------------


def test_unreadable_manifest_is_an_error_and_changes_nothing(tree, out_dir, monkeypatch):
    out = out_dir
    _kitti(tree, out)
    before = _state(out)
    real = storage.read_versioned

    def flaky(uri, storage_options=None):
        if uri.endswith("manifest-kitti-training.json"):
            raise storage.StorageError(f"{uri}: AWS Error SLOW_DOWN (HTTP status 503) during GetObject")
        return real(uri, storage_options)

    monkeypatch.setattr(storage, "read_versioned", flaky)
    with pytest.raises(PreviousStateError, match=r"manifest-kitti-training\.json: cannot be read .*503.*nothing was changed"):
        _kitti(tree, out, resume=True)
    monkeypatch.setattr(storage, "read_versioned", real)
    assert _state(out) == before


def test_corrupt_manifest_is_refused_then_rebuilt_from_the_footers(tree, tmp_path):
    out = tmp_path / "o"
    _kitti(tree, out)
    contents = shard_contents(out)
    mf = out / "manifest-kitti-training.json"
    mf.write_bytes(mf.read_bytes()[:200])  # truncated
    before = _state(out)
    with pytest.raises(PreviousStateError, match=r"not valid JSON .*nothing was changed\. Rerun with --rebuild-manifest"):
        _kitti(tree, out, resume=True)
    assert _state(out) == before
    logs: list[str] = []
    s = _kitti(tree, out, resume=True, rebuild_manifest=True, log=logs.append)
    assert any("rebuilt from the footers of 4 shard(s)" in line for line in logs)
    assert s["shards_reused"] == 4 and s["frames_processed"] == 0 and shard_contents(out) == contents
    # a shard whose data no longer matches the checksum in its footer is not trusted: it is redone
    mf.write_text("{")
    victim = sorted(out.glob("kitti-training-00000-*.parquet"))[0]
    data = bytearray(victim.read_bytes())
    data[100] ^= 0xFF
    victim.write_bytes(bytes(data))
    s = _kitti(tree, out, resume=True, rebuild_manifest=True)
    assert s["shards_reused"] == 3 and s["resume_redone"] == {"kitti-training-00000.parquet": "not in the previous manifest"}
    assert shard_contents(out) == contents and folder_keys(out) == folder_keys(tmp_path / "o")


# --- a --segments subset keeps every other segment ---------------------------------------------------


def test_segments_subset_keeps_the_other_segments(tmp_path):
    from monojsg.preprocessing.waymo import preprocess_waymo

    from monojsg.synth.waymo import SyntheticConfig, write_synthetic_segment

    root, out = tmp_path / "v2", tmp_path / "o"
    segs = [f"100000000000000000{i}_0000_000_0020_000" for i in range(3)]
    for i, seg in enumerate(segs):
        write_synthetic_segment(root, "training", seg, SyntheticConfig(seed=i, num_frames=2))
    preprocess_waymo(root, out, "training", progress=False)
    before = {e.task_key: (e.file, e.sha256) for e in Manifest.read(out).shards}
    for f in (root / "training").glob(f"*/{segs[0]}.parquet"):  # segment A's files change
        os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**9))
    s = preprocess_waymo(root, out, "training", segments=[segs[0]], resume=True, progress=False, log=lambda m: None)
    m = Manifest.read(out)
    after = {e.task_key: (e.file, e.sha256) for e in m.shards}
    assert s["segments"] == 1 and s["segments_converted"] == 1 and s["segments_in_manifest"] == 3
    assert after[f"waymo-training-{segs[1]}.parquet"] == before[f"waymo-training-{segs[1]}.parquet"]
    assert after[f"waymo-training-{segs[2]}.parquet"] == before[f"waymo-training-{segs[2]}.parquet"]
    assert after[f"waymo-training-{segs[0]}.parquet"][0] != before[f"waymo-training-{segs[0]}.parquet"][0]
    assert sorted(p.name for p in out.glob("*.parquet")) == sorted(e.file for e in m.shards)  # A's old file removed
    with pytest.raises(JobError, match="converting a subset into it would mix configs"):
        preprocess_waymo(root, out, "training", segments=[segs[1]], frame_stride=2, progress=False)
    with pytest.raises(JobError, match="not in split 'training': nope"):
        preprocess_waymo(root, out, "training", segments=["nope"], progress=False)


# --- skip causes ----------------------------------------------------------------------------------------


def test_io_skip_is_retried_by_resume(tree, tmp_path, monkeypatch):
    out = tmp_path / "o"
    velo = str(tree / "training" / "velodyne" / "000001.bin")
    real = storage.read_bytes

    def denied(uri, storage_options=None):
        if os.fspath(uri) == velo:
            raise storage.StorageError(f"{velo}: [Errno 13] Permission denied")
        return real(uri, storage_options)

    monkeypatch.setattr(storage, "read_bytes", denied)
    s = _kitti(tree, out, on_error="skip")
    assert s["skipped"] == 1 and s["skipped_by_cause"] == {"data": 0, "io": 1, "worker": 0}
    assert Manifest.read(out).skipped[0]["cause"] == "io"
    monkeypatch.undo()  # the file is readable again
    logs: list[str] = []
    s = _kitti(tree, out, on_error="skip", resume=True, log=logs.append)
    assert s["shards_reused"] == 3 and s["frames_processed"] == 1 and s["skipped"] == 0
    assert any("1 of its frames were skipped for a cause that is retried (io)" in line for line in logs)
    # a data skip is kept until the file changes
    label = tree / LABEL_000001
    label.write_text("Car 0.0 0 x\n")
    assert _kitti(tree, out, on_error="skip", resume=True)["skipped_by_cause"]["data"] == 1
    s = _kitti(tree, out, on_error="skip", resume=True)
    assert s["shards_reused"] == 4 and s["frames_processed"] == 0 and s["skipped_by_cause"]["data"] == 1


def test_task_that_always_kills_its_worker_is_skipped_under_skip(tree, tmp_path):
    from test_engine import _run

    out = tmp_path / "o"
    res = _run(tree, out, lambda f: KillOnce(f, "000002", tmp_path / "killed", always=True), frames_per_shard=1,
               workers=2, max_retries=1, on_error="skip")
    m = Manifest.read(out)
    assert res.frames_converted == 3 and [e.frame_ids for e in m.shards] == [["000000"], ["000001"], ["000003"]]
    (sk,) = m.skipped
    assert sk["frame_id"] == "000002" and sk["cause"] == "worker" and sk["exit_code"] == -9
    assert "signal 9 (SIGKILL)" in sk["reason"] and "gave up after 2 attempt(s)" in sk["reason"]
    assert res.skipped_by_cause == {"data": 0, "io": 0, "worker": 1}
    # --resume retries it (the cause may be the machine): here it kills again and is skipped again
    res = _run(tree, out, lambda f: KillOnce(f, "000002", tmp_path / "killed", always=True), frames_per_shard=1,
               workers=2, max_retries=0, on_error="skip", resume=True)
    assert res.shards_reused == 3 and res.skipped_by_cause["worker"] == 1


# --- the lease --------------------------------------------------------------------------------------------


def _write_lease(out: str, **holder) -> str:
    uri = storage.join(out, "manifest-kitti-training.lease")
    h = {"job_id": "feedfacecafe", "host": socket.gethostname(), "pid": os.getpid(), "started": time.time() - 5,
         "heartbeat": time.time(), "expiry_s": 120.0, **holder}
    storage.write_bytes(uri, json.dumps(h).encode())
    return uri


def test_second_job_is_refused_naming_the_holder(tree, out_dir, capsys):
    out = out_dir
    _write_lease(out)  # a live job of this process
    with pytest.raises(LeaseHeld, match=r"kitti/training is being written by job feedfacecafe \(pid \d+ on .*"
                                        r"last heartbeat \d+ s ago.*--break-lease"):
        _kitti(tree, out)
    assert cli_main(["preprocess", "kitti", "--root-path", str(tree), "--out-dir", out, "--no-progress"]) == 1
    assert "is being written by job feedfacecafe" in capsys.readouterr().err
    assert not [u for u in storage.list_files(out) if u.endswith(".parquet")]  # nothing was written
    logs: list[str] = []
    _kitti(tree, out, break_lease=True, log=logs.append)
    assert any("took over the lease of job feedfacecafe" in line and "--break-lease" in line for line in logs)
    assert Manifest.read(out).num_frames == 4 and not [u for u in storage.list_files(out) if u.endswith(".lease")]


def test_dead_jobs_lease_is_taken_over(tree, out_dir):
    out = out_dir
    _write_lease(out, host="another-host", heartbeat=time.time() - 600)  # expired
    logs: list[str] = []
    _kitti(tree, out, log=logs.append)
    assert any("took over the lease of job feedfacecafe" in line and "heartbeat is 600 s old" in line for line in logs)
    _write_lease(out, pid=2**22 + 12345)  # a process of this host that has ended
    logs.clear()
    _kitti(tree, out, resume=True, log=logs.append)
    assert any("has ended" in line for line in logs)


def test_lease_lost_to_a_takeover_commits_nothing(tree, tmp_path):
    """A job whose lease another job broke (its heartbeat stalled) stops before its commit."""
    from test_engine import _run

    out = tmp_path / "o"
    _kitti(tree, out)
    before = _state(out)

    class BreakLease:
        def __init__(self, inner):
            self.inner = inner

        def __call__(self, fid):
            if fid == "000001":
                Lease(str(out / "manifest-kitti-training.lease"), "0badc0ffee00", "kitti/training").acquire(True)
            return self.inner(fid)

    with pytest.raises(LeaseLost, match="lost its lease .* taken over by job 0badc0ffee00"):
        _run(tree, out, BreakLease, frames_per_shard=1)
    after = {k: v for k, v in _state(out).items() if k.endswith(".json") or k in before}
    assert {k: after[k] for k in before} == before  # the dataset is the other job's to commit


def test_lease_heartbeat_and_atomic_create_on_s3(s3_env):
    _, bucket = s3_env
    uri = storage.join(bucket, "x", "manifest-kitti-t.lease")
    a = Lease(uri, "aaaaaaaaaaaa", "kitti/t", expiry_s=0.4)
    a.acquire()
    with pytest.raises(LeaseHeld, match="aaaaaaaaaaaa"):
        Lease(uri, "bbbbbbbbbbbb", "kitti/t").acquire()
    a.start_heartbeat()
    time.sleep(0.5)  # renewed meanwhile: still fresh, still a's
    with pytest.raises(LeaseHeld):
        Lease(uri, "cccccccccccc", "kitti/t").acquire()
    Lease(uri, "dddddddddddd", "kitti/t").acquire(break_lease=True)
    time.sleep(0.3)
    assert a.lost is not None and "dddddddddddd" in a.lost
    with pytest.raises(LeaseLost):
        a.check()
    a.release()
    assert storage.stat(uri) is not None  # a lost lease is not deleted: it is d's


# --- location-free, complete fingerprints ----------------------------------------------------------


def test_moved_tree_is_reused(tree, tmp_path):
    out = tmp_path / "o"
    _kitti(tree, out, fingerprint_mode="content")
    moved = tmp_path / "elsewhere" / "kitti"
    shutil.copytree(tree, moved)  # copy2: mtimes kept, like cp -a / rsync -a
    s = _kitti(moved, out, resume=True, fingerprint_mode="content")
    assert s["shards_reused"] == 4 and s["frames_processed"] == 0
    assert _kitti(moved, out, resume=True)["shards_reused"] == 4  # stat mode: relative paths, sizes, mtimes
    plain = tmp_path / "plain-copy"
    shutil.copytree(tree, plain, copy_function=shutil.copyfile)  # like cp without -a: new mtimes
    s = _kitti(plain, out, resume=True)
    assert s["shards_reused"] == 0 and set(s["resume_redone"].values()) == {"input files changed (size or mtime)"}
    _kitti(plain, out, fingerprint_mode="content")
    shutil.rmtree(plain)
    shutil.copytree(tree, plain, copy_function=shutil.copyfile)
    assert _kitti(plain, out, resume=True, fingerprint_mode="content")["shards_reused"] == 4


def test_moved_bucket_prefix_is_reused_with_content_fingerprints(s3_env, tree):
    from test_object_store import upload_tree

    _, bucket = s3_env
    a, b, out = (storage.join(bucket, p) for p in ("a", "b", "shards"))
    upload_tree(tree, a)
    _kitti(a, out, fingerprint_mode="content")
    upload_tree(tree, b)  # a sync to another prefix: new LastModified
    assert _kitti(b, out, resume=True)["shards_reused"] == 0
    _kitti(a, out, fingerprint_mode="content")
    assert _kitti(b, out, resume=True, fingerprint_mode="content")["shards_reused"] == 4


def test_library_version_change_rebuilds(tree, tmp_path, monkeypatch):
    out = tmp_path / "o"
    _kitti(tree, out)
    real = fingerprint.library_versions()
    monkeypatch.setattr(fingerprint, "library_versions", lambda: {**real, "pyarrow": "99.0.0"})
    logs: list[str] = []
    s = _kitti(tree, out, resume=True, log=logs.append)
    assert s["shards_reused"] == 0
    assert any(f"4 × library versions changed (pyarrow {real['pyarrow']} -> 99.0.0)" in line for line in logs)


# --- a hard kill between every two steps --------------------------------------------------------------


def _killed_at(step: str, fn) -> int:
    """Run ``fn`` in a forked child that ends (``os._exit``) at ``step``; its exit code."""
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        os.environ[FAULT_ENV] = step
        try:
            fn()
        finally:
            os._exit(0)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status)


@pytest.mark.parametrize("step", STEPS)
def test_kill_between_every_two_steps(tree, tmp_path, step):
    """A rerun that redoes every shard (a new margin) is killed at ``step``: the committed dataset is the old one
    (or, from the commit on, the new one), whole; ``--resume`` then ends exactly where a clean run does."""
    out, clean = tmp_path / "o", tmp_path / "clean"
    _kitti(tree, out, frames_per_shard=2)
    old = shard_contents(out)
    assert _killed_at(step, lambda: _kitti(tree, out, frames_per_shard=2, box_margin=0.3)) == FAULT_EXIT_CODE
    committed = _intact(out)
    if STEPS.index(step) < STEPS.index("manifest_committed"):
        assert shard_contents(out) == old and committed.config["box_margin"] == 0.1
    else:
        assert committed.config["box_margin"] == 0.3
    s = _kitti(tree, out, frames_per_shard=2, box_margin=0.3, resume=True)
    _kitti(tree, clean, frames_per_shard=2, box_margin=0.3)
    assert shard_contents(out) == shard_contents(clean) and s["frames"] == 4
    assert folder_keys(out) == folder_keys(clean)  # no leftovers: no old shard, temporary, journal or lease
    if step in ("shard_journaled", "lease_checked"):
        assert s["shards_reused"] >= 1  # the killed job's journaled shards were reused


def test_journal_of_a_killed_run_is_reused(tree, tmp_path):
    out = tmp_path / "o"
    assert _killed_at("shard_journaled", lambda: _kitti(tree, out)) == FAULT_EXIT_CODE
    n = len(journal_entries(out))
    assert 1 <= n <= 4 and not list(out.glob("manifest-*.json"))
    s = _kitti(tree, out, resume=True)
    assert s["shards_reused"] == n and s["frames_processed"] == 4 - n and len(data_checksums(out)) == 4
