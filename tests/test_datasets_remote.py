"""Remote shards: the loader streams ``s3://`` (a real S3-compatible HTTP server), the bounded local cache."""

from __future__ import annotations

import multiprocessing as mp
import os
from pathlib import Path

import pytest
import torch
from monojsg.datasets import LoaderConfig, ShardCache, ShardFrames, StreamConfig, build_loader

from monojsg.schema import Manifest, ShardError, find_manifest
from monojsg.testing.shards import CountingProxy, upload_shards, write_synthetic_shards

torch.set_num_threads(1)
pytestmark = pytest.mark.filterwarnings("ignore:This DataLoader will create")

CFG = LoaderConfig(input_size=(64, 160))
NUM_FRAMES = 20


@pytest.fixture(scope="module")
def local_shards(tmp_path_factory):
    d = tmp_path_factory.mktemp("remote_src")
    write_synthetic_shards(d, NUM_FRAMES, frames_per_shard=5, row_group_frames=2, width=150, height=60, per_face=4)
    return d


def _order(loader, epoch=0):
    loader.set_epoch(epoch)
    return [(f, fl) for b in loader for f, fl in zip(b["frame_id"], b["flipped"].tolist())]


def _total_bytes(d) -> int:
    return sum((d / s.file).stat().st_size for s in Manifest.read(d).shards)


def _footer_len(path) -> int:
    with open(path, "rb") as f:
        f.seek(-8, 2)
        return int.from_bytes(f.read(4), "little") + 8


def test_loader_streams_shards_from_s3(local_shards, s3_env):
    _, bucket = s3_env
    uri = upload_shards(local_shards, f"{bucket}/kitti-train")
    local = build_loader(local_shards, CFG, batch_size=3, num_workers=2, seed=2, drop_last=False)  # the same topology
    remote = build_loader(uri, CFG, batch_size=3, num_workers=2, seed=2, drop_last=False)  # range reads, no cache
    assert remote.dataset.source.files[0].uri == f"{uri}/shard-00000.parquet"
    expected = _order(local, 1)
    assert _order(remote, 1) == expected
    assert sorted(f for f, _ in expected) == [f"{i:06d}" for i in range(NUM_FRAMES)]
    frames, ref = ShardFrames(uri, CFG), ShardFrames(local_shards, CFG)  # map-style access on the URI too
    assert frames.frame_ids == ref.frame_ids
    torch.testing.assert_close(frames[7]["heatmap"], ref[7]["heatmap"])


def test_cache_reads_each_shard_once_over_http(local_shards, s3_env, tmp_path, monkeypatch):
    server, bucket = s3_env
    uri = upload_shards(local_shards, f"{bucket}/cached")
    total = _total_bytes(local_shards)
    with CountingProxy("127.0.0.1", server.port) as proxy:
        monkeypatch.setenv("AWS_ENDPOINT_URL", proxy.endpoint)
        sc = StreamConfig(cache_dir=str(tmp_path / "cache"), cache_bytes=10 * total)
        loader = build_loader(uri, CFG, batch_size=4, num_workers=2, seed=1, drop_last=False, stream=sc)
        footers = proxy.bytes_down
        first = _order(loader, 0)
        epoch0 = proxy.bytes_down - footers
        assert total <= epoch0 <= 1.1 * total  # every shard downloaded once for 2 workers, no more
        proxy.reset()
        assert _order(loader, 1) != first and proxy.bytes_down == 0  # warm: nothing over the wire
        cached = sorted(p.name for p in (tmp_path / "cache").glob("*.parquet"))
        assert len(cached) == len(Manifest.read(local_shards).shards)
        # construction: the manifest and two exact range reads per footer (+ HTTP headers, < 2 KiB a request)
        shards = Manifest.read(local_shards).shards
        exact = Path(find_manifest(local_shards)).stat().st_size + sum(_footer_len(local_shards / s.file) for s in shards)
        assert exact <= footers <= exact + 2048 * (1 + 3 * len(shards))


def test_cache_is_bounded_lru_and_checks_sha256(local_shards, s3_env, tmp_path):
    _, bucket = s3_env
    uri = upload_shards(local_shards, f"{bucket}/lru")
    m = Manifest.read(local_shards)
    sizes = [(local_shards / s.file).stat().st_size for s in m.shards]
    cache = ShardCache(tmp_path / "c", max_bytes=2 * max(sizes) + 10)
    paths = [cache.get(f"{uri}/{s.file}", s.sha256, n) for s, n in zip(m.shards, sizes)]
    assert all(p is not None for p in paths)
    assert cache.used_bytes() <= cache.max_bytes
    held = {p.name for p in (tmp_path / "c").glob("*.parquet")}
    assert held == {paths[-2].name, paths[-1].name}  # the least recently used went first
    assert paths[-1].read_bytes() == (local_shards / m.shards[-1].file).read_bytes()
    assert cache.get(f"{uri}/{m.shards[0].file}", m.shards[0].sha256, 10**9) is None  # larger than the cache
    bad = m.shards[0]
    with pytest.raises(ShardError, match=r"shard-00000\.parquet: sha256 .* does not match"):
        cache.get(f"{uri}/{bad.file}", "0" * 64, sizes[0])
    assert not list((tmp_path / "c").glob("*.part"))


def _fetch(args):
    cache_dir, uri, sha, size, env = args
    os.environ.update(env)
    c = ShardCache(cache_dir, max_bytes=10 * size)
    p = c.get(uri, sha, size)
    return str(p), c.downloaded_bytes


def test_cache_shared_by_processes_downloads_once(local_shards, s3_env, tmp_path):
    server, bucket = s3_env
    uri = upload_shards(local_shards, f"{bucket}/shared")
    entry = Manifest.read(local_shards).shards[1]
    size = (local_shards / entry.file).stat().st_size
    args = (str(tmp_path / "c"), f"{uri}/{entry.file}", entry.sha256, size, server.env())
    with mp.get_context("fork").Pool(3) as pool:
        got = pool.map(_fetch, [args] * 3)
    assert len({p for p, _ in got}) == 1
    assert sum(n for _, n in got) == size  # one process downloaded, the others waited and reused it
    assert open(got[0][0], "rb").read() == (local_shards / entry.file).read_bytes()
