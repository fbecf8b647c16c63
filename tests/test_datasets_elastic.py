"""Topology-free order: a state saved on one (ranks × workers × batch) resumes on another with the same global order."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from monojsg.datasets import (
    LoaderConfig,
    ShardStream,
    build_loader,
    distinct_per_batch,
    epoch_sequence,
    rank_batches,
    rank_correlation,
)

from monojsg.testing.shards import write_synthetic_shards

torch.set_num_threads(1)
pytestmark = pytest.mark.filterwarnings("ignore:This DataLoader will create")

CFG = LoaderConfig(input_size=(64, 160))
NUM_FRAMES = 45  # 6 shards (8 × 5 + 5), row groups of 3: uneven everywhere


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    d = tmp_path_factory.mktemp("elastic")
    write_synthetic_shards(d, NUM_FRAMES, frames_per_shard=8, row_group_frames=3, width=150, height=60, per_face=4)
    return d


def _loaders(shards, world_size, num_workers, batch_size, equal_ranks=False):
    return [build_loader(shards, CFG, batch_size=batch_size, num_workers=num_workers, shuffle=True, seed=5,
                         drop_last=False, rank=r, world_size=world_size, equal_ranks=equal_ranks)
            for r in range(world_size)]  # fmt: skip


def _run(loaders, epoch, state=None, stop=None):
    """Step the ranks in lockstep; returns the global order [(frame, flipped)] and rank 0's state at ``stop``."""
    its = []
    for ld in loaders:
        if state is not None:
            ld.load_state_dict(state)
        ld.set_epoch(epoch)
        its.append(iter(ld))
    order, saved, step = [], None, 0
    while True:
        got = False
        for it in its:
            b = next(it, None)
            if b is not None:
                got = True
                order.extend(zip(b["frame_id"], b["flipped"].tolist()))
        if not got:
            break
        step += 1
        if stop is not None and step == stop:
            saved = json.loads(json.dumps(loaders[0].state_dict()))
            break
    return order, saved


@pytest.fixture(scope="module")
def uninterrupted(shards):
    order, _ = _run(_loaders(shards, 1, 0, 4), epoch=1)
    return order


def test_global_order_is_the_same_on_every_topology(shards, uninterrupted):
    ids = [f for f, _ in uninterrupted]
    assert sorted(ids) == [f"{i:06d}" for i in range(NUM_FRAMES)]
    ds = ShardStream(shards, CFG, seed=5, rank=0, world_size=1, normalize=False)
    assert ids == [f"{i:06d}" for i in ds.sequence(1)]  # the pure sequence of (seed, epoch)
    for world, workers, batch in ((2, 2, 4), (3, 1, 2)):
        order, _ = _run(_loaders(shards, world, workers, batch), epoch=1)
        assert order == uninterrupted  # same frames, order and flips


@pytest.mark.parametrize("new", [(3, 1, 4), (1, 3, 4), (3, 1, 3), (1, 3, 5)], ids=lambda t: "x".join(map(str, t)))
def test_resume_on_another_topology_continues_the_global_order(shards, uninterrupted, new):
    head, state = _run(_loaders(shards, 2, 2, 4), epoch=1, stop=3)  # 2 ranks × 2 workers, batch 4
    assert state["position"] == 3 * 2 * 4 and len(head) == 24
    world, workers, batch = new  # another world size / worker count, and a batch-size change
    tail, _ = _run(_loaders(shards, world, workers, batch), epoch=1, state=state)
    assert head + tail == uninterrupted
    assert sorted(f for f, _ in head + tail) == [f"{i:06d}" for i in range(NUM_FRAMES)]


def test_equal_ranks_keeps_lockstep_after_an_elastic_resume(shards, uninterrupted):
    head, state = _run(_loaders(shards, 2, 2, 4, equal_ranks=True), epoch=1, stop=2)
    loaders = _loaders(shards, 3, 1, 4, equal_ranks=True)
    counts = []
    for ld in loaders:
        ld.load_state_dict(state)
        ld.set_epoch(1)
        counts.append(sum(len(b["frame_id"]) for b in ld))
    assert len(set(counts)) == 1  # every rank the same number of samples: DDP steps in lockstep
    rest = NUM_FRAMES - 16
    assert counts[0] == 4 * (rest // 12) + (rest % 12) // 3  # full steps of 3 × 4, the tail cut to a multiple of 3


def test_split_rule_covers_the_rest_exactly():
    for total, start, world, batch, equal in ((45, 8, 3, 4, False), (45, 0, 2, 5, True), (7, 3, 4, 2, False)):
        got = np.concatenate([np.arange(a, b) for r in range(world)
                              for a, b in rank_batches(total, start, r, world, batch, equal, False)])  # fmt: skip
        if equal:
            assert len(got) == (total - start) - ((total - start) % (world * batch)) % world
        else:
            assert np.array_equal(np.sort(got), np.arange(start, total))


def test_sequence_mixes_segments_and_forgets_storage_order():
    # Waymo-like: 16 segments (one shard each) of 64 frames, row groups of 16 consecutive frames
    rows = np.full(16 * 4, 16)
    shard = np.repeat(np.arange(16), 4)
    seq = epoch_sequence(shard, rows, seed=0, epoch=0, shuffle=True, lanes=8, block=0)
    assert np.array_equal(np.sort(seq), np.arange(rows.sum()))
    assert distinct_per_batch(np.repeat(shard, rows)[seq], 8) >= 7.0
    assert abs(rank_correlation(seq)) < 0.3
    one = epoch_sequence(shard, rows, seed=0, epoch=0, shuffle=True, lanes=1, block=0)
    assert distinct_per_batch(np.repeat(shard, rows)[one], 8) < 1.5  # one row group at a time
    assert np.array_equal(seq, epoch_sequence(shard, rows, seed=0, epoch=0, shuffle=True, lanes=8, block=0))
    assert not np.array_equal(seq, epoch_sequence(shard, rows, seed=0, epoch=1, shuffle=True, lanes=8, block=0))


def test_a_worker_holds_at_most_m_row_groups():
    from monojsg.datasets.plan import max_open, positions, worker_batches

    rows = np.tile([16] * 12 + [6], 20)  # 20 Waymo-like segments of 198 frames, row groups of 16 (+ a short last one)
    shard = np.repeat(np.arange(20), 13)
    rg_of = np.repeat(np.arange(len(rows)), rows)
    for lanes in (4, 8, 16):
        seq = epoch_sequence(shard, rows, seed=3, epoch=0, shuffle=True, lanes=lanes, block=0)
        assert max_open(rg_of[seq]) == lanes
        for world, workers, batch in ((1, 2, 8), (2, 2, 8), (4, 3, 4)):
            for r in range(world):
                for w in range(workers):
                    mine = worker_batches(rank_batches(len(seq), 0, r, world, batch, True, True), w, workers)
                    assert max_open(rg_of[seq[positions(mine)]]) <= lanes


def test_resume_rejects_another_sequence(shards):
    ld = _loaders(shards, 1, 0, 4)[0]
    state = ld.state_dict()
    other = build_loader(shards, CFG, batch_size=4, num_workers=0, seed=5, shuffle_row_groups=2)
    with pytest.raises(ValueError, match="shuffle_row_groups=8"):
        other.load_state_dict(state)
    with pytest.raises(ValueError, match="no 'position'"):
        ld.load_state_dict({"epoch": 0, "batches_consumed": 3})


def _frame_id(rec, rng):
    return {"frame_id": rec.frame_id}


def test_waymo_like_batches_mix_segments(tmp_path):
    from monojsg.datasets import ShardLoader

    from monojsg.testing.shards import write_segment_shards

    m = write_segment_shards(tmp_path, 16, 32, row_group_frames=16, width=120, height=40, per_face=2)
    segment = {f: si for si, s in enumerate(m.shards) for f in s.frame_ids}
    ds = ShardStream(tmp_path, CFG, seed=0, rank=0, world_size=1, transform=_frame_id)  # default M, B
    loader = ShardLoader(ds, batch_size=8, num_workers=2, drop_last=True)
    batches = [b["frame_id"] for b in loader]
    assert len(batches) == 16 * 32 // 8
    assert np.mean([len({segment[f] for f in b}) for b in batches]) >= 6
    assert [f for b in batches for f in b] == [f"{i:06d}" for i in ds.sequence(0)]  # emitted = the plan


def test_bench_loader_prints_shuffle_remote_and_floor(tmp_path):
    pytest.importorskip("moto")
    from monojsg.bench.loader import bench_loader

    lines: list[str] = []
    res = bench_loader(None, workers=1, batch_size=4, seconds=0.2, rounds=1, grow=2, cpu_samples=8, repeat=1,
                       synthetic_segments=4, segment_frames=16, local_s3=True, log=lines.append)  # fmt: skip
    text = "\n".join(lines)
    assert "distinct segments per batch" in text and "peak RSS per worker" in text and "x local" in text
    assert res["shuffle"]["distinct_segments_per_batch"] >= 3.5  # 4 segments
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
    assert orders[1] == [f"{i:06d}" for i in ds.sequence(1)] and orders[2] == orders[0] != orders[1]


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
    assert loader.dataset.stream.shuffle_buffer == 5
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    loader = data.build_loader(cfg, "train", DistInfo(rank=0, world_size=1, local_rank=1))
    assert loader.device == torch.device("cuda", 1)  # the uint8 image is normalised on the GPU
    cfg.data.loader = {**cfg.data.loader, "normalize_on_device": False}
    assert data.build_loader(cfg, "train", DistInfo()).device is None
