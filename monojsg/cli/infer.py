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


def run(args: argparse.Namespace) -> int:
    import json
    import os
    import sys
    from pathlib import Path

    import torch

    from monojsg.diagnostics.test_time import from_config
    from monojsg.schema import ShardError
    from monojsg.train.checkpoint import CheckpointError
    from monojsg.train.inference import format_summary, infer_shards, load_inference_model

    apply_threads(args)
    torch.manual_seed(args.seed)
    diagnostics = {key: getattr(args, key) for key in ("noc_source", "noc_noise", "noc_dropout", "box_source")
                   if getattr(args, key) is not None}  # fmt: skip
    try:
        # The checkpoint's resolved config + --set overrides, validated by the trainer's own loader; the
        # diagnostics' test-time inputs (lidar NOC, noise, GT boxes) plugged into the model's hook.
        net = load_inference_model(args.checkpoint, args.overrides, no_refine=args.no_refine, refine_options=diagnostics,
                                   inputs_for=from_config, device=args.device)  # fmt: skip
    except (CheckpointError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    cfg = net.cfg
    depth_rep = None
    if args.depth_report:
        if not net.refine:
            print("error: --depth-report needs the refinement (a stage-2 checkpoint, without --no-refine)", file=sys.stderr)
            return 2
        from monojsg.diagnostics.refine_eval import DepthReport

        depth_rep = DepthReport(cfg.model.refine.num_candidates, cfg.model.classes, args.match_iou)
    try:
        summary = infer_shards(net, args.shards, args.out_dir, batch_size=args.batch_size, max_frames=args.max_frames,
                               warmup=args.warmup, resume=args.resume, progress=not args.no_progress,
                               on_batch=None if depth_rep is None else depth_rep.update, split=args.split)  # fmt: skip
    except KeyError as exc:  # e.g. noc_source=lidar on shards without lidar NOC, or a depth report without labels
        print(f"error: {args.shards}: {exc.args[0]}", file=sys.stderr)
        return 2
    except (ShardError, FileNotFoundError, ValueError) as exc:
        print(f"error: {args.shards}: {exc}", file=sys.stderr)
        return 2
    out_dir = Path(args.out_dir)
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
    print(format_summary(summary, out_dir))
    return 0
