"""Every reader of shards closes what it opens: report (its scan), eval waymo --shards (``ShardReader``; ``eval
kitti`` reads label files, not shards), the loader, ``ShardFrames`` and the Waymo v2 reader run on 300 one-frame
shards (the v2 reader: 100 reads of one-frame segments) in a process limited to 64 open files (``ulimit -n 64``)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np

from monojsg.schema import Manifest, ShardEntry, write_shard
from monojsg.synth.waymo import SyntheticConfig, write_synthetic_segment
from monojsg.testing.shards import make_frame_record

SHARDS = 300
SEG = "10203656353524179475_7625_000_7645_000"
V2_SEGMENTS = 4
V2_READS = 100  # each read opens every component file of its segment (about 12): a leak would pass 64 at once

_CHILD = r"""
import json, os, resource, sys
resource.setrlimit(resource.RLIMIT_NOFILE, (64, 64))
import torch
from monojsg.cli import main
from monojsg.datasets import LoaderConfig, ShardFrames, build_loader
from monojsg.preprocessing.waymo.v2 import SegmentReader

shards, out, results, v2, segments, reads = sys.argv[1:7]
def fds():
    return len(os.listdir("/proc/self/fd"))
seen = {"start": fds()}
assert main(["report", shards, "--out-dir", out, "--no-progress", "--no-html"]) == 0  # the scan
seen["report"] = fds()
assert main(["eval", "waymo", "--shards", shards, "--results", results]) == 0
seen["eval"] = fds()
cfg = LoaderConfig(input_size=(32, 96))
loader = build_loader(shards, cfg, batch_size=4, num_workers=2, seed=0, drop_last=False)
assert sum(len(b["frame_id"]) for b in loader) == 300
del loader
seen["loader"] = fds()
with ShardFrames(shards, cfg) as frames:
    assert len({frames[i]["frame_id"] for i in range(len(frames))}) == 300
seen["frames"] = fds()
names = segments.split(",")
for k in range(int(reads)):
    assert len(list(SegmentReader(v2, "training", names[k % len(names)]).frames())) == 1
seen["waymo_v2"] = fds()
print(json.dumps(seen))
"""


def _waymo_like_shards(root) -> None:
    """300 shards of one Waymo-like frame each (the point counts ``eval waymo`` needs)."""
    base = make_frame_record("x", seed=3, width=96, height=32, classes=("Car", "Pedestrian"), per_face=3, dataset="waymo")
    n = base.num_objects
    root.mkdir()
    entries = []
    for i in range(SHARDS):
        ts = 1550083467346370 + 100000 * i
        rec = dataclasses.replace(base, frame_id=f"{SEG}/{ts}", timestamp_micros=ts, split="validation",
                                  obj_source_type=np.asarray(["TYPE_VEHICLE", "TYPE_PEDESTRIAN"], dtype=object),
                                  obj_difficulty=np.zeros(n, np.int8),
                                  obj_num_lidar_points_in_box=np.full(n, 40, np.int32),
                                  obj_num_top_lidar_points_in_box=np.full(n, 40, np.int32))  # fmt: skip
        name = f"validation-{i:05d}.parquet"
        entries.append(ShardEntry(name, [rec.frame_id], 1, write_shard(root / name, [rec]), 1))
    Manifest("waymo", "validation", {}, "test", shards=entries).write(root)


def test_readers_close_their_files_under_ulimit_64(tmp_path):
    shards = tmp_path / "shards"
    _waymo_like_shards(shards)
    v2 = tmp_path / "v2"
    names = [f"seg-{k}" for k in range(V2_SEGMENTS)]
    for k, name in enumerate(names):
        write_synthetic_segment(v2, "training", name, SyntheticConfig(num_frames=1, image_size=(96, 64), seed=k,
                                                                      lidars={"TOP": (8, 32, 75.0)}))  # fmt: skip
    (tmp_path / "results").mkdir()
    args = [str(shards), str(tmp_path / "report"), str(tmp_path / "results"), str(v2), ",".join(names), str(V2_READS)]
    run = subprocess.run([sys.executable, "-c", _CHILD, *args], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    seen = json.loads(run.stdout.strip().splitlines()[-1])
    # after each reader, no more descriptors open than after the first (imports open a few for good)
    assert all(seen[k] <= seen["report"] for k in ("eval", "frames", "waymo_v2")), seen
    assert (tmp_path / "report" / "summary.json").is_file()
