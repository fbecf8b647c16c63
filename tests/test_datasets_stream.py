"""The streaming loader: DDP × worker partition, exact mid-epoch resume, clean errors, real KITTI shards."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from monojsg.datasets import (
    LoaderConfig,
    ShardFrames,
    ShardLoader,
    ShardStream,
    TargetBuilder,
    build_loader,
    collate,
)
from monojsg.datasets.targets import normalize_batch
from monojsg.preprocessing.kitti import preprocess_kitti

from monojsg.geometry import flip_image, noc_to_camera, project
from monojsg.schema import SCHEMA_VERSION_KEY, Manifest, ShardEntry, ShardError, find_manifest, write_shard
from monojsg.testing.shards import make_frame_record, write_synthetic_shards

torch.set_num_threads(1)
pytestmark = pytest.mark.filterwarnings("ignore:This DataLoader will create")

CFG = LoaderConfig(input_size=(96, 320))
NUM_FRAMES = 21  # 3 shards (8, 8, 5), row groups of 3: uneven everywhere


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    d = tmp_path_factory.mktemp("shards")
    write_synthetic_shards(d, NUM_FRAMES, frames_per_shard=8, row_group_frames=3, width=310, height=94, per_face=20)
    return d


def _ids(loader) -> list[tuple[str, bool]]:
    out = []
    for batch in loader:
        out.extend(zip(batch["frame_id"], batch["flipped"].tolist()))
    return out


def test_two_ranks_two_workers_see_every_frame_once(shards):
    seen: list[str] = []
    for rank in range(2):
        ds = ShardStream(shards, CFG, shuffle=True, seed=7, rank=rank, world_size=2, equal_ranks=False, normalize=False)
        loader = ShardLoader(ds, batch_size=4, num_workers=2)
        ids = [f for f, _ in _ids(loader)]
        assert len(ids) == len(ds) == len(set(ids))
        seen += ids
    assert sorted(seen) == [f"{i:06d}" for i in range(NUM_FRAMES)]
    assert Counter(seen).most_common(1)[0][1] == 1


def test_equal_ranks_and_epochs(shards):
    per_rank = []
    for rank in range(2):
        ds = ShardStream(shards, CFG, seed=7, rank=rank, world_size=2, normalize=False)  # equal_ranks by default
        assert len(ds) == NUM_FRAMES // 2
        per_rank.append([s["frame_id"] for s in ds])
    assert len(per_rank[0]) == len(per_rank[1]) == NUM_FRAMES // 2
    assert not set(per_rank[0]) & set(per_rank[1])
    ds = ShardStream(shards, CFG, seed=7, rank=0, world_size=1, normalize=False)
    e0 = [s["frame_id"] for s in ds]
    ds.set_epoch(1)
    e1 = [s["frame_id"] for s in ds]
    assert sorted(e0) == sorted(e1) and e0 != e1
    ds.set_epoch(0)
    assert [s["frame_id"] for s in ds] == e0  # a pure function of (seed, epoch)


@pytest.mark.parametrize("num_workers,batch_size,stop", [(2, 5, 3), (2, 5, 4), (0, 4, 2), (3, 2, 9)])
def test_resume_mid_epoch_gives_the_remaining_sequence(shards, num_workers, batch_size, stop):
    def make():
        return build_loader(shards, CFG, batch_size=batch_size, num_workers=num_workers, shuffle=True, seed=3,
                            drop_last=False, rank=0, world_size=1)

    full_loader = make()
    full_loader.set_epoch(2)
    full = _ids(full_loader)
    assert len(full) == NUM_FRAMES and len({f for f, _ in full}) == NUM_FRAMES
    assert {fl for _, fl in full} == {True, False}  # flips happen, and are replayed exactly

    loader = make()
    loader.set_epoch(2)
    head = []
    for i, batch in enumerate(loader):
        head.extend(zip(batch["frame_id"], batch["flipped"].tolist()))
        if i + 1 == stop:
            state = loader.state_dict()
            break
    state = json.loads(json.dumps(state))  # a checkpoint round trip
    assert state["position"] == stop * batch_size
    resumed = make()
    resumed.load_state_dict(state)
    resumed.set_epoch(2)  # the training loop's usual call keeps the pending resume
    tail = _ids(resumed)
    assert head + tail == full
    again = _ids(resumed)  # the next pass starts the epoch from the beginning
    assert again == full


def test_loader_normalises_like_the_sample_builder(shards):
    frames = ShardFrames(shards, CFG)
    loader = build_loader(shards, CFG, batch_size=3, num_workers=1, shuffle=False)  # shared-memory batch
    batch = next(iter(loader))
    ref = collate([frames[i] for i in range(3)])
    assert batch["frame_id"] == ref["frame_id"] == ["000000", "000001", "000002"]
    assert batch["image"].dtype == torch.float32
    torch.testing.assert_close(batch["image"], ref["image"], atol=1e-5, rtol=0)
    for k in ("heatmap", "indices", "noc_map", "fg_obj", "boxes3d", "mask", "P2"):
        torch.testing.assert_close(batch[k], ref[k])
    assert batch["heatmap"].shape == (3, 3, 24, 80) and batch["noc_map"].shape == (3, 3, 24, 80)
    assert batch["mask"].shape == (3, CFG.max_objects) and batch["num_objects"].tolist() == [3, 3, 3]
    raw = frames.builder.augment(frames.record(0)).image.astype(np.float64)  # RGB content, uint8
    expected = (raw[10, 20] / 255 - np.array(CFG.mean)) / np.array(CFG.std)
    np.testing.assert_allclose(batch["image"][0, :, 10, 20].numpy(), expected, atol=1e-5)
    assert batch["image"][:, :, 94:].abs().max() == 0 and batch["image"][:, :, :, 310:].abs().max() == 0
    assert frames.index_of("000004") == 4 and frames.record(4).frame_id == "000004"


def test_cv2_flip_equals_geometry_flip():
    import cv2

    img = np.random.default_rng(0).integers(0, 255, (7, 11, 3), dtype=np.uint8)
    np.testing.assert_array_equal(cv2.flip(img, 1), flip_image(img))
    x = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))[None].repeat(2, 1, 1, 1)
    hw = torch.tensor([[5, 9], [7, 11]])
    a, b = normalize_batch(x, hw, CFG, backend="cv2"), normalize_batch(x, hw, CFG, backend="torch")
    torch.testing.assert_close(a, b, atol=1e-5, rtol=0)
    assert a[0, :, 5:].abs().max() == 0 and a[0, :, :, 9:].abs().max() == 0 and a[1].abs().min() > 0


# --- errors --------------------------------------------------------------------------------------


def _one_shard(tmp_path, records, name="s0.parquet"):
    d = tmp_path / "ds"
    d.mkdir()
    digest = write_shard(d / name, records, row_group_frames=2)
    m = Manifest(dataset="synthetic", split="train", config={}, code_version="test",
                 shards=[ShardEntry(name, [r.frame_id for r in records], len(records), digest, 1)])
    m.write(d)
    return d


def test_corrupt_image_names_shard_and_frame(tmp_path):
    recs = [make_frame_record(f"f{i}", seed=i, width=310, height=94, per_face=10) for i in range(4)]
    recs[3].image = b"\x89PNG\r\n\x1a\n" + b"garbage" * 20
    d = _one_shard(tmp_path, recs)
    loader = build_loader(d, CFG, batch_size=2, num_workers=2, shuffle=False)
    with pytest.raises(ShardError) as info:
        for _ in loader:
            pass
    msg = str(info.value)
    assert "s0.parquet" in msg and "'f3'" in msg and "cannot be decoded" in msg
    assert "Traceback" not in msg and "worker" not in msg
    with pytest.raises(ShardError, match=r"s0\.parquet.*'f3'"):
        ShardFrames(d, CFG)[3]


def test_unknown_schema_version_and_missing_shard(tmp_path):
    recs = [make_frame_record(f"f{i}", seed=i, width=310, height=94, per_face=10) for i in range(2)]
    d = _one_shard(tmp_path, recs)
    table = pq.read_table(d / "s0.parquet")
    meta = dict(table.schema.metadata)
    meta[SCHEMA_VERSION_KEY] = b"99"
    pq.write_table(table.replace_schema_metadata(meta), d / "s0.parquet")
    with pytest.raises(ShardError, match=r"s0\.parquet: shard schema version 99"):
        ShardStream(d, CFG)
    (d / "s0.parquet").unlink()
    with pytest.raises(ShardError, match=r"s0\.parquet.*missing"):
        build_loader(d, CFG, batch_size=2, num_workers=0)
    m = json.loads(Path(find_manifest(d)).read_text())
    m["schema_version"] = 2
    Path(find_manifest(d)).write_text(json.dumps(m))
    with pytest.raises(ShardError, match=r"manifest-synthetic-train\.json: schema version 2"):
        ShardStream(d, CFG)


# --- real KITTI frames -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def kitti_shards(kitti_sample_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("kitti_shards")
    preprocess_kitti(kitti_sample_root, out, progress=False, store_lidar=False, frames_per_shard=4)
    return out


def test_real_kitti_flip_reprojection_and_loader(kitti_shards):
    cfg = LoaderConfig.kitti()
    frames = ShardFrames(kitti_shards, cfg)
    builder = TargetBuilder(cfg)
    checked = 0
    for i in range(len(frames)):
        rec = frames.record(i)
        view = builder.augment(rec, flip=True)
        o, j = view.objects, view.noc_obj_index
        if len(j) == 0:
            continue
        X = noc_to_camera(view.noc_xyz, o.location[j], o.dims_hwl[j], o.rotation_y[j])
        uv, _ = project(X, view.P2)
        assert np.abs(uv - view.noc_uv).max() < 0.5
        s = builder.targets(view)
        for k in range(int(s["num_objects"])):
            c = s["center_3d"][k].numpy()
            ctr = np.floor(c / 4).astype(int)
            assert float(s["heatmap"][int(s["cls_ids"][k]), ctr[1], ctr[0]]) == pytest.approx(1.0)
        checked += len(j)
    assert checked > 1000
    loader = build_loader(kitti_shards, cfg, batch_size=4, num_workers=2, shuffle=True, seed=0, drop_last=False)
    ids = [f for b in loader for f in b["frame_id"]]
    assert sorted(ids) == [f"{i:06d}" for i in range(8)]
