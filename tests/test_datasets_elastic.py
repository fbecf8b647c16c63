"""Canonical partitions: each row group read by one process, the order a pure function of (seed, epoch,
manifest, C), and a state saved on one (ranks × workers × batch) resuming exactly on another."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from monojsg.datasets import (
    LoaderConfig,
    ShardStream,
    StreamConfig,
    Topology,
    build_loader,
    distinct_per_batch,
    epoch_plan,
    rank_correlation,
    rank_schedule,
    worker_positions,
)
from monojsg.datasets.plan import max_open, process_positions, zero_offsets

from monojsg.testing.shards import write_synthetic_shards

torch.set_num_threads(1)
pytestmark = pytest.mark.filterwarnings("ignore:This DataLoader will create")

CFG = LoaderConfig(input_size=(64, 160))
NUM_FRAMES = 45  # 6 shards (8 × 5 + 5), row groups of 3: uneven everywhere
PARTS = 24  # divisible by 1, 2, 3, 4, 6, 8
SC = StreamConfig(canonical_partitions=PARTS)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    d = tmp_path_factory.mktemp("elastic")
    write_synthetic_shards(d, NUM_FRAMES, frames_per_shard=8, row_group_frames=3, width=150, height=60, per_face=4)
    return d


def _loaders(shards, world_size, num_workers, batch_size, equal_ranks=False, stream=SC, cfg=CFG):
    return [build_loader(shards, cfg, batch_size=batch_size, num_workers=num_workers, shuffle=True, seed=5,
                         drop_last=False, rank=r, world_size=world_size, equal_ranks=equal_ranks, stream=stream)
            for r in range(world_size)]  # fmt: skip


def _run(loaders, epoch, state=None, stop=None):
    """Step the ranks in lockstep; returns per rank [(frame, flipped)] and rank 0's state at ``stop``."""
    its = []
    for ld in loaders:
        if state is not None:
            ld.load_state_dict(state)
        ld.set_epoch(epoch)
        its.append(iter(ld))
    per_rank: list[list[tuple[str, bool]]] = [[] for _ in loaders]
    saved, step = None, 0
    while True:
        got = False
        for r, it in enumerate(its):
            b = next(it, None)
            if b is not None:
                got = True
                per_rank[r].extend(zip(b["frame_id"], b["flipped"].tolist()))
        if not got:
            break
        step += 1
        if stop is not None and step == stop:
            saved = json.loads(json.dumps(loaders[0].state_dict()))  # a checkpoint round trip
            break
    return per_rank, saved


def _planned(ds: ShardStream, topo: Topology, offsets, rank: int) -> list[str]:
    """The frames rank ``rank`` yields, from the plan alone: its batches in DataLoader order."""
    plan = ds.plan()
    out = []
    for w, lo, hi in rank_schedule(plan, offsets, topo, rank):
        pos = process_positions(plan, offsets, topo.process(rank, w), topo.processes)[lo:hi]
        out += [f"{i:06d}" for i in plan.sequence[pos]]
    return out


@pytest.fixture(scope="module")
def uninterrupted(shards):
    (order,), _ = _run(_loaders(shards, 1, 0, 4), epoch=1)
    return order


def test_one_process_yields_the_global_sequence(shards, uninterrupted):
    ids = [f for f, _ in uninterrupted]
    assert sorted(ids) == [f"{i:06d}" for i in range(NUM_FRAMES)]
    ds = ShardStream(shards, CFG, seed=5, rank=0, world_size=1, normalize=False, stream=SC)
    assert ids == [f"{i:06d}" for i in ds.sequence(1)]  # the pure sequence of (seed, epoch, manifest, C)
    other = ShardStream(shards, CFG, seed=5, rank=0, world_size=1, normalize=False, stream=dataclasses.replace(SC, canonical_partitions=8))
    assert not np.array_equal(other.sequence(1), ds.sequence(1))  # C is part of its identity


@pytest.mark.parametrize("topo", [(2, 2, 4), (3, 1, 2), (1, 3, 5), (2, 3, 4)], ids=lambda t: "x".join(map(str, t)))
def test_every_topology_delivers_its_partitions_of_the_same_sequence(shards, uninterrupted, topo):
    world, workers, batch = topo
    loaders = _loaders(shards, world, workers, batch)
    per_rank, _ = _run(loaders, epoch=1)
    flips = dict(uninterrupted)
    got = [x for r in per_rank for x in r]
    assert sorted(got) == sorted(uninterrupted)  # every frame once, with the same flip
    assert all(flips[f] == fl for f, fl in got)
    ds = loaders[0].dataset
    T = Topology(world, workers, batch, False, False)
    for r in range(world):
        assert [f for f, _ in per_rank[r]] == _planned(ds, T, zero_offsets(ds.plan()), r)  # emitted = the plan
    # each partition's frames come in the order of the global sequence, on whatever process owns it
    plan, pos_of = ds.plan(1), {f"{i:06d}": p for p, i in enumerate(ds.sequence(1))}
    for c in range(PARTS):
        mine = [pos_of[f] for r in per_rank for f, _ in r if plan.partition[pos_of[f]] == c]
        assert mine == sorted(mine)


@pytest.mark.parametrize("chain", [((1, 2, 4, 3), (2, 1, 4, 2), (4, 2, 4, None)), ((2, 2, 4, 2), (3, 1, 3, 1), (1, 3, 5, None))],
                         ids=["1x2-2x1-4x2", "2x2-3x1-1x3"])  # fmt: skip
def test_resume_across_topologies_neither_skips_nor_repeats(shards, uninterrupted, chain):
    state, got = None, []
    for world, workers, batch, stop in chain:
        loaders = _loaders(shards, world, workers, batch)
        if state is not None:
            before = state["position"]
        per_rank, new = _run(loaders, epoch=1, state=state, stop=stop)
        got += [x for r in per_rank for x in r]
        if stop is not None:
            assert new["position"] == len(got) and len(new["offsets"]) == PARTS  # mid-epoch, mid-row-group
            assert state is None or new["position"] > before
            state = new
    assert sorted(got) == sorted(uninterrupted)  # the same frames and flips: none skipped, none repeated


def test_equal_ranks_keeps_lockstep_after_an_elastic_resume(shards):
    _, state = _run(_loaders(shards, 2, 2, 4, equal_ranks=True), epoch=1, stop=2)
    loaders = _loaders(shards, 3, 1, 4, equal_ranks=True)
    counts = []
    for ld in loaders:
        ld.load_state_dict(state)
        ld.set_epoch(1)
        counts.append(sum(1 for _ in ld))
    assert len(set(counts)) == 1  # every rank the same number of batches: DDP steps in lockstep
    assert counts[0] == len(loaders[0].dataset.schedule(np.asarray(state["offsets"]))) > 0


def test_a_topology_that_does_not_divide_the_partitions_is_refused(shards):
    ld = _loaders(shards, 1, 0, 4, stream=StreamConfig(canonical_partitions=8))[0]
    state = ld.state_dict()
    other = build_loader(shards, CFG, batch_size=4, num_workers=3, seed=5, stream=StreamConfig(canonical_partitions=8))
    with pytest.raises(ValueError, match=r"1 rank\(s\) x 3 worker\(s\) = 3 reading processes do not divide .* 8"):
        iter(other)
    auto = build_loader(shards, CFG, batch_size=4, num_workers=3, seed=5)  # chooses 8 x 3 ... but the state says 8
    with pytest.raises(ValueError, match="do not divide"):
        auto.load_state_dict(state)


def test_sequence_mixes_segments_and_forgets_storage_order():
    # Waymo-like: 16 segments (one shard each) of 64 frames, row groups of 16 consecutive frames
    rows = np.full(16 * 4, 16)
    shard = np.repeat(np.arange(16), 4)
    seg = np.repeat(shard, rows)
    plan = epoch_plan(shard, rows, seed=0, epoch=0, shuffle=True, partitions=16)
    assert np.array_equal(np.sort(plan.sequence), np.arange(rows.sum()))
    assert abs(rank_correlation(plan.sequence)) < 0.3
    for topo in (Topology(1, 2, 8, True), Topology(2, 1, 8, True)):  # 8 partitions per process
        for r in range(topo.world_size):
            for w in range(topo.workers):
                pos = worker_positions(plan, zero_offsets(plan), topo, r, w)
                assert distinct_per_batch(seg[plan.sequence[pos]], 8) >= 7.0
    one = epoch_plan(shard, rows, seed=0, epoch=0, shuffle=True, partitions=16)
    pos = worker_positions(one, zero_offsets(one), Topology(4, 4, 8, True), 0, 0)  # 1 partition per process
    assert distinct_per_batch(seg[one.sequence[pos]], 8) < 1.5  # one row group at a time
    assert np.array_equal(plan.sequence, one.sequence)
    assert not np.array_equal(plan.sequence, epoch_plan(shard, rows, 0, 1, True, 16).sequence)


def test_a_process_holds_about_c_over_p_row_groups_and_reads_each_once():
    rows = np.tile([16] * 12 + [6], 20)  # 20 Waymo-like segments of 198 frames, row groups of 16 (+ a short last one)
    shard = np.repeat(np.arange(20), 13)
    rg_of = np.repeat(np.arange(len(rows)), rows)
    for C in (8, 24):
        plan = epoch_plan(shard, rows, seed=3, epoch=0, shuffle=True, partitions=C)
        assert plan.sizes.max() - plan.sizes.min() <= 16  # balanced within one row group
        for world, workers, batch in ((1, 2, 8), (2, 2, 8), (4, 2, 4)):
            topo = Topology(world, workers, batch, True, True)
            owner = {}
            for r in range(world):
                for w in range(workers):
                    pos = worker_positions(plan, zero_offsets(plan), topo, r, w)
                    groups = rg_of[plan.sequence[pos]]
                    assert max_open(groups) <= C // topo.processes
                    for g in np.unique(groups):
                        assert owner.setdefault(int(g), (r, w)) == (r, w)  # one reader per row group


def test_fewer_row_groups_than_partitions_still_fills_every_partition():
    plan = epoch_plan(np.array([0, 1]), np.array([5, 3]), seed=0, epoch=0, shuffle=True, partitions=6)
    assert plan.sizes.min() >= 1 and plan.sizes.sum() == 8
    still = epoch_plan(np.array([0, 1]), np.array([5, 3]), seed=0, epoch=0, shuffle=False, partitions=6)
    assert np.array_equal(still.sequence, np.arange(8)) and still.sizes.min() >= 1


def test_resume_rejects_another_sequence_or_shard_set(shards, tmp_path):
    ld = _loaders(shards, 1, 0, 4)[0]
    state = ld.state_dict()
    assert state["canonical_partitions"] == PARTS and len(state["manifest_digest"]) == 32
    other = build_loader(shards, CFG, batch_size=4, num_workers=0, seed=5, stream=StreamConfig(canonical_partitions=12))
    with pytest.raises(ValueError, match=f"canonical_partitions={PARTS}"):
        other.load_state_dict(state)
    with pytest.raises(ValueError, match="seed=5"):
        build_loader(shards, CFG, batch_size=4, num_workers=0, seed=6, stream=SC).load_state_dict(state)
    with pytest.raises(ValueError, match="no per-partition 'offsets'"):
        ld.load_state_dict({"epoch": 0, "position": 3})
    # the same layout (frames, shards, row groups), other content: another shard set
    twin = tmp_path / "twin"
    write_synthetic_shards(twin, NUM_FRAMES, frames_per_shard=8, row_group_frames=3, width=150, height=60, per_face=4, seed=9)
    with pytest.raises(ValueError, match=r"another shard set \(manifest digest .*twin.*checksums differ"):
        build_loader(twin, CFG, batch_size=4, num_workers=0, seed=5, stream=SC).load_state_dict(state)


def _frame_id(rec, rng):
    return {"frame_id": rec.frame_id}


def test_waymo_like_batches_mix_segments_and_rows_are_read_once(tmp_path):
    from monojsg.datasets import ShardLoader

    from monojsg.testing.shards import write_segment_shards

    m = write_segment_shards(tmp_path, 16, 32, row_group_frames=16, width=120, height=40, per_face=2)
    segment = {f: si for si, s in enumerate(m.shards) for f in s.frame_ids}
    ds = ShardStream(tmp_path, CFG, seed=0, rank=0, world_size=1, transform=_frame_id)  # default M, B
    loader = ShardLoader(ds, batch_size=8, num_workers=2, drop_last=True)
    assert ds.partitions == 16  # M = 8 partitions per process × 2 workers
    batches = [b["frame_id"] for b in loader]
    assert len(batches) == 16 * 32 // 8
    assert np.mean([len({segment[f] for f in b}) for b in batches]) >= 6
    assert [f for b in batches for f in b] == _planned(ds, ds.topology(), zero_offsets(ds.plan()), 0)  # emitted = the plan
    counters = ds.read_counters()  # the workers' own counts of what they read
    assert [c["samples"] for c in counters] == [256, 256]
    assert sum(c["row_groups"] for c in counters) == 32 and sum(c["rows_decoded"] for c in counters) == 512
    assert sum(c["bytes_read"] for c in counters) == ds.row_group_bytes().sum()  # each row group's columns once


def test_same_frame_same_augmentation_on_any_topology(shards):
    cfg = dataclasses.replace(CFG, photometric=True)
    images = []
    for world, workers in ((1, 0), (2, 2)):
        out = {}
        for ld in _loaders(shards, world, workers, 4, cfg=cfg):
            ld.normalize = False
            ld.set_epoch(2)
            for b in ld:
                out.update({f: (bool(fl), img.clone()) for f, fl, img in zip(b["frame_id"], b["flipped"], b["image"])})
        images.append(out)
    assert images[0].keys() == images[1].keys() and len(images[0]) == NUM_FRAMES
    assert {f for f, (fl, _) in images[0].items() if fl} not in (set(), set(images[0]))
    for f, (fl, img) in images[0].items():  # flip and photometric jitter from rng(seed, epoch, frame)
        assert images[1][f][0] == fl and torch.equal(images[1][f][1], img)


def test_bench_loader_prints_shuffle_remote_and_floor(tmp_path):
    pytest.importorskip("moto")
    from monojsg.bench.loader import bench_loader

    lines: list[str] = []
    res = bench_loader(None, workers=1, batch_size=4, seconds=0.2, rounds=1, grow=2, cpu_samples=8, repeat=1,
                       synthetic_segments=4, segment_frames=16, local_s3=True, latency_ms=5, simulate_ranks=2,
                       stream=StreamConfig(shuffle_row_groups=4), log=lines.append)  # fmt: skip
    text = "\n".join(lines)
    assert "distinct segments per batch" in text and "peak RSS per worker" in text and "x local" in text
    assert res["shuffle"]["distinct_segments_per_batch"] >= 3.5  # 4 segments, 4 partitions per process
    amp = res["amplification"]
    for key in ("run_1x1", "run_2x1"):  # read for real: every row group once, whole
        assert amp[key]["bytes_x"] == pytest.approx(1.0, abs=0.01) and amp[key]["rows_x"] == 1.0
        assert amp[key]["per_process"] == amp[key.replace("run", "plan")]["per_process"]  # the counters agree with the plan
    assert amp["plan_2x1"]["previous_loader"]["rows_x"] > 1.5
    assert res["remote"]["cold_vs_local"] > 0 and res["remote"]["latency_ms"] == 5
    assert res["remote"]["cold_cache"]["vs_total"] < 1.1 and res["remote"]["no_cache"]["bytes"] > 0
    assert res["loader_uint8_vs_decode_only"] > 0 and res["row_group_memory"]["frames_per_row_group"] == 16


def _pid(rec, rng):
    import os

    return {"frame_id": rec.frame_id, "pid": torch.tensor(os.getpid())}


def test_workers_persist_across_epochs_and_follow_set_epoch(shards):
    from monojsg.datasets import ShardLoader

    ds = ShardStream(shards, CFG, seed=5, rank=0, world_size=1, transform=_pid)
    loader = ShardLoader(ds, batch_size=4, num_workers=2)
    pids, orders = [], []
    for epoch in (0, 1, 0):
        loader.set_epoch(epoch)
        batches = list(loader)
        pids.append({int(p) for b in batches for p in b["pid"]})
        orders.append([f for b in batches for f in b["frame_id"]])
    assert len(pids[0]) == 2 and pids[0] == pids[1] == pids[2]  # the same two worker processes
    ds.set_epoch(1)
    assert orders[1] == _planned(ds, ds.topology(), zero_offsets(ds.plan()), 0)
    assert orders[2] == orders[0] != orders[1]


def test_training_loader_normalises_on_cuda_by_default(shards, monkeypatch):
    from monojsg.train import data
    from monojsg.train.config import ExperimentConfig
    from monojsg.train.distributed import DistInfo

    cfg = ExperimentConfig()
    cfg.data.train_shards = str(shards)
    cfg.data.loader = {"input_size": [64, 160], "shuffle_row_groups": 3, "shuffle_buffer": 5}
    cfg.data.num_workers = 0
    loader = data.build_loader(cfg, "train", DistInfo())
    assert loader.device is None and loader.dataset.stream.shuffle_row_groups == 3
    assert loader.dataset.stream.shuffle_buffer == 5 and loader.dataset.partitions == 3
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    loader = data.build_loader(cfg, "train", DistInfo(rank=0, world_size=1, local_rank=1))
    assert loader.device == torch.device("cuda", 1)  # the uint8 image is normalised on the GPU
    cfg.data.loader = {**cfg.data.loader, "normalize_on_device": False}
    assert data.build_loader(cfg, "train", DistInfo()).device is None
