"""Loader benchmark (``monojsg bench loader``): the shard loader against its decode floor and the online pipeline.

Three pipelines, the same ``DataLoader`` machinery (workers, batch size, collation), each for a
fixed wall time:

- **decode-only floor**: the same row groups streamed, images decoded and resized / padded to the
  input size, nothing else (no targets, no normalisation);
- **loader**: :class:`~monojsg.datasets.ShardStream` with the full :class:`~monojsg.datasets.TargetBuilder`,
  batches normalised to ``float32`` in the main process (the batch contract on a CPU);
- **loader, uint8 image**: the same, with the image left ``uint8`` — what the main process does
  when training on a GPU (``device=``: the normalisation runs there);
- **online**: what the official code does per sample — read the KITTI image, label, calib and
  velodyne files, project the lidar and build the NOC targets every time (the project's own
  readers and ``build_noc_targets``, via :class:`monojsg.preprocessing.kitti.KittiFrameProcessor`),
  then the same targets.

Reported: samples/s (steady state, from the first batch on), p50 / p95 batch latency (time
between batches as the training loop sees them), time to the first batch, and the peak RSS of the
main process plus its workers (sampled every 50 ms; shared pages are counted in every process, so
the figure is an upper bound). The dataset is grown by listing the shards several times in a
temporary manifest (:func:`monojsg.testing.shards.repeated_manifest`) to show that memory does
not grow with its size.

Read amplification (:func:`amplification_plan`, :func:`amplification_run`): bytes read and rows
decoded per delivered sample, per process and in total, for ``W`` ranks × ``n`` workers — from the
plan for any topology, and from the readers' own counters (``ShardStream.read_counters``) for an
epoch actually read, rank after rank; beside it the previous loader's way (one sequence dealt batch
by batch to every process) on the same shards.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import default_collate

from monojsg.datasets.config import LoaderConfig, StreamConfig
from monojsg.datasets.dataset import ShardStream
from monojsg.datasets.loader import ShardLoader
from monojsg.datasets.plan import (
    Topology,
    distinct_per_batch,
    epoch_plan,
    max_open,
    rank_correlation,
    worker_positions,
    zero_offsets,
)
from monojsg.datasets.targets import (
    LOADER_COLUMNS,
    TargetBuilder,
    decode_image,
    finish_batch,
    fit_scale,
    pad_image,
    resize_image,
)
from monojsg.datasets.transport import collate
from monojsg.schema import FrameRecord, Manifest
from monojsg.testing.shards import CountingProxy, repeated_manifest, write_segment_shards


class DecodeOnly:
    """The floor: decode, resize, pad (``uint8 [3, H_in, W_in]``, the loader's transport) — nothing else."""

    def __init__(self, cfg: LoaderConfig) -> None:
        self.cfg = cfg

    def __call__(self, record: FrameRecord, rng: np.random.Generator | None = None) -> dict[str, Any]:
        H, W = int(record.image_height), int(record.image_width)
        img = decode_image(record.image, H, W)
        hr, wr, _, _ = fit_scale(H, W, self.cfg)
        img = resize_image(img, hr, wr)
        return {"image": torch.from_numpy(pad_image(img, self.cfg)), "frame_id": str(record.frame_id)}


class OnlineKitti(torch.utils.data.Dataset):
    """Per sample: read the KITTI files, build NOC targets from the velodyne scan, then the targets."""

    def __init__(self, kitti_root: str | Path, frame_ids: list[str], cfg: LoaderConfig, repeat: int = 10**6) -> None:
        from monojsg.preprocessing.kitti import KittiFrameProcessor, resolve_split

        split = resolve_split(kitti_root, None)
        have = set(split.frame_ids)
        self.frame_ids = [f for f in frame_ids if f in have]
        if not self.frame_ids:
            raise ValueError(f"none of the shard frames is in {kitti_root}")
        self.processor = KittiFrameProcessor(split, store_lidar=False)
        self.builder = TargetBuilder(cfg, normalize=False)  # same transport as the loader
        self.repeat = repeat

    def __len__(self) -> int:
        return len(self.frame_ids) * self.repeat

    def bytes_per_frame(self) -> float:
        """Mean bytes of the image, label, calib and velodyne files read per sample."""
        from monojsg import storage

        folder = self.processor.split.folder
        total = 0
        for f in self.frame_ids:
            for sub, ext in (("image_2", ".png"), ("label_2", ".txt"), ("calib", ".txt"), ("velodyne", ".bin")):
                st = storage.stat(storage.join(folder, sub, f"{f}{ext}"))
                total += st.size if st is not None else 0
        return total / len(self.frame_ids)

    def __getitem__(self, i: int) -> dict[str, Any]:
        rec = self.processor(self.frame_ids[i % len(self.frame_ids)])
        return self.builder(rec, rng=np.random.default_rng(i))


# --- measurement ---------------------------------------------------------------------------------


def _rss_kb(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            for tid in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{tid}/children") as f:
                    kids = [int(c) for c in f.read().split()]
                out.extend(kids)
                todo.extend(kids)
        except OSError:
            continue
    return out


class RssSampler:
    """Peak RSS of the main process plus its descendants, sampled in a thread; also per process.

    ``exclude``: pids left out with their descendants (the local S3 server of the remote phases).
    ``peak_kb`` is the peak of the sum; ``main_kb`` the main process's peak; ``worker_kb`` the
    largest peak of any one descendant (a loader worker).
    """

    exclude: set[int] = set()

    def __init__(self, interval: float = 0.05) -> None:
        self.interval = interval
        self.peak_kb = 0
        self.main_kb = 0
        self.worker_kb = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        me = os.getpid()
        while not self._stop.is_set():
            skip = set(self.exclude)
            for p in list(skip):
                skip.update(_descendants(p))
            main = _rss_kb(me)
            kids = [_rss_kb(c) for c in _descendants(me) if c not in skip]
            self.peak_kb = max(self.peak_kb, main + sum(kids))
            self.main_kb = max(self.main_kb, main)
            self.worker_kb = max([self.worker_kb, *kids])
            self._stop.wait(self.interval)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join()


def measure(batches: Callable[[], Iterable[Any]], seconds: float, record: list[list[str]] | None = None) -> dict[str, Any]:
    """Iterate ``batches()`` (restarted when exhausted) for ``seconds`` after the first batch (raw figures).

    ``record``: the frame ids of every batch are appended to it (emission order).
    """
    t_start = time.perf_counter()
    gaps: list[float] = []
    samples = 0
    first = None
    t0 = last = t_start
    with RssSampler() as rss:
        done = False
        while not done:
            got = False
            for batch in batches():
                got = True
                now = time.perf_counter()
                if record is not None:
                    record.append(list(batch["frame_id"]))
                if first is None:
                    first = now - t_start
                    t0 = now
                else:
                    gaps.append(now - last)
                    samples += len(batch["frame_id"])
                last = now
                if now - t0 >= seconds:
                    done = True
                    break
            done = done or not got
    return {"samples": samples, "elapsed": last - t0, "gaps": gaps, "first": first or 0.0, "rss_kb": rss.peak_kb,
            "main_kb": rss.main_kb, "worker_kb": rss.worker_kb}


def summarize(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Merge the raw figures of the rounds of one phase."""
    samples = sum(r["samples"] for r in runs)
    elapsed = sum(r["elapsed"] for r in runs)
    g = np.asarray([x for r in runs for x in r["gaps"]]) * 1000
    if g.size == 0:
        g = np.zeros(1)
    return {
        "samples": samples,
        "seconds": round(elapsed, 2),
        "samples_per_s": round(samples / elapsed, 2) if elapsed > 0 else 0.0,
        "p50_batch_ms": round(float(np.percentile(g, 50)), 1),
        "p95_batch_ms": round(float(np.percentile(g, 95)), 1),
        "first_batch_s": round(float(np.median([r["first"] for r in runs])), 2),
        "peak_rss_mb": round(max(r["rss_kb"] for r in runs) / 1024, 1),
        "peak_rss_main_mb": round(max(r.get("main_kb", 0) for r in runs) / 1024, 1),
        "peak_rss_worker_mb": round(max(r.get("worker_kb", 0) for r in runs) / 1024, 1),
    }


def cpu_cost(
    shard_dir: Path, cfg: LoaderConfig, batch_size: int, samples: int, online: OnlineKitti | None, rounds: int = 2
) -> dict[str, float]:
    """CPU ms per sample of each pipeline, in this process (no workers), incl. reading and collation.

    ``time.process_time`` counts only this process's CPU, so unlike samples/s it hardly depends on
    what else runs on the machine; the phases take turns ``rounds`` times.
    """
    def stream(transform, collate_fn):
        ds = ShardStream(shard_dir, cfg, shuffle=True, seed=1, transform=transform, rank=0, world_size=1, normalize=False)
        it = iter(ds)
        return lambda: collate_fn([next(it) for _ in range(batch_size)])

    makers: dict[str, Callable[[], Any]] = {
        "decode_only": stream(DecodeOnly(cfg), default_collate),
        "loader": stream(None, lambda s: _finish(collate(s), cfg)),
    }
    if online is not None:
        counter = iter(range(10**9))
        makers["online"] = lambda: _finish(collate([online[next(counter)] for _ in range(batch_size)]), cfg)
    cpu = {k: 0.0 for k in makers}
    n = {k: 0 for k in makers}
    per_round = max(1, samples // (batch_size * rounds))
    for _ in range(rounds):
        for k, make in makers.items():
            t = time.process_time()
            for _ in range(per_round):
                make()
            cpu[k] += time.process_time() - t
            n[k] += per_round * batch_size
    return {k: round(cpu[k] / n[k] * 1000, 2) for k in makers}


def _stream_batches(shard_dir: str | Path, cfg: LoaderConfig, workers: int, batch_size: int, transform=None,
                   normalize=True, stream: StreamConfig | None = None):
    ds = ShardStream(shard_dir, cfg, shuffle=True, seed=0, transform=transform, rank=0, world_size=1, normalize=False,
                     stream=stream)
    kw = {} if transform is None else {"collate_fn": default_collate}  # the floor: plain stacking of uint8
    loader = ShardLoader(ds, batch_size=batch_size, num_workers=workers, drop_last=True, normalize=normalize,
                         persistent_workers=(stream or StreamConfig()).persistent_workers, **kw)
    epoch = [0]

    def batches():
        loader.set_epoch(epoch[0])
        epoch[0] += 1
        return loader

    batches.loader = loader
    return batches, ds.num_frames


def shuffle_quality(batches: list[list[str]], frame_index: dict[str, int], segment_of: np.ndarray, batch_size: int,
                    epoch_frames: int) -> dict[str, float]:
    """Mean distinct segments (shards) per emitted batch, and |Spearman| of emission vs storage order.

    ``batches``: frame ids per batch as emitted; the rank correlation is taken per epoch
    (``epoch_frames`` emitted samples, a shorter last run counts if it has ≥ 2 batches).
    """
    full = [b for b in batches if len(b) == batch_size]
    flat = np.asarray([frame_index[f] for b in full for f in b], np.int64)
    corr = []
    for lo in range(0, len(flat), epoch_frames):
        part = flat[lo : lo + epoch_frames]
        if len(part) >= 2 * batch_size:
            corr.append(abs(rank_correlation(part)))
    return {"distinct_segments_per_batch": round(distinct_per_batch(segment_of[flat], batch_size), 2),
            "abs_rank_correlation": round(float(np.mean(corr)) if corr else 0.0, 3), "batches": len(full)}


def partition_table(ds: ShardStream, segment_of: np.ndarray, batch_size: int, processes: int,
                    per_process=(1, 2, 4, 8, 16), blocks=(0, 64), epochs: int = 3) -> list[dict[str, Any]]:
    """Mixing and memory of ``processes`` reading processes for ``M`` partitions each (``C = M × processes``)
    and block shuffles ``B``, from the plan alone (the loader emits exactly that; ``tests/test_datasets_elastic.py``).

    Per process: distinct segments per batch, the most row groups it holds at once (``max_open``) and
    |Spearman ρ| of its emission vs storage order; means over processes and ``epochs`` epochs (held: max).
    """
    rg_of = ds.frame_row_group()
    mb = row_group_memory(ds)["row_group_mb"]
    topo = Topology(1, processes, batch_size, True, False)
    out = []
    for m in per_process:
        for b in blocks:
            d, held, c = [], [], []
            for e in range(epochs):
                plan = epoch_plan(ds._rg_shard, ds._rg_rows, 0, e, True, m * topo.processes, b)
                for w in range(topo.workers):
                    fr = plan.sequence[worker_positions(plan, zero_offsets(plan), topo, 0, w)]
                    d.append(distinct_per_batch(segment_of[fr], batch_size))
                    held.append(max_open(rg_of[fr]))
                    c.append(abs(rank_correlation(fr)))
            out.append({"partitions_per_process": m, "canonical_partitions": m * topo.processes, "shuffle_buffer": b,
                        "distinct_segments_per_batch": round(float(np.mean(d)), 2), "row_groups_held": int(max(held)),
                        "held_mb": round(max(held) * mb, 1), "abs_rank_correlation": round(float(np.mean(c)), 3)})
    return out


def _amplification(per: list[dict[str, Any]], frame_bytes: float) -> dict[str, Any]:
    """Totals of per-process read counts: bytes read and rows decoded per delivered sample (× the shards' own)."""
    samples = sum(p["samples"] for p in per)
    total = {k: sum(p[k] for p in per) for k in ("samples", "row_groups", "rows_decoded", "bytes_read")}
    for p in per:
        n = max(1, p["samples"])
        p["bytes_x"] = round(p["bytes_read"] / n / frame_bytes, 3) if frame_bytes else None
        p["rows_x"] = round(p["rows_decoded"] / n, 3)
    n = max(1, samples)
    return {**total, "bytes_per_sample": round(total["bytes_read"] / n), "frame_bytes": round(frame_bytes),
            "bytes_x": round(total["bytes_read"] / n / frame_bytes, 3) if frame_bytes else None,
            "rows_x": round(total["rows_decoded"] / n, 3)}


def amplification_plan(ds: ShardStream, world: int, workers: int, batch_size: int, segment_of: np.ndarray,
                       partitions: int = 0, epoch: int = 0) -> dict[str, Any]:
    """Read amplification of ``world`` ranks × ``workers`` workers from the plan: what each process reads
    (every row group it has a row in, whole, the loader's columns) against what it delivers.

    ``partitions``: the canonical count (0: ``shuffle_row_groups × world × workers``, the loader's choice).
    Also the previous loader's way on the same shards: its ``shuffle_row_groups``-lane sequence dealt to
    the processes batch by batch (step ``s``: rank ``r`` takes the ``r``-th ``b`` positions, worker ``s mod n``).
    """
    topo = Topology(world, workers, batch_size, True, world > 1)
    C = int(partitions) or ds.stream.shuffle_row_groups * topo.processes
    rg_of, rg_rows, rg_bytes = ds.frame_row_group(), ds._rg_rows, ds.row_group_bytes()
    frame_bytes = rg_bytes.sum() / max(1, ds.num_frames)
    plan = epoch_plan(ds._rg_shard, rg_rows, ds.seed, epoch, True, C, ds.stream.shuffle_buffer)
    per, d, held = [], [], []
    for r in range(world):
        for w in range(topo.workers):
            fr = plan.sequence[worker_positions(plan, zero_offsets(plan), topo, r, w)]
            g = np.unique(rg_of[fr])
            per.append({"rank": r, "worker": w, "samples": len(fr), "row_groups": len(g),
                        "rows_decoded": int(rg_rows[g].sum()), "bytes_read": int(rg_bytes[g].sum())})
            d.append(distinct_per_batch(segment_of[fr], batch_size))
            held.append(max_open(rg_of[fr]))
    out = {"world_size": world, "workers": topo.workers, "canonical_partitions": C, "per_process": per,
           **_amplification(per, frame_bytes), "distinct_segments_per_batch": round(float(np.mean(d)), 2),
           "row_groups_held_per_process": int(max(held)), "row_groups": len(rg_rows)}
    old = epoch_plan(ds._rg_shard, rg_rows, ds.seed, epoch, True, ds.stream.shuffle_row_groups, ds.stream.shuffle_buffer).sequence
    steps = len(old) // (world * batch_size)
    pos = np.arange(steps * world * batch_size)
    proc = ((pos % (world * batch_size)) // batch_size) * topo.workers + (pos // (world * batch_size)) % topo.workers
    dealt = []
    for p in range(topo.processes):
        g = np.unique(rg_of[old[pos[proc == p]]])
        dealt.append({"samples": int((proc == p).sum()), "row_groups": len(g), "rows_decoded": int(rg_rows[g].sum()),
                      "bytes_read": int(rg_bytes[g].sum())})
    out["previous_loader"] = {k: v for k, v in _amplification(dealt, frame_bytes).items() if k in ("bytes_x", "rows_x")}
    return out


def amplification_run(shard_dir: str | Path, cfg: LoaderConfig, world: int, workers: int, batch_size: int,
                      stream: StreamConfig, partitions: int = 0, epoch: int = 0) -> dict[str, Any]:
    """Read amplification of one epoch actually read by ``world`` ranks × ``workers`` workers (rank after
    rank), from the readers' own counters: row groups, rows decoded and bytes read through the file."""
    C = int(partitions) or stream.shuffle_row_groups * world * max(1, workers)
    sc = StreamConfig(**{**stream.to_dict(), "canonical_partitions": C, "persistent_workers": False})
    per, frame_bytes = [], 0.0
    for r in range(world):
        ds = ShardStream(shard_dir, cfg, shuffle=True, seed=0, transform=DecodeOnly(cfg), rank=r, world_size=world,
                         normalize=False, stream=sc)
        loader = ShardLoader(ds, batch_size=batch_size, num_workers=workers, drop_last=True, normalize=False,
                             persistent_workers=False, collate_fn=default_collate)
        loader.set_epoch(epoch)
        delivered = sum(len(b["frame_id"]) for b in loader)
        counts = ds.read_counters(workers)
        if sum(c["samples"] for c in counts) != delivered:
            raise RuntimeError(f"rank {r}: the workers counted {sum(c['samples'] for c in counts)} samples, "
                               f"the loader delivered {delivered}")
        per += [{"rank": r, "worker": w, **c} for w, c in enumerate(counts)]
        frame_bytes = ds.row_group_bytes().sum() / max(1, ds.num_frames)
    return {"world_size": world, "workers": max(1, workers), "canonical_partitions": C, "per_process": per,
            **_amplification(per, frame_bytes)}


def _log_amplification(a: dict[str, Any], how: str, log: Callable[[str], None], batch_size: int) -> None:
    log(f"read amplification, {a['world_size']} rank(s) x {a['workers']} worker(s), C = {a['canonical_partitions']} "
        f"partitions ({how}):")
    G = a.get("row_groups", a["canonical_partitions"])
    if G < a["canonical_partitions"]:
        log(f"  note: {G} row groups for {a['canonical_partitions']} partitions: row groups are cut into runs of rows, "
            f"each read by up to {-(-a['canonical_partitions'] // G)} processes (a larger dataset, or the shards listed "
            "more times with --repeat, has a row group per partition)")
    if len(a["per_process"]) <= 8:
        for p in a["per_process"]:
            log(f"  rank {p['rank']} worker {p['worker']}: {p['samples']} samples, {p['row_groups']} row groups, "
                f"{p['rows_decoded']} rows decoded ({p['rows_x']} per sample), {p['bytes_read'] / 1e6:.2f} MB read "
                f"({p['bytes_x']} x the shards' bytes per sample)")
    else:
        bx = [p["bytes_x"] for p in a["per_process"]]
        log(f"  {len(bx)} processes: bytes per sample {min(bx)}-{max(bx)} x the shards', rows decoded per sample "
            f"{min(p['rows_x'] for p in a['per_process'])}-{max(p['rows_x'] for p in a['per_process'])}")
    log(f"  total: {a['samples']} samples delivered, {a['row_groups']} row groups read, {a['bytes_per_sample'] / 1e3:.1f} kB "
        f"read per delivered sample = {a['bytes_x']} x the shards' {a['frame_bytes'] / 1e3:.1f} kB per frame; "
        f"{a['rows_x']} rows decoded per delivered sample")
    if "distinct_segments_per_batch" in a:
        log(f"  mixing: {a['distinct_segments_per_batch']} distinct segments per batch of {batch_size}; a process holds "
            f"at most {a['row_groups_held_per_process']} row groups")
    if "previous_loader" in a:
        pl = a["previous_loader"]
        log(f"  previous loader (one sequence dealt batch by batch to every process): {pl['bytes_x']} x bytes, "
            f"{pl['rows_x']} rows decoded per sample")


def _segments(manifest: Manifest) -> np.ndarray:
    """Segment (source shard file) of every manifest entry: a repeated listing maps onto the same one."""
    names: dict[str, int] = {}
    return np.asarray([names.setdefault(Path(s.file).name, len(names)) for s in manifest.shards], np.int64)


def row_group_memory(source: ShardStream) -> dict[str, float]:
    """Mean in-memory size (uncompressed Arrow bytes of the loader's columns) of a row group, and per frame."""
    total, groups = 0, 0
    for meta in source.source.meta:
        for g in range(meta.num_row_groups):
            rg = meta.row_group(g)
            groups += 1
            for c in range(rg.num_columns):
                col = rg.column(c)
                if col.path_in_schema.split(".")[0] in LOADER_COLUMNS:
                    total += col.total_uncompressed_size
    frames = max(1, source.num_frames)
    return {"row_group_mb": round(total / max(1, groups) / 1e6, 2), "frame_mb": round(total / frames / 1e6, 3),
            "frames_per_row_group": round(frames / max(1, groups), 1)}


def bench_loader(
    shard_dir: str | Path | None,
    *,
    workers: int = 2,
    batch_size: int = 8,
    seconds: float = 15.0,
    kitti_root: str | Path | None = None,
    cfg: LoaderConfig | None = None,
    repeat: int | None = None,
    grow: int = 10,
    rounds: int = 2,
    cpu_samples: int = 64,
    stream: StreamConfig | None = None,
    synthetic_segments: int = 0,
    segment_frames: int = 48,
    local_s3: bool = False,
    latency_ms: float = 0.0,
    simulate_ranks: int = 0,
    run_max_processes: int = 4,
    amplification_only: bool = False,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run the phases and return their figures (see the module docstring).

    ``latency_ms``: added to every request of the local S3 server (``local_s3``). ``simulate_ranks``:
    also the read amplification of that many ranks × ``workers`` (from the plan; read for real when
    ``ranks × workers ≤ run_max_processes``). ``amplification_only``: stop after the amplification.
    """
    torch.set_num_threads(1)
    # Workers are not kept across epochs here: the phases take turns, and idle workers of the other
    # phases would count in each phase's RSS.
    stream = StreamConfig(**{**(stream or StreamConfig()).to_dict(), "persistent_workers": False})
    with tempfile.TemporaryDirectory(prefix="monojsg-bench-") as tmp:
        if synthetic_segments:
            shard_dir = Path(tmp) / "segments"
            log(f"writing Waymo-like shards: {synthetic_segments} segments x {segment_frames} frames, row groups of 16")
            write_segment_shards(shard_dir, synthetic_segments, segment_frames, 16)
            cfg = cfg or LoaderConfig(input_size=(192, 640))
        if shard_dir is None:
            raise ValueError("give a shard directory or synthetic_segments")
        opts = {"latency_ms": latency_ms, "simulate_ranks": simulate_ranks, "run_max_processes": run_max_processes,
                "amplification_only": amplification_only}
        return _bench(Path(shard_dir), Path(tmp), workers, batch_size, seconds, kitti_root, cfg, repeat, grow, rounds,
                      cpu_samples, stream, local_s3, log, **opts)


def _amplification_section(base: Path, cfg: LoaderConfig, ds: ShardStream, segment_of: np.ndarray, workers: int,
                           batch_size: int, stream: StreamConfig, simulate_ranks: int, run_max_processes: int,
                           log: Callable[[str], None]) -> dict[str, Any]:
    """The bench's own topology (1 rank × ``workers``) read for real and planned; ``simulate_ranks`` × ``workers``
    planned (and read for real when small enough)."""
    C = stream.canonical_partitions
    out: dict[str, Any] = {}
    cases = [(1, workers)] + ([(simulate_ranks, workers)] if simulate_ranks and simulate_ranks > 1 else [])
    for world, n in cases:
        key = f"{world}x{max(1, n)}"
        plan = amplification_plan(ds, world, n, batch_size, segment_of, C)
        out[f"plan_{key}"] = plan
        _log_amplification(plan, "planned", log, batch_size)
        if world * max(1, n) <= run_max_processes:
            run = amplification_run(base, cfg, world, n, batch_size, stream, C)
            out[f"run_{key}"] = run
            _log_amplification(run, "read for real, rank after rank: the readers' counters", log, batch_size)
    if simulate_ranks and simulate_ranks > 1:  # the run's partitions resumed on fewer ranks
        C_run = out[f"plan_{simulate_ranks}x{max(1, workers)}"]["canonical_partitions"]
        mb = row_group_memory(ds)["row_group_mb"]
        rows = []
        log(f"the same C = {C_run} resumed on fewer ranks (plan): partitions per process, row groups held, mixing")
        world = simulate_ranks
        while world >= 1:
            a = amplification_plan(ds, world, workers, batch_size, segment_of, C_run)
            rows.append({"world_size": world, "partitions_per_process": C_run // (world * max(1, workers)),
                         "row_groups_held": a["row_groups_held_per_process"],
                         "held_mb": round(a["row_groups_held_per_process"] * mb, 1),
                         "distinct_segments_per_batch": a["distinct_segments_per_batch"], "bytes_x": a["bytes_x"]})
            r = rows[-1]
            log(f"  {world:3d} rank(s) x {max(1, workers)}: {r['partitions_per_process']:4d} partitions per process, holds "
                f"{r['row_groups_held']:4d} row groups ({r['held_mb']} MB), {r['distinct_segments_per_batch']:5.2f} distinct "
                f"segments / batch, {r['bytes_x']} x bytes")
            world //= 2
        out["resumed_on_fewer_ranks"] = rows
    return out


def _bench(shard_dir, tmp, workers, batch_size, seconds, kitti_root, cfg, repeat, grow, rounds, cpu_samples, stream,
           local_s3, log, latency_ms=0.0, simulate_ranks=0, run_max_processes=4, amplification_only=False) -> dict[str, Any]:
    manifest = Manifest.read(shard_dir)
    if cfg is None:
        cfg = LoaderConfig.waymo() if manifest.dataset == "waymo" else LoaderConfig.kitti()
    n = manifest.num_frames
    if repeat is None:  # at least ~256 frames so that an epoch outlasts worker start-up
        repeat = max(1, -(-256 // max(1, n)))
    result: dict[str, Any] = {
        "shards": str(shard_dir),
        "frames": n,
        "repeat": repeat,
        "workers": workers,
        "batch_size": batch_size,
        "seconds": seconds,
        "rounds": rounds,
        "input_size": list(cfg.input_size),
        "stream": {k: v for k, v in stream.to_dict().items() if k != "storage_options"},
        "cpu_count": os.cpu_count(),
        "load_avg_start": [round(x, 2) for x in os.getloadavg()],
    }
    base = repeated_manifest(shard_dir, tmp / "base", repeat)
    base_manifest = Manifest.read(base)
    log(f"dataset: {n} frames x{repeat} = {n * repeat} (grown: x{repeat * grow} = {n * repeat * grow}); "
        f"{workers} workers, batch {batch_size}, {seconds:g} s per phase in {rounds} rounds; "
        f"shuffle_row_groups {stream.shuffle_row_groups} (partitions per process), canonical_partitions "
        f"{stream.canonical_partitions or 'auto'}, shuffle_buffer {stream.shuffle_buffer}")
    seg = _segments(base_manifest)[np.repeat(np.arange(len(base_manifest.shards)), [s.num_rows for s in base_manifest.shards])]
    ds_base = ShardStream(base, cfg, shuffle=True, seed=0, rank=0, world_size=1, normalize=False, stream=stream)
    ds_base.configure(batch_size, True, workers)
    result["amplification"] = _amplification_section(base, cfg, ds_base, seg, workers, batch_size, stream,
                                                     simulate_ranks, run_max_processes, log)  # fmt: skip
    if amplification_only:
        result["load_avg_end"] = [round(x, 2) for x in os.getloadavg()]
        log(f"load average {result['load_avg_start']} -> {result['load_avg_end']} on {os.cpu_count()} CPUs")
        return result
    big = repeated_manifest(shard_dir, tmp / "big", repeat * grow)
    pipelines: dict[str, Callable[[], Iterable[Any]]] = {}
    pipelines["decode_only"], _ = _stream_batches(base, cfg, workers, batch_size, DecodeOnly(cfg), stream=stream)
    pipelines["loader"], _ = _stream_batches(base, cfg, workers, batch_size, stream=stream)
    pipelines["loader_uint8"], epoch_frames = _stream_batches(base, cfg, workers, batch_size, normalize=False, stream=stream)
    pipelines[f"loader_x{grow}"], _ = _stream_batches(big, cfg, workers, batch_size, stream=stream)
    online = None
    root = kitti_root or manifest.config.get("root_path")
    if manifest.dataset == "kitti" and root and Path(root).is_dir():
        frame_ids = [f for s in manifest.shards for f in s.frame_ids]
        online = OnlineKitti(root, frame_ids, cfg)
        ol = torch.utils.data.DataLoader(online, batch_size=batch_size, num_workers=workers,
                                         collate_fn=collate, drop_last=True)
        pipelines["online"] = lambda: _normalized(ol, cfg)
    else:
        log(f"online pipeline skipped: no KITTI tree (give --kitti-root; manifest root_path={root!r})")
    result["row_group_memory"] = mem = row_group_memory(ds_base)
    log(f"row group in memory (loader columns, uncompressed): {mem['row_group_mb']} MB = "
        f"{mem['frames_per_row_group']} frames x {mem['frame_mb']} MB; a worker holds about "
        f"C / processes + read_ahead = {ds_base.partitions // ds_base.topology().processes + stream.read_ahead} of them")
    held = result["amplification"][f"plan_1x{max(1, workers)}"]["row_groups_held_per_process"]
    result["row_groups_held_per_worker"] = held
    log(f"row groups a worker holds at once (plan, epoch 0): at most {held} "
        f"(C = {ds_base.partitions} partitions over {ds_base.topology().processes} processes, + read_ahead "
        f"{stream.read_ahead} in flight)")
    result["partition_table"] = table = partition_table(ds_base, seg, batch_size, workers)
    log(f"mixing and memory per process (plan, {max(1, workers)} processes): M = partitions per process, C = canonical "
        "partitions, B = shuffle_buffer")
    for row in table:
        log(f"  M {row['partitions_per_process']:3d} (C {row['canonical_partitions']:4d})  B {row['shuffle_buffer']:3d}: "
            f"{row['distinct_segments_per_batch']:5.2f} distinct segments / batch of {batch_size}, holds "
            f"{row['row_groups_held']:3d} row groups ({row['held_mb']} MB), |rank corr| {row['abs_rank_correlation']:.3f}")
    emitted: list[list[str]] = []
    with contextlib.ExitStack() as stack:
        remote = None
        if local_s3:
            remote = stack.enter_context(_RemoteShards(base, shard_dir, tmp, log, latency_ms))
            rstream = StreamConfig(**{**stream.to_dict(), "cache_dir": str(tmp / "cache"),
                                      "cache_bytes": max(4 * remote.total_bytes, 1 << 20)})  # fmt: skip
            result["remote"] = remote.cold_epochs(cfg, workers, batch_size, stream, rstream, base)
            pipelines["remote_warm"], _ = _stream_batches(remote.uri, cfg, workers, batch_size, normalize=False, stream=rstream)
        raw: dict[str, list[dict[str, Any]]] = {k: [] for k in pipelines}
        for r in range(rounds):
            for name, make in pipelines.items():
                raw[name].append(measure(make, seconds / rounds, emitted if name == "loader_uint8" else None))
                log(f"  round {r + 1}/{rounds} {name}: {raw[name][-1]['samples']} samples in {raw[name][-1]['elapsed']:.1f} s")
        if remote is not None:
            result["remote"]["bytes_during_warm_phases"] = remote.proxy.bytes_down - result["remote"]["bytes_after_cold"]
    phases = {k: summarize(v) for k, v in raw.items()}
    result["cpu_ms_per_sample"] = cpu_cost(base, cfg, batch_size, cpu_samples, online, rounds)
    labels = {"decode_only": "decode-only floor", "loader": "loader", "loader_uint8": "loader, uint8 image (GPU path)",
              f"loader_x{grow}": f"loader, dataset x{grow}", "online": "online (KITTI files)",
              "remote_warm": "remote s3://, cache warm"}
    for k, p in phases.items():
        log(_fmt(labels[k], p))
    result["phases"] = phases
    frame_index = {f: i for i, f in enumerate(f for s in base_manifest.shards for f in s.frame_ids)}
    result["shuffle"] = sq = shuffle_quality(emitted, frame_index, seg, batch_size, epoch_frames)
    log(f"shuffle quality as emitted (loader, uint8 phase, {sq['batches']} batches): {sq['distinct_segments_per_batch']} "
        f"distinct segments per batch of {batch_size} ({len(set(seg.tolist()))} segments), |rank correlation| emission vs "
        f"storage {sq['abs_rank_correlation']}; peak RSS per worker {phases['loader']['peak_rss_worker_mb']} MB, "
        f"main {phases['loader']['peak_rss_main_mb']} MB")
    result["bytes_per_sample"] = {"shards": int(_loader_bytes(manifest.shard_paths(shard_dir)) / max(1, n))}
    if online is not None:
        result["bytes_per_sample"]["kitti_files"] = int(online.bytes_per_frame())
    lo, fl = phases["loader"]["samples_per_s"], phases["decode_only"]["samples_per_s"]
    result["loader_vs_decode_only"] = round(lo / fl, 3) if fl else None
    result["loader_uint8_vs_decode_only"] = round(phases["loader_uint8"]["samples_per_s"] / fl, 3) if fl else None
    if "online" in phases and phases["online"]["samples_per_s"]:
        on = phases["online"]["samples_per_s"]
        result["loader_vs_online"] = round(lo / on, 2)
        result["loader_uint8_vs_online"] = round(phases["loader_uint8"]["samples_per_s"] / on, 2)
        # The ceiling of loader / online: a loader cannot outrun the decode of its own images.
        result["decode_only_vs_online"] = round(fl / on, 2)
    base_rss, big_rss = phases["loader"]["peak_rss_mb"], phases[f"loader_x{grow}"]["peak_rss_mb"]
    result[f"rss_growth_x{grow}"] = round(big_rss / base_rss, 3) if base_rss else None
    result["load_avg_end"] = [round(x, 2) for x in os.getloadavg()]
    c = result["cpu_ms_per_sample"]
    result["cpu_loader_vs_decode_only"] = round(c["decode_only"] / c["loader"], 3)
    if "online" in c:
        result["cpu_loader_vs_online"] = round(c["online"] / c["loader"], 2)
        result["cpu_decode_only_vs_online"] = round(c["online"] / c["decode_only"], 2)
    log("CPU per sample (this process, no workers): " + ", ".join(f"{k} {v:.1f} ms" for k, v in c.items())
        + f"  -> loader at {result['cpu_loader_vs_decode_only']:.0%} of the decode-only floor"
        + (f", {result['cpu_loader_vs_online']}x cheaper than online" if "online" in c else ""))
    b = result["bytes_per_sample"]
    log(f"bytes read per sample: shards {b['shards'] / 1e6:.2f} MB"
        + (f", KITTI files {b['kitti_files'] / 1e6:.2f} MB (online)" if "kitti_files" in b else ""))
    if "remote_warm" in phases:
        rem = result["remote"]
        lu = phases["loader_uint8"]["samples_per_s"]
        rem["warm_vs_local"] = round(phases["remote_warm"]["samples_per_s"] / lu, 3) if lu else None
        log(f"remote (local S3 server, bytes counted on the wire): warm cache {phases['remote_warm']['samples_per_s']} "
            f"samples/s = {rem['warm_vs_local']} x local (uint8 path); first epoch with a cold cache read "
            f"{rem['cold_cache']['bytes'] / 1e6:.2f} MB = {rem['cold_cache']['vs_total']} x the shards' "
            f"{rem['total_bytes'] / 1e6:.2f} MB (construction included); without a cache "
            f"{rem['no_cache']['vs_listed']} x the bytes the manifest lists (each row group read by one of the {workers} "
            f"workers); {rem['bytes_during_warm_phases']} B over the wire while warm; first epoch from the cold bucket "
            f"({rem['latency_ms']:g} ms per request) at {rem['cold_vs_local']} x the local first epoch")
    log(f"loader / decode-only = {result['loader_vs_decode_only']} (uint8 GPU path: {result['loader_uint8_vs_decode_only']})"
        + (f"; loader / online = {result['loader_vs_online']} (uint8: {result['loader_uint8_vs_online']}; "
           f"ceiling, decode-only / online = {result['decode_only_vs_online']})" if "loader_vs_online" in result else "")
        + f"; peak RSS x{grow} data / x1 = {result[f'rss_growth_x{grow}']}"
        + f"; load average {result['load_avg_start']} -> {result['load_avg_end']} on {os.cpu_count()} CPUs (shared: figures are pessimistic)")
    return result


class _RemoteShards:
    """The bench's shards on a local S3-compatible server (``latency_ms`` per request) behind a :class:`CountingProxy`."""

    def __init__(self, base: Path, shard_dir: Path, tmp: Path, log: Callable[[str], None], latency_ms: float = 0.0) -> None:
        self.base, self.shard_dir, self.tmp, self.log, self.latency_ms = base, shard_dir, tmp, log, float(latency_ms)

    def __enter__(self) -> _RemoteShards:
        from monojsg import storage
        from monojsg.testing.s3_server import LocalS3Server, patched_env

        self._stack = contextlib.ExitStack()
        self.server = self._stack.enter_context(LocalS3Server(latency_ms=self.latency_ms))
        RssSampler.exclude = {self.server._proc.pid} if self.server._proc is not None else set()
        self.proxy = self._stack.enter_context(CountingProxy("127.0.0.1", self.server.port))
        self._stack.enter_context(patched_env({**self.server.env(), "AWS_ENDPOINT_URL": self.proxy.endpoint}))
        bucket = self.server.create_bucket("monojsg-bench")
        self.uri = f"{bucket}/shards"
        m = Manifest.read(self.base)
        files = {Path(s.file).name: Path(s.file) for s in m.shards}
        for name, path in files.items():
            storage.write_bytes(storage.join(self.uri, name), path.read_bytes())
        for s in m.shards:
            s.file = Path(s.file).name
        m.write(self.uri)
        self.total_bytes = sum(p.stat().st_size for p in files.values())
        self.listed_bytes = sum(Path(s).stat().st_size for s in Manifest.read(self.base).shard_paths(self.base))
        self.log(f"remote: {len(files)} shard files ({self.total_bytes / 1e6:.2f} MB) on a local S3 server "
                 f"({self.server.endpoint}, {self.latency_ms:g} ms added to every request), read through a byte-counting proxy")
        return self

    def cold_epochs(self, cfg, workers, batch_size, stream, rstream, local: Path) -> dict[str, Any]:
        """First epochs with a fresh loader and workers: the local shards, the bucket with a cold cache,
        the bucket without a cache, the local shards again — samples/s over the epoch (from ``iter()``
        to the last batch) and with the construction (manifest and footers) included, and bytes over
        the wire. The local figure is the mean of its two epochs (the load of a shared machine drifts)."""
        out: dict[str, Any] = {"uri": self.uri, "total_bytes": self.total_bytes, "listed_bytes": self.listed_bytes,
                               "latency_ms": self.latency_ms}
        for key, root, sc in (("local", local, stream), ("cold_cache", self.uri, rstream), ("no_cache", self.uri, stream),
                              ("local_after", local, stream)):
            self.proxy.reset()
            t = time.perf_counter()
            batches, _ = _stream_batches(root, cfg, workers, batch_size, normalize=False,
                                         stream=StreamConfig(**{**sc.to_dict(), "persistent_workers": False}))
            built = time.perf_counter()
            samples = sum(len(b["frame_id"]) for b in batches())
            end = time.perf_counter()
            out[key] = {"bytes": self.proxy.bytes_down, "vs_total": round(self.proxy.bytes_down / self.total_bytes, 3),
                        "vs_listed": round(self.proxy.bytes_down / self.listed_bytes, 3), "samples": samples,
                        "construct_s": round(built - t, 2), "epoch_s": round(end - built, 2),
                        "samples_per_s": round(samples / (end - built), 1),
                        "samples_per_s_with_construction": round(samples / (end - t), 1), "requests": self.proxy.connections}
            self.log(f"  first epoch, {key.replace('_', ' ')}: construction {built - t:.2f} s, {samples} samples in "
                     f"{end - built:.1f} s = {samples / (end - built):.1f} samples/s ({samples / (end - t):.1f} with the construction)"
                     + ("" if key.startswith("local") else
                        f", {self.proxy.bytes_down / 1e6:.2f} MB over the wire = {out[key]['vs_total']} x the shard files"
                        + (f" ({out[key]['vs_listed']} x the {self.listed_bytes / 1e6:.1f} MB the manifest lists)"
                           if self.listed_bytes != self.total_bytes else "")))
        co, a, b = out["cold_cache"], out["local"], out.pop("local_after")
        lo = out["local"] = {"samples_per_s": round((a["samples_per_s"] + b["samples_per_s"]) / 2, 1),
                             "samples_per_s_with_construction": round((a["samples_per_s_with_construction"]
                                                                       + b["samples_per_s_with_construction"]) / 2, 1),
                             "epochs": [a, b]}  # fmt: skip
        out["cold_vs_local"] = round(co["samples_per_s"] / lo["samples_per_s"], 3)
        out["cold_vs_local_with_construction"] = round(co["samples_per_s_with_construction"] / lo["samples_per_s_with_construction"], 3)
        self.log(f"  cold bucket ({self.latency_ms:g} ms per request, cache_dir, {rstream.download_ahead} downloads in flight "
                 f"per worker): first epoch at {out['cold_vs_local']} x the local shards' throughput (mean of the two local "
                 f"epochs, {lo['samples_per_s']} samples/s) "
                 f"({out['cold_vs_local_with_construction']} x with the construction)")
        out["bytes_after_cold"] = self.proxy.bytes_down
        return out

    def __exit__(self, *exc: object) -> None:
        RssSampler.exclude = set()
        self._stack.close()


def _finish(batch: dict[str, Any], cfg: LoaderConfig) -> dict[str, Any]:
    return finish_batch(batch, cfg)


def _normalized(loader: Iterable[dict[str, Any]], cfg: LoaderConfig) -> Iterable[dict[str, Any]]:
    for batch in loader:
        yield _finish(batch, cfg)


def _loader_bytes(paths: list[Path]) -> int:
    """Compressed bytes of the columns the loader reads (``LOADER_COLUMNS``), from the Parquet footers."""
    import pyarrow.parquet as pq

    total = 0
    for path in paths:
        meta = pq.read_metadata(path)
        for g in range(meta.num_row_groups):
            rg = meta.row_group(g)
            for c in range(rg.num_columns):
                col = rg.column(c)
                if col.path_in_schema.split(".")[0] in LOADER_COLUMNS:
                    total += col.total_compressed_size
    return total


def _fmt(name: str, p: dict[str, Any]) -> str:
    return (f"{name:<24} {p['samples_per_s']:8.1f} samples/s  p50 {p['p50_batch_ms']:7.1f} ms  "
            f"p95 {p['p95_batch_ms']:7.1f} ms  first batch {p['first_batch_s']:5.2f} s  peak RSS {p['peak_rss_mb']:7.1f} MB")
