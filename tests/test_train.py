"""Training program: typed config, schedule, checkpoints, exact resume, DDP (gloo), shards + CLI."""

from __future__ import annotations

import json
import math
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from monojsg.train.checkpoint import CHECKPOINT_VERSION, load_checkpoint
from monojsg.train.config import ConfigError, ExperimentConfig, load_config, save_config
from monojsg.train.trainer import Trainer, WarmupSchedule

from monojsg.testing.fake_batch import FakeBatchLoader

torch.set_num_threads(1)

#: the smallest useful setting: a narrow DLA-34 (same levels) at 32×64, 8-channel heads, logging every step
TINY = ["model.heads.head_conv=8", "model.backbone.channels=[8,8,16,16,32,32]", "train.log_every=1", "train.tensorboard=false", "train.progress=false",
        "optim.warmup_iters=2", "optim.lr=1e-3"]  # fmt: skip


def tiny_cfg(*extra: str) -> ExperimentConfig:
    return load_config(None, [*TINY, *extra])


def read_log(path: Path) -> dict[int, float]:
    """Last logged loss per iteration (a resumed run appends to the same log)."""
    out: dict[int, float] = {}
    for line in path.read_text().splitlines():
        r = json.loads(line)
        if "loss" in r:
            out[r["iter"]] = r["loss"]
    return out


def test_config_yaml_overrides_errors_and_round_trip(tmp_path):
    base = tmp_path / "base.yaml"
    base.write_text("optim:\n  lr: 1.0e-3\ndata:\n  loader:\n    input_size: [128, 416]\n")
    child = tmp_path / "child.yaml"
    child.write_text("_base_: base.yaml\ntrain:\n  max_iters: 7\n")
    cfg = load_config(child, ["optim.lr=4e-3", "model.loss.noc=2", "data.loader.max_objects=9", "model.init_from=a/b.pt"])
    assert cfg.optim.lr == 4e-3 and cfg.train.max_iters == 7 and cfg.model.loss.noc == 2.0
    assert cfg.data.loader == {"input_size": [128, 416], "max_objects": 9} and cfg.model.init_from == "a/b.pt"
    assert isinstance(cfg.model.classes, tuple)
    save_config(cfg, tmp_path / "resolved.yaml")
    assert load_config(tmp_path / "resolved.yaml") == cfg
    with pytest.raises(ConfigError, match=r"optim.*unknown key.*'lrr'"):
        load_config(None, ["optim.lrr=1"])
    with pytest.raises(ConfigError, match=r"train.max_iters: expected an integer"):
        load_config(None, ["train.max_iters=many"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("optim: [1, 2\n")
    with pytest.raises(ConfigError, match="bad.yaml"):
        load_config(bad)


def test_packaged_configs_load():
    from monojsg.train.config import resolve_config_path

    for name, size in (("kitti", [384, 1280]), ("waymo", [640, 960]), ("synth", [128, 416])):
        cfg = load_config(resolve_config_path(name))
        assert cfg.data.loader["input_size"] == size
        assert cfg.model.classes == ("Car", "Pedestrian", "Cyclist")
    assert load_config(resolve_config_path("kitti")).optim.lr == 4e-3


def test_warmup_schedule():
    cfg = ExperimentConfig().optim
    cfg.warmup_iters, cfg.warmup_ratio = 10, 0.1
    s = WarmupSchedule(cfg, 110)
    assert s(0) == pytest.approx(0.1) and s(10) == pytest.approx(1.0) and s(110) == pytest.approx(cfg.min_lr_ratio)
    cfg.schedule = "step"
    s = WarmupSchedule(cfg, 100)
    assert s(50) == 1.0 and s(85) == pytest.approx(0.1) and s(95) == pytest.approx(0.01)


class _Kill(RuntimeError):
    pass


def _kill_at(n: int):
    def cb(trainer, iteration, record):
        if iteration == n:
            raise _Kill(f"killed after iteration {n}")

    return cb


def test_resume_after_kill_continues_the_same_loss_curve(tmp_path):
    kw = dict(num_batches=3, batch_size=1, height=32, width=64, max_objects=4, objects_per_image=2)
    cfg = tiny_cfg("train.max_iters=5", "train.ckpt_every=2")
    ref = Trainer(cfg, tmp_path / "ref", train_loader=FakeBatchLoader(**kw)).fit()
    assert ref["iterations"] == 5 and ref["epochs"] == 1
    with pytest.raises(_Kill):
        Trainer(cfg, tmp_path / "run", train_loader=FakeBatchLoader(**kw), callbacks=[_kill_at(3)]).fit()
    ck = torch.load(tmp_path / "run" / "last.pt", weights_only=True)  # tensors and plain values only
    assert ck["format_version"] == CHECKPOINT_VERSION and ck["iteration"] == 2 and ck["loader"] == {"epoch": 0, "position": 2}
    assert ck["scheduler"]["last_epoch"] == 2 and ck["optimizer"]["state"]
    Trainer(cfg, tmp_path / "run", train_loader=FakeBatchLoader(**kw)).fit(resume=tmp_path / "run" / "last.pt")
    a, b = read_log(tmp_path / "ref" / "log.jsonl"), read_log(tmp_path / "run" / "log.jsonl")
    assert sorted(a) == sorted(b) == list(range(1, 6))
    for it in range(1, 6):
        assert b[it] == pytest.approx(a[it], rel=1e-6, abs=1e-6), it
    wa = load_checkpoint(tmp_path / "ref" / "last.pt")["model"]
    wb = load_checkpoint(tmp_path / "run" / "last.pt")["model"]
    assert all(torch.allclose(wa[k].float(), wb[k].float(), atol=1e-6) for k in wa)
    assert (tmp_path / "run" / "config.yaml").is_file() and sorted(p.name for p in (tmp_path / "run").glob("iter_*.pt"))


def test_training_reduces_the_loss_on_a_fixed_batch(tmp_path):
    cfg = tiny_cfg("train.max_iters=20", "optim.lr=3e-3", "train.ckpt_every=0")
    loader = FakeBatchLoader(num_batches=1, fixed=True, batch_size=2, height=32, width=64, objects_per_image=2)
    Trainer(cfg, tmp_path, train_loader=loader).fit()
    log = read_log(tmp_path / "log.jsonl")
    assert log[20] < 0.5 * log[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker_weights(rank: int, world: int, port: int, out_dir: str) -> None:
    import torch.distributed as dist

    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        cfg = tiny_cfg("train.max_iters=3", "train.ckpt_every=0")
        loader = FakeBatchLoader(num_batches=3, rank=rank, batch_size=1, height=32, width=64, objects_per_image=2)
        trainer = Trainer(cfg, Path(out_dir) / "run", train_loader=loader)
        trainer.fit()
        torch.save(trainer.model.state_dict(), Path(out_dir) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_ddp_two_gloo_processes_end_with_identical_weights(tmp_path):
    mp.spawn(_ddp_worker_weights, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    w0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    w1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    init = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert init["iteration"] == 3 and init["world_size"] == 2
    for k in w0:
        assert torch.equal(w0[k], w1[k]), k
    # the ranks saw different data (rank-seeded batches) and still agree: gradients were all-reduced
    log = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["iter"] for r in log] == [1, 2, 3]


class _NaNOnRank:
    """A loader that poisons one batch (a NaN depth target) on one rank only."""

    def __init__(self, inner, rank: int, bad_rank: int, bad_position: int) -> None:
        self.inner, self.rank, self.bad_rank, self.bad_position = inner, rank, bad_rank, bad_position

    def __iter__(self):
        for i, batch in enumerate(self.inner):
            if self.rank == self.bad_rank and i == self.bad_position:
                batch = dict(batch)
                batch["depth"] = batch["depth"].clone().fill_(float("nan"))
            yield batch


def _ddp_worker_nan(rank: int, world: int, port: int, out_dir: str) -> None:
    import datetime

    import torch.distributed as dist

    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    # a short timeout: unmatched collectives (the per-rank decision) fail instead of hanging the suite
    dist.init_process_group("gloo", rank=rank, world_size=world, timeout=datetime.timedelta(seconds=60))
    try:
        cfg = tiny_cfg("train.max_iters=3", "train.ckpt_every=0")
        inner = FakeBatchLoader(num_batches=3, rank=rank, batch_size=1, height=32, width=64, objects_per_image=2)
        trainer = Trainer(cfg, Path(out_dir) / "run", train_loader=_NaNOnRank(inner, rank, bad_rank=1, bad_position=1))
        summary = trainer.fit()
        torch.save({"state": trainer.model.state_dict(), "skipped": summary["skipped_steps"],
                    "step": trainer.optimizer.state_dict()["state"][0]["step"]}, Path(out_dir) / f"rank{rank}.pt")  # fmt: skip
    finally:
        dist.destroy_process_group()


def test_ddp_nan_on_one_rank_skips_the_step_on_every_rank(tmp_path):
    mp.spawn(_ddp_worker_nan, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    # both ranks skipped iteration 2 (rank 0's loss was finite) and took the same 2 optimizer steps
    assert r0["skipped"] == r1["skipped"] == 1
    assert float(r0["step"]) == float(r1["step"]) == 2.0
    for k in r0["state"]:
        assert torch.equal(r0["state"][k], r1["state"][k]), k
        assert torch.isfinite(r0["state"][k].float()).all(), k


def test_checkpoint_is_fsynced_before_the_rename_and_the_directory_after(tmp_path, monkeypatch):
    from monojsg.train import checkpoint as ck

    events: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", str(dst)))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    target = tmp_path / "last.pt"
    ck.save_checkpoint(target, {"iteration": 1})
    kinds = [e[0] for e in events]
    assert kinds == ["fsync", "replace", "fsync"], events
    assert Path(events[0][1]).name.startswith(".last.pt.tmp")  # the temporary file's bytes first
    assert events[1][1] == str(target)
    assert Path(events[2][1]) == tmp_path.resolve()  # then the directory holding the new name
    assert ck.load_checkpoint(target)["iteration"] == 1 and not list(tmp_path.glob(".last.pt.tmp*"))


def test_amp_modes_resolve_and_bf16_trains_on_cpu(tmp_path):
    from monojsg.train.trainer import resolve_amp, resolve_channels_last

    cpu = torch.device("cpu")
    assert resolve_amp("auto", cpu) is None and resolve_amp(False, cpu) is None and resolve_amp(True, cpu) is None
    assert resolve_amp("bf16", cpu) == torch.bfloat16 and resolve_amp("fp16", cpu) == torch.float16
    with pytest.raises(ValueError, match="train.amp"):
        resolve_amp("fp8", cpu)
    assert not resolve_channels_last("auto", cpu) and resolve_channels_last("on", cpu)
    cfg = tiny_cfg("train.max_iters=3", "train.ckpt_every=0", "train.amp=bf16", "train.channels_last=on")
    loader = FakeBatchLoader(num_batches=3, batch_size=1, height=32, width=64, objects_per_image=2)
    trainer = Trainer(cfg, tmp_path, train_loader=loader)
    summary = trainer.fit()
    assert trainer.amp_dtype == torch.bfloat16 and summary["skipped_steps"] == 0
    assert len(trainer.step_times) == 3 and all(w >= 0 and s > 0 and n == 1 for w, s, n in trainer.step_times)
    log = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert all(math.isfinite(r["loss"]) and "data_wait_s" in r for r in log)
    # under autocast the heads' regressions stay float32 (a bf16 depth logit would step 1.6 % of z)
    model = trainer.model.eval()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(FakeBatchLoader(num_batches=1, batch_size=1, height=32, width=64).__iter__().__next__())
    assert out["depth"].dtype == torch.float32 and out["noc"].dtype == torch.float32
    assert out["features"].dtype == torch.bfloat16


def test_bench_train_reports_throughput_and_data_wait(tmp_path, capsys):
    from monojsg.cli import main

    out = tmp_path / "bench.json"
    sets = ["model.heads.head_conv=8", "model.backbone.channels=[8,8,16,16,32,32]", "data.batch_size=1",
            "data.loader.input_size=[32,64]", "data.loader.max_objects=4"]  # fmt: skip
    assert main(["bench", "train", "synth", "--fake", "--iters", "2", "--warmup", "1", "--threads", "1",
                 "--json", str(out), "--set", *sets]) == 0  # fmt: skip
    assert "it/s" in capsys.readouterr().out
    (row,) = json.loads(out.read_text())
    assert row["iters"] == 2 and row["iterations_per_s"] > 0 and row["samples_per_s"] == pytest.approx(row["iterations_per_s"])
    assert 0.0 <= row["data_wait_share"] < 1.0 and row["peak_rss_mb"] > 0 and row["amp_dtype"] == "float32"


def test_time_budget_stops_the_run_and_checkpoints(tmp_path):
    cfg = tiny_cfg("train.max_iters=50", "train.ckpt_every=0", "train.time_budget_s=0.001")
    loader = FakeBatchLoader(num_batches=5, batch_size=1, height=32, width=64, objects_per_image=2)
    summary = Trainer(cfg, tmp_path, train_loader=loader).fit()
    assert summary["stopped_by_time_budget"] and summary["iterations"] == 1
    assert load_checkpoint(tmp_path / "last.pt")["iteration"] == 1
