"""``monojsg test CONFIG CKPT``: inference over the config's validation shards, then the evaluation."""

from __future__ import annotations

import argparse

from monojsg.cli.args import add_device, add_overrides, add_progress

HELP = "test a checkpoint: inference over the validation shards, then KITTI AP or the Waymo metrics"
DESCRIPTION = """\
mmdetection3d's `tools/test.py CONFIG CKPT` for monojsg: build CONFIG's model with the weights of
CKPT, run it over CONFIG's data.val_shards (or --shards DIR; --split NAME where the folder holds
several splits), and
evaluate the results against the ground truth the shards store, with the official protocols:

  KITTI  AP|R40 and AP|R11 for 2D, BEV, 3D and AOS (the values `monojsg eval kitti` gives on the
         label_2 files the shards were made from)
  Waymo  3D AP / APH by level and range (--mode let: camera-only LET-AP), as `monojsg eval waymo`

Prints the evaluation's table and writes, under --out-dir (default: CKPT's folder/test/<shards>):
  results/<frame_id>.txt   KITTI result files (16 fields with the score, original image coordinates)
  timing.json              the per-image model time, frames/s, peak memory (as `monojsg infer`)
  metrics.json             every metric (KITTI: eval kitti --json's layout; Waymo: 0-1 scale)
  eval.txt                 the printed table

A shard set without labels (KITTI testing/) gets its result files only. The steps apart:
`monojsg infer` then `monojsg eval kitti|waymo`.

  monojsg test kitti_cpu runs/kitti_cpu/last.pt
  monojsg test kitti_monojsg_stage2 runs/kitti_monojsg_stage2/last.pt --shards runs/shards/kitti/train
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", metavar="CONFIG",
                   help="the YAML config (a path or a packaged name: kitti_cpu, kitti_monojsg, waymo_cpu, ...); its "
                        "model is built and its data.val_shards are tested")  # fmt: skip
    p.add_argument("checkpoint", metavar="CKPT", help="checkpoint written by `monojsg train` (WORK_DIR/last.pt)")
    p.add_argument("--shards", metavar="DIR", help="shard directory to test instead of data.val_shards")
    p.add_argument("--split", metavar="NAME",
                   help="the split to test when the shard folder holds several (default: data.val_split with the "
                        "config's val shards)")  # fmt: skip
    p.add_argument("--out-dir", metavar="D", help="where results/, timing.json, metrics.json and eval.txt go "
                                                  "(default: CKPT's folder/test/<shard folder>)")  # fmt: skip
    p.add_argument("--no-refine", action="store_true", help="the detector alone, without the refinement")
    add_overrides(p, "override CONFIG values (dotted keys, YAML values), e.g. model.refine.top_k=50")
    p.add_argument("--batch-size", type=int, default=1, help="images per forward pass")
    add_device(p)
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: the config's train.threads, else "
                                                          "torch's default)")  # fmt: skip
    p.add_argument("--resume", action="store_true", help="keep result files already written, infer the other frames")
    p.add_argument("--mode", choices=("3d", "let"), default="3d",
                   help="Waymo: 3D AP/APH, or the camera-only LET-AP/APH/APL (ignored for KITTI)")
    p.add_argument("--vehicle-iou", type=float, default=None,
                   help="Waymo: vehicle IoU threshold (default 0.7 with --mode 3d, 0.5 with let)")
    p.add_argument("--quiet", action="store_true", help="KITTI: print only the compact table, not the devkit's blocks")
    add_progress(p)


def run(args: argparse.Namespace) -> int:
    import sys
    import time
    from pathlib import Path

    import torch

    from monojsg.diagnostics.test_time import from_config
    from monojsg.evaluation.kitti import evaluate_kitti_shards
    from monojsg.evaluation.waymo import WaymoEvalConfig, evaluate_waymo, load_shards_and_results
    from monojsg.geometry import DataFormatError
    from monojsg.schema import Manifest, ShardError
    from monojsg.train.checkpoint import CheckpointError
    from monojsg.train.config import ConfigError, load_config, resolve_config_path
    from monojsg.train.inference import infer_shards, load_inference_model

    def fail(msg: str) -> int:
        print(f"error: {msg}", file=sys.stderr)
        return 2

    try:
        cfg = load_config(resolve_config_path(args.config), args.overrides)
        shards = args.shards or cfg.data.val_shards
        if not shards:
            raise ValueError("the config has no data.val_shards: pass --shards DIR")
        split = args.split or (None if args.shards else cfg.data.val_split)
        manifest = Manifest.read(shards, split=split)
    except (ConfigError, ShardError, ValueError) as exc:
        return fail(str(exc))
    threads = args.threads or cfg.train.threads
    if threads > 0:
        torch.set_num_threads(threads)
    name = Path(str(shards).rstrip("/")).name + (f"_{split}" if split else "")
    out = Path(args.out_dir) if args.out_dir else Path(args.checkpoint).parent / "test" / name
    results = out / "results"
    t0 = time.perf_counter()
    try:
        net = load_inference_model(args.checkpoint, cfg=cfg, no_refine=args.no_refine, inputs_for=from_config,
                                   device=args.device)
        timing = infer_shards(net, shards, results, batch_size=args.batch_size, resume=args.resume,
                              progress=not args.no_progress, timing_file=out / "timing.json", split=split)  # fmt: skip
    except (CheckpointError, KeyError) as exc:
        return fail(str(exc))
    except (ShardError, FileNotFoundError, ValueError) as exc:
        return fail(f"{shards}: {exc}")
    head = (f"test: {args.checkpoint} on {shards} ({manifest.dataset} {manifest.split}, {timing['frames']} frames, "
            f"refine {'on' if net.refine else 'off'}): {timing['objects']} detections in "
            f"{time.perf_counter() - t0:.1f} s → {results}")  # fmt: skip
    print(head)
    if manifest.config.get("labelled") is False:
        print(f"{shards} has no labels ({manifest.split}): result files written, nothing evaluated")
        return 0
    try:
        if manifest.dataset == "waymo":
            wcfg = WaymoEvalConfig.for_mode(args.mode, args.vehicle_iou)
            gt, pred, conv = load_shards_and_results(shards, results, point_counts=wcfg.point_counts, split=split)
            result = evaluate_waymo(gt, pred, wcfg)
            table = conv.describe(wcfg.point_counts) + "\n" + result.format_report()
        else:
            result = evaluate_kitti_shards(shards, results, split=split)
            table = ("" if args.quiet else result.format_report()) + result.headline()
    except (DataFormatError, ShardError, ValueError) as exc:
        return fail(str(exc))
    print(table.rstrip("\n"))
    (out / "eval.txt").write_text(head + "\n" + table.rstrip("\n") + "\n")
    result.to_json(out / "metrics.json")
    print(f"wrote {out / 'metrics.json'}, {out / 'eval.txt'}, {out / 'timing.json'}")
    return 0
