"""``monojsg infer CKPT --shards S --out-dir R [--no-refine]``: KITTI result files and a timing summary."""

from __future__ import annotations

import argparse

from monojsg.cli.args import add_device, add_overrides, add_progress, add_threads, apply_threads

HELP = "run a trained model over shards: KITTI result files per frame and a timing summary"
DESCRIPTION = """\
Run a checkpoint of `monojsg train` (stage 1 or stage 2) over a shard directory and write one KITTI
result file per frame (`R/<frame_id>.txt`, 16 fields with the score, in the original image
coordinates), plus `R/timing.json` with the per-image model time (forward + decoding, and the
refinement when on), frames/s and peak memory.

With a stage-2 checkpoint (model.refine.enabled) the top-K proposals get the refined depth: the
refined depth combined with the proposal's class, dimensions, yaw and projected centre. --no-refine
runs the detector alone (same weights; the refinement is not even built), for the comparison.
Override any model option with --set, e.g. `--set model.refine.constraint=dense-geo` (depth by
constraint, Table 4) or `--set model.refine.top_k=50`.

--noc-source lidar / --noc-noise / --noc-dropout / --box-source gt are DIAGNOSTICS
(docs/refinement.md): they control the NOC and the box geometry the cost volume sees; 'lidar'
uses the shards' lidar and 'gt' their labels at test time.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", metavar="CKPT", help="checkpoint written by `monojsg train` (last.pt, ...)")
    parser.add_argument("--shards", required=True, help="shard directory written by 'monojsg preprocess' to run on")
    parser.add_argument("--split", default=None,
                        help="the split to read when the directory holds several (train and val written into one folder)")
    parser.add_argument("--out-dir", required=True, help="where the result files and timing.json go")
    parser.add_argument("--no-refine", action="store_true", help="the detector alone, without the refinement")
    add_overrides(parser, "override a config value of the checkpoint, e.g. model.refine.top_k=50")
    parser.add_argument("--batch-size", type=int, default=1, help="images per forward pass (timing: use 1)")
    parser.add_argument("--max-frames", type=int, default=None, help="only the first N frames")
    add_device(parser)
    add_threads(parser)
    parser.add_argument("--warmup", type=int, default=1, help="batches left out of the timing statistics")
    parser.add_argument("--resume", action="store_true", help="skip frames whose result file already exists")
    add_progress(parser)
    parser.add_argument("--depth-report", action="store_true",
                        help="also write R/depth_report.json: for the proposals matched to a GT (2D IoU >= "
                             "--match-iou), |depth error| before (proposal depth) and after refinement "
                             "(needs shards with labels and the refinement on)")
    parser.add_argument("--match-iou", type=float, default=0.5, help="2D IoU for --depth-report matching (0.5)")
    parser.add_argument("--noc-source", choices=["predicted", "lidar"], default=None,
                        help="DIAGNOSTIC (model.refine.noc_source): 'lidar' feeds the cost volume the shards' lidar "
                             "NOC where a lidar target exists (the head's elsewhere), i.e. it USES LIDAR AT TEST "
                             "TIME; never report it as a monocular result (default: the checkpoint's)")
    parser.add_argument("--noc-noise", type=float, default=None,
                        help="DIAGNOSTIC (model.refine.noc_noise): Gaussian sigma on each NOC component of the cost volume")
    parser.add_argument("--noc-dropout", type=float, default=None,
                        help="DIAGNOSTIC (model.refine.noc_dropout): share of NOC cells replaced by uniform values")
    parser.add_argument("--box-source", choices=["predicted", "gt"], default=None,
                        help="DIAGNOSTIC (model.refine.box_source): 'gt' places the cost volume's NOC with the "
                             "matched GT's dims, yaw and projected centre (proposals with 2D IoU >= "
                             "model.refine.iou_threshold), i.e. it USES LABELS AT TEST TIME (default: the checkpoint's)")
    parser.add_argument("--seed", type=int, default=0, help="torch seed (the NOC noise / dropout draws)")


def _peak_rss_mb() -> float:
    import resource
    import sys

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024.0 * 1024.0) if sys.platform == "darwin" else rss / 1024.0


def run(args: argparse.Namespace) -> int:
    import json
    import os
    import sys
    import time
    from pathlib import Path

    import numpy as np
    import torch
    from tqdm import tqdm

    from monojsg.datasets import ShardFrames, collate
    from monojsg.datasets.config import LoaderConfig
    from monojsg.diagnostics.test_time import from_config
    from monojsg.geometry import write_kitti_label
    from monojsg.models import build_model
    from monojsg.schema import ShardError
    from monojsg.train.checkpoint import CheckpointError, load_model_weights, open_checkpoint

    apply_threads(args)
    device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device)
    try:
        # The checkpoint's resolved config + --set overrides, validated by the trainer's own loader.
        ckpt, cfg = open_checkpoint(args.checkpoint, args.overrides)
    except CheckpointError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for key in ("noc_source", "noc_noise", "noc_dropout", "box_source"):
        if getattr(args, key) is not None:
            setattr(cfg.model.refine, key, getattr(args, key))
    torch.manual_seed(args.seed)
    was_refined = cfg.model.refine.enabled
    if args.no_refine:
        cfg.model.refine.enabled = False
    refine = cfg.model.refine.enabled
    try:
        model = build_model(cfg.model, from_config(cfg.model.refine))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    report = load_model_weights(model, ckpt["model"], args.checkpoint)
    if refine and any(k.startswith("refiner.") for k in report["missing"]):
        print(f"warning: {args.checkpoint} has no trained refinement weights (stage-1 checkpoint?)", file=sys.stderr)
    model.to(device).eval()

    try:
        loader_cfg = LoaderConfig.from_dict(dict(cfg.data.loader))
        frames = ShardFrames(args.shards, loader_cfg, augment=False, split=args.split)
    except (ShardError, FileNotFoundError, ValueError) as exc:
        print(f"error: {args.shards}: {exc}", file=sys.stderr)
        return 2
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ids = frames.frame_ids
    todo = list(range(len(ids) if args.max_frames is None else min(args.max_frames, len(ids))))
    if args.resume:
        todo = [i for i in todo if not (out_dir / f"{ids[i]}.txt").is_file()]

    depth_rep = None
    if args.depth_report:
        if not refine:
            print("error: --depth-report needs the refinement (a stage-2 checkpoint, without --no-refine)", file=sys.stderr)
            return 2
        from monojsg.diagnostics.refine_eval import DepthReport

        depth_rep = DepthReport(cfg.model.refine.num_candidates, cfg.model.classes, args.match_iou)

    times_ms: list[float] = []
    data_s = 0.0
    n_written = n_objects = 0
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    bar = tqdm(total=len(todo), unit="img", disable=args.no_progress, desc="infer")
    t_start = time.perf_counter()
    for bi, start in enumerate(range(0, len(todo), args.batch_size)):
        t0 = time.perf_counter()
        try:
            batch = collate([frames[i] for i in todo[start : start + args.batch_size]])
        except ShardError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        batch = {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in batch.items()}
        data_s += time.perf_counter() - t0
        with torch.no_grad():
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            t1 = time.perf_counter()
            try:
                outputs = model(batch)
            except KeyError as exc:  # e.g. noc_source=lidar on shards without lidar NOC
                print(f"error: {args.shards}: {exc.args[0]}", file=sys.stderr)
                return 2
            dets = model.predict(batch, outputs)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            dt = time.perf_counter() - t1
        if depth_rep is not None:
            try:
                depth_rep.update(outputs, batch)
            except KeyError as exc:
                print(f"error: {args.shards}: {exc.args[0]}", file=sys.stderr)
                return 2
        if bi >= args.warmup:
            times_ms += [1000.0 * dt / len(dets)] * len(dets)
        for fid, objs in zip(batch["frame_id"], dets):
            write_kitti_label(out_dir / f"{fid}.txt", objs, with_score=True)
            n_written += 1
            n_objects += len(objs)
        bar.update(len(dets))
        bar.set_postfix(ms=f"{1000.0 * dt / len(dets):.0f}")
    bar.close()
    wall = time.perf_counter() - t_start
    t = np.asarray(times_ms) if times_ms else np.zeros(0)
    summary = {
        "checkpoint": str(args.checkpoint),
        "shards": str(args.shards),
        "refine": refine,
        "checkpoint_has_refinement": was_refined,
        "constraint": cfg.model.refine.constraint if refine else None,
        "top_k": cfg.model.refine.top_k if refine else None,
        "noc_source": cfg.model.refine.noc_source if refine else None,
        "noc_noise": cfg.model.refine.noc_noise if refine else None,
        "noc_dropout": cfg.model.refine.noc_dropout if refine else None,
        "box_source": cfg.model.refine.box_source if refine else None,
        "frames": n_written,
        "objects": n_objects,
        "device": str(device),
        "threads": torch.get_num_threads(),
        "batch_size": args.batch_size,
        "input_size": list(loader_cfg.input_size),
        "model_ms_mean": float(t.mean()) if t.size else None,
        "model_ms_median": float(np.median(t)) if t.size else None,
        "model_ms_p95": float(np.percentile(t, 95)) if t.size else None,
        "timed_frames": int(t.size),
        "data_s": data_s,
        "wall_s": wall,
        "frames_per_s": n_written / wall if wall > 0 else None,
        "peak_rss_mb": _peak_rss_mb(),
        "peak_cuda_mb": torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None,
    }
    tmp = out_dir / ".timing.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2))
    os.replace(tmp, out_dir / "timing.json")
    if depth_rep is not None:
        from monojsg.diagnostics.refine_eval import format_depth_report

        rep = {"checkpoint": str(args.checkpoint), "shards": str(args.shards), "overrides": list(args.overrides),
               "noc_source": cfg.model.refine.noc_source, "noc_noise": cfg.model.refine.noc_noise,
               "noc_dropout": cfg.model.refine.noc_dropout, "box_source": cfg.model.refine.box_source,
               "sampling": cfg.model.refine.sampling, "lam": cfg.model.refine.lam,
               "uniform_step": cfg.model.refine.uniform_step, **depth_rep.summary()}
        tmp = out_dir / ".depth_report.json.tmp"
        tmp.write_text(json.dumps(rep, indent=2))
        os.replace(tmp, out_dir / "depth_report.json")
        print(format_depth_report(rep))
    ms = f"{summary['model_ms_mean']:.1f} ms/img (median {summary['model_ms_median']:.1f})" if t.size else "n/a"
    print(
        f"infer: {n_written} frames, {n_objects} objects → {out_dir}  | refine={'on' if refine else 'off'}"
        f"  model {ms} on {device} ({summary['threads']} threads)  | peak RSS {summary['peak_rss_mb']:.0f} MB"
    )
    return 0
