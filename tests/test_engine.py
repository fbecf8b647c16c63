"""The preprocessing engine (``monojsg.preprocessing.engine``): dead workers, stdin scripts, identical
output across executors (local 1 / 2 workers, Ray), resume by fingerprint, honest accounting, Ctrl-C."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from monojsg.preprocessing.engine import JobError, fingerprint, plan_frame_shards, run_job
from monojsg.preprocessing.kitti import KittiFrameProcessor, preprocess_kitti, resolve_split
from monojsg.preprocessing.kitti.pipeline import split_inputs
from monojsg.preprocessing.waymo import preprocess_waymo

from monojsg.geometry import DataFormatError
from monojsg.schema import Manifest
from monojsg.synth.waymo import SyntheticConfig, write_synthetic_segment
from monojsg.testing.jobs import data_checksums, folder_keys, journal_entries, shard_contents, signal_when_committed
from monojsg.testing.kitti_tree import repeated_kitti_tree

REPO = Path(__file__).resolve().parents[1]
SAMPLE_IDS = [f"{i:06d}" for i in range(8)]
PARTS = {"image_2": ".png", "calib": ".txt", "label_2": ".txt", "velodyne": ".bin"}


def shas(out: Path) -> list[tuple[str, list[str], str]]:
    return shard_contents(out)


class KillOnce:
    """Frame processor that SIGKILLs its own worker process at ``frame`` — once, or every time
    (``always``) — as the OOM killer would; otherwise the real KITTI processor."""

    def __init__(self, inner, frame: str, marker: Path, always: bool = False) -> None:
        self.inner, self.frame, self.marker, self.always = inner, frame, marker, always

    def __call__(self, frame_id: str):
        if frame_id == self.frame and (self.always or not self.marker.exists()):
            self.marker.write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        return self.inner(frame_id)


class SlowOrBad:
    """The real processor, slowed down, except that ``bad`` is bad input (a DataFormatError naming a file)."""

    def __init__(self, inner, bad: str, delay_s: float) -> None:
        self.inner, self.bad, self.delay_s = inner, bad, delay_s

    def __call__(self, frame_id: str):
        if frame_id == self.bad:
            raise DataFormatError(f"calib/{frame_id}.txt", "broken on purpose")
        time.sleep(self.delay_s)
        return self.inner(frame_id)


def _kitti_tasks(root: Path, fn_wrap=None, frames_per_shard: int = 2):
    sp = resolve_split(root, None)
    inputs, _ = split_inputs(sp)
    fn = KittiFrameProcessor(sp)
    fn = fn if fn_wrap is None else fn_wrap(fn)
    return plan_frame_shards(sp.frame_ids, frames_per_shard, "kitti-training", fn, inputs.__getitem__)


def _run(root: Path, out: Path, fn_wrap=None, frames_per_shard: int = 2, **kw):
    return run_job(out, _kitti_tasks(root, fn_wrap, frames_per_shard), dataset="kitti", split="training",
                   config={"t": 1}, input_root=str(root), progress=False, log=lambda m: None, **kw)


# --- dead workers ----------------------------------------------------------------------------------


def test_sigkilled_worker_is_retried_and_output_identical(kitti_sample_root, tmp_path):
    marker = tmp_path / "killed"
    res = _run(kitti_sample_root, tmp_path / "o", lambda f: KillOnce(f, "000003", marker), workers=2)
    assert marker.exists() and len(res.retries) == 1
    assert "shard kitti-training-00001.parquet" in res.retries[0] and "signal 9 (SIGKILL)" in res.retries[0]
    assert res.frames_converted == 8 and res.shards_written == 4
    clean = _run(kitti_sample_root, tmp_path / "clean")
    assert clean.executor == "in-process" and shas(tmp_path / "o") == shas(tmp_path / "clean")
    assert folder_keys(tmp_path / "o") == folder_keys(tmp_path / "clean")


def test_sigkilled_worker_retries_exhausted_fails_fast_naming_the_shard(kitti_sample_root, tmp_path):
    marker = tmp_path / "killed"
    t0 = time.monotonic()
    with pytest.raises(JobError, match=r"shard kitti-training-00002\.parquet \(frames 000004\.\.000005\): worker "
                                       r"killed by signal 9 \(SIGKILL\), possibly out of memory.*gave up after 2 "
                                       r"attempt\(s\) \(--max-retries 1\)"):
        _run(kitti_sample_root, tmp_path / "o", lambda f: KillOnce(f, "000005", marker, always=True), workers=2,
             max_retries=1)
    assert time.monotonic() - t0 < 30
    # nothing committed (a first run commits at its end); what finished is journaled and on disk, nothing half-written
    assert not list((tmp_path / "o").glob("manifest-*.json"))
    done = journal_entries(tmp_path / "o")
    assert done == sorted(p.name for p in (tmp_path / "o").glob("*.parquet"))
    assert not any(f.startswith("kitti-training-00002-") for f in done)
    assert not list((tmp_path / "o").glob("*.tmp"))


def test_stdin_script_with_one_worker_converts_in_process(kitti_sample_root, tmp_path):
    root = tmp_path / "k"
    repeated_kitti_tree(kitti_sample_root, root, 30)
    script = textwrap.dedent(f"""
        import json
        from monojsg.preprocessing.kitti import preprocess_kitti
        s = preprocess_kitti({str(root)!r}, {str(tmp_path / 'o')!r}, workers=1, frames_per_shard=8, progress=False)
        print(json.dumps({{"frames": s["frames"], "executor": s["executor"], "processed": s["frames_processed"]}}))
    """)
    p = subprocess.run([sys.executable, "-"], input=script, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout.strip().splitlines()[-1]) == {"frames": 30, "executor": "in-process", "processed": 30}
    assert "Traceback" not in p.stderr


def test_ctrl_c_stops_workers_and_leaves_complete_shards(kitti_sample_root, tmp_path):
    root = tmp_path / "k"
    # long enough that the job is still running when its journal first lists 2 shards, even on a loaded
    # machine (where the journal's rewrites are spaced further apart, see engine.commit.COMMIT_SPACING)
    repeated_kitti_tree(kitti_sample_root, root, 96)
    out = tmp_path / "o"
    cmd = [sys.executable, "-m", "monojsg", "preprocess", "kitti", "--root-path", str(root), "--out-dir", str(out),
           "--frames-per-shard", "2", "--workers", "2", "--no-progress"]
    at, rc, err = signal_when_committed(cmd, out, 2, signal.SIGINT)  # what Ctrl-C does: the whole foreground group
    assert at is not None and rc == 130 and "Traceback" not in err and "rerun with --resume" in err, err[-3000:]
    done = journal_entries(out)
    assert 2 <= len(done) < 48 and not list(out.glob("*.tmp")) and not list(out.glob("manifest-*.json"))
    assert sorted(p.name for p in out.glob("*.parquet")) == done and not list(out.glob("*.lease"))
    s = preprocess_kitti(root, out, frames_per_shard=2, resume=True, workers=2, progress=False, log=lambda m: None)
    assert s["frames"] == 96 and s["shards_reused"] == len(done)


def _clean(root: Path, tmp_path: Path) -> Path:
    out = tmp_path / "clean-in-process"
    if not out.exists():
        _run(root, out)
    return out


# --- identical output across executors ---------------------------------------------------------------


def test_identical_shards_local_1_2_workers_and_ray(kitti_sample_root, tmp_path):
    ray = pytest.importorskip("ray")
    wroot = tmp_path / "waymo"
    for seed, seg in ((0, "1000000000000000001_0000_000_0020_000"), (3, "1000000000000000002_0000_000_0020_000")):
        write_synthetic_segment(wroot, "training", seg, SyntheticConfig(seed=seed, num_frames=3))
    kitti, waymo = {}, {}
    for name, kw in (("w1", {}), ("w2", {"workers": 2})):
        preprocess_kitti(kitti_sample_root, tmp_path / f"k{name}", frames_per_shard=3, progress=False, **kw)
        kitti[name] = shas(tmp_path / f"k{name}")
        preprocess_waymo(wroot, tmp_path / f"w{name}", "training", progress=False, **kw)
        waymo[name] = shas(tmp_path / f"w{name}")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1")
    try:
        s = preprocess_kitti(kitti_sample_root, tmp_path / "kray", frames_per_shard=3, backend="ray", progress=False)
        kitti["ray"] = shas(tmp_path / "kray")
        sw = preprocess_waymo(wroot, tmp_path / "wray", "training", backend="ray", progress=False)
        waymo["ray"] = shas(tmp_path / "wray")
        # --on-error fail on Ray: the bad frame stops the job and the pending tasks are cancelled
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
        t0 = time.monotonic()
        with pytest.raises(JobError, match=r"calib/000000\.txt: broken on purpose"):
            _run(kitti_sample_root, tmp_path / "rayfail", lambda f: SlowOrBad(f, "000000", 1.0), frames_per_shard=1,
                 backend="ray")
        assert time.monotonic() - t0 < 5  # not the 7 s the other tasks would take on 2 CPUs
        time.sleep(1.5)  # a task that was not cancelled would have written its shard by now
        listed = journal_entries(tmp_path / "rayfail")
        on_disk = sorted(p.name for p in (tmp_path / "rayfail").glob("*.parquet*"))
        assert len(listed) <= 2 and on_disk == sorted(listed)
        # a Ray worker SIGKILLed mid-task: Ray's retry redoes the task; exhausted retries name the task
        res = _run(kitti_sample_root, tmp_path / "raykill", lambda f: KillOnce(f, "000003", tmp_path / "k1"),
                   backend="ray")
        assert (tmp_path / "k1").exists() and res.frames_converted == 8
        assert shas(tmp_path / "raykill") == shas(_clean(kitti_sample_root, tmp_path))
        with pytest.raises(JobError, match=r"shard kitti-training-00002\.parquet .*Ray worker died.*--max-retries 0"):
            _run(kitti_sample_root, tmp_path / "raykill2",
                 lambda f: KillOnce(f, "000004", tmp_path / "k2", always=True), backend="ray", max_retries=0)
        # ... and under --on-error skip its frames are recorded as skipped (cause worker) and the job goes on
        res = _run(kitti_sample_root, tmp_path / "raykill3", lambda f: KillOnce(f, "000004", tmp_path / "k2", always=True),
                   backend="ray", max_retries=0, on_error="skip")
        assert res.frames_converted == 6 and res.skipped_by_cause == {"data": 0, "io": 0, "worker": 2}
        assert {s["frame_id"] for s in Manifest.read(tmp_path / "raykill3").skipped} == {"000004", "000005"}
    finally:
        ray.shutdown()
    assert s["executor"] == "ray" and sw["executor"] == "ray"
    assert kitti["w1"] == kitti["w2"] == kitti["ray"] and len(kitti["w1"]) == 3
    assert waymo["w1"] == waymo["w2"] == waymo["ray"] and len(waymo["w1"]) == 2


# --- resume by fingerprint ------------------------------------------------------------------------------


def test_fingerprint_margin_and_one_touched_input(kitti_sample_root, tmp_path):
    root, out = tmp_path / "k", tmp_path / "o"
    repeated_kitti_tree(kitti_sample_root, root, 8, copy=True)
    logs: list[str] = []
    first = preprocess_kitti(root, out, frames_per_shard=2, progress=False)
    before = data_checksums(out)
    s = preprocess_kitti(root, out, frames_per_shard=2, progress=False, resume=True, log=logs.append)
    assert s["shards_reused"] == 4 and s["frames_processed"] == 0 and "reusing 4 shard(s) (8 frames)" in logs[0]
    # the statistics the workers reported equal those read back from the reused shards
    keys = ("frames", "objects", "noc_per_object", "objects_without_noc", "noc_samples")
    assert {k: first[k] for k in keys} == {k: s[k] for k in keys}
    # one touched input file: its shard only is redone, to the same rows (its footer records the new mtime)
    v = root / "training" / "velodyne" / "000005.bin"
    os.utime(v, ns=(v.stat().st_atime_ns, v.stat().st_mtime_ns + 10**9))
    logs.clear()
    s = preprocess_kitti(root, out, frames_per_shard=2, progress=False, resume=True, log=logs.append)
    assert s["shards_reused"] == 3 and s["frames_processed"] == 2 and data_checksums(out) == before
    assert s["resume_redone"] == {"kitti-training-00002.parquet": "input files changed (size or mtime)"}
    assert len(list(out.glob("*.parquet"))) == 4  # the redone shard's predecessor was removed after the commit
    assert any("1 × input files changed" in line for line in logs)
    # a changed margin: everything is redone, and the report says which key changed
    logs.clear()
    s = preprocess_kitti(root, out, frames_per_shard=2, box_margin=0.3, progress=False, resume=True, log=logs.append)
    assert s["shards_reused"] == 0 and s["frames_processed"] == 8
    assert any("4 × config changed (box_margin: 0.1 -> 0.3)" in line for line in logs)


def test_fingerprint_edited_preprocessing_source_rebuilds_all(kitti_sample_root, tmp_path, monkeypatch):
    """The real digest of real sources: a copy of the modules that shape the shards, one of which is edited."""
    copies = []
    for name, path in fingerprint.module_files():
        dst = tmp_path / "src" / name
        dst.mkdir(parents=True)
        shutil.copyfile(path, dst / path.name)
        copies.append((name, dst / path.name))
    monkeypatch.setattr(fingerprint, "module_files", lambda modules=fingerprint.CODE_MODULES: copies)
    out = tmp_path / "o"
    preprocess_kitti(kitti_sample_root, out, frames_per_shard=3, progress=False)
    s = preprocess_kitti(kitti_sample_root, out, frames_per_shard=3, progress=False, resume=True, log=lambda m: None)
    assert s["shards_reused"] == 3
    noc = next(p for name, p in copies if name == "monojsg.preprocessing.noc")
    noc.write_text(noc.read_text() + "\n# a change to the NOC rules\n")
    logs: list[str] = []
    s = preprocess_kitti(kitti_sample_root, out, frames_per_shard=3, progress=False, resume=True, log=logs.append)
    assert s["shards_reused"] == 0 and s["frames_processed"] == 8
    assert any("3 × code changed" in line for line in logs)


# --- accounting ----------------------------------------------------------------------------------------


def test_mostly_missing_split_up_front_and_no_empty_shards(kitti_sample_root, tmp_path):
    root = tmp_path / "k"
    repeated_kitti_tree(kitti_sample_root, root, 5)
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "mini.txt").write_text("".join(f"{i:06d}\n" for i in range(12)))
    with pytest.raises(DataFormatError, match=r"mini\.txt: 7 of 12 ids have no image_2 file .*first: 000005, 000006"):
        preprocess_kitti(root, tmp_path / "fail", split="mini", progress=False)
    assert not (tmp_path / "fail").exists() or not list((tmp_path / "fail").iterdir())
    logs: list[str] = []
    s = preprocess_kitti(root, tmp_path / "o", split="mini", frames_per_shard=4, on_error="skip", progress=False,
                         log=logs.append)
    assert any("7 of 12 ids have no image_2 file" in line for line in logs)
    m = Manifest.read(tmp_path / "o")
    assert s["split"] == "mini" and s["frames"] == s["frames_processed"] == 5 and s["frames_skipped_now"] == 7
    assert [e.task_key for e in m.shards] == ["kitti-mini-00000.parquet", "kitti-mini-00001.parquet"]
    assert all(e.num_rows > 0 for e in m.shards) and not list((tmp_path / "o").glob("kitti-mini-00002*"))
    assert s["shards_empty"] == 1 and s["frames_per_s"] == pytest.approx(5 / s["wall_s"], rel=0.05)
    s2 = preprocess_kitti(root, tmp_path / "o", split="mini", frames_per_shard=4, on_error="skip", progress=False,
                          resume=True, log=lambda m: None)
    assert s2["shards_reused"] == 3 and s2["frames_processed"] == 0 and s2["frames_per_s"] is None


def test_stale_temporaries_of_the_job_are_deleted_unlisted_files_kept(kitti_sample_root, tmp_path):
    """Only this split's own temporaries are stale; an unlisted file — even with the job's prefix — is not the job's."""
    out = tmp_path / "o"
    out.mkdir()
    for name in ("kitti-training-00099.parquet", "kitti-training-00000.parquet.tmp",
                 "kitti-training-00001-0123456789ab.parquet.5f5f5f5f5f5f.tmp", "other.parquet", "notes.txt"):
        (out / name).write_bytes(b"x")
    preprocess_kitti(kitti_sample_root, out, frames_per_shard=3, progress=False)
    assert folder_keys(out) == sorted([f"kitti-training-0000{i}.parquet" for i in range(3)]
                                      + ["kitti-training-00099.parquet", "manifest-kitti-training.json", "other.parquet",
                                         "notes.txt"])


def test_in_process_conversion_runs_with_one_blas_thread():
    """Worker processes get OPENBLAS_NUM_THREADS=1 from their environment; in-process conversion sets it
    through the loaded OpenBLAS (numpy was imported before the job could set the environment)."""
    import ctypes

    import numpy  # noqa: F401 - loads OpenBLAS
    from monojsg.preprocessing.engine.executors import _BLAS_SETTERS, blas_threads

    libs = {line.split()[-1] for line in open("/proc/self/maps") if "openblas" in line.lower() and ".so" in line}
    getters = [getattr(ctypes.CDLL(p), g) for p in libs for _s, g in _BLAS_SETTERS if hasattr(ctypes.CDLL(p), g)]
    if not getters:
        pytest.skip("numpy is not linked to OpenBLAS here")
    before = [g() for g in getters]
    with blas_threads(1):
        assert [g() for g in getters] == [1] * len(getters)
    assert [g() for g in getters] == before


def test_ctrl_c_while_a_worker_starts_is_not_lost():
    """A Ctrl-C that lands while a local worker is being started reaches the job (SIGINT is blocked in the
    starting thread, not ignored process-wide, around the start; the worker is born with it blocked and
    ignores it), and the job's handler and signal mask are as before."""
    from monojsg.preprocessing.engine.executors import LocalExecutor

    ex = LocalExecutor(2)
    real_ctx = ex.ctx

    class CtrlCDuringStart:
        Pipe = staticmethod(real_ctx.Pipe)

        @staticmethod
        def Process(*args, **kwargs):
            proc = real_ctx.Process(*args, **kwargs)
            start = proc.start

            def start_with_ctrl_c() -> None:
                os.kill(os.getpid(), signal.SIGINT)  # the user's Ctrl-C, in the middle of the start
                start()

            proc.start = start_with_ctrl_c
            return proc

    ex.ctx = CtrlCDuringStart()
    with pytest.raises(KeyboardInterrupt):  # raised during or right after the start (ignored before)
        ex._stop([ex._spawn()])
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, [])
