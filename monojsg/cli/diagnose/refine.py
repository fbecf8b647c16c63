"""``monojsg diagnose refine CKPT --shards S``: the ceiling of the 2D–3D constraint for a trained detector."""

from __future__ import annotations

import argparse

from monojsg.cli.args import add_overrides, add_progress, add_threads, apply_threads

HELP = "how far could the refinement bring the depth? the 2D-3D constraint's ceiling from lidar NOC"
DESCRIPTION = """\
Before (or instead of) training the refinement, measure what its geometric constraint can deliver
with the detector you have. For each top-K detection matched to a GT (2D IoU >= 0.5), the GT
object's lidar NOC cells (from the shards, at --noc-stride; 1 = nearly every lidar point at its own
pixel) are placed at each candidate depth with the GT or the predicted NOC, dims, yaw and projected
centre, and the depth minimising the dense pixel energy mean |proj(NOC) - p| is taken (the paper's
dense-geo constraint at point level, on a --step grid within --span of the proposal's depth).

Rows: all inputs from the GT (the resolution bound), one input from the detector at a time, and
all from the detector. Each row gives the median |depth error| against the proposal's own, and the
best fixed blend w*z_geo + (1-w)*z_prop (w fitted on the same data: an optimistic bound). If the
"all pred." row's best blend barely beats the proposal depth, a refinement fed these inputs has
nothing to learn: improve the stage-1 quantity its row names first. Works on stage-1 and stage-2
checkpoints (the refinement itself is not run). Writes --json if given.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", metavar="CKPT", help="checkpoint written by `monojsg train`")
    p.add_argument("--shards", required=True, help="shard directory with labels and lidar NOC (e.g. the val split)")
    p.add_argument("--split", default=None, help="the split to read when the directory holds several")
    p.add_argument("--noc-stride", type=int, default=1, help="stride of the GT NOC cells (1: per pixel; 4: the NOC head's cells)")
    p.add_argument("--top-k", type=int, default=20, help="detections per image (as the refinement's top-K)")
    p.add_argument("--span", type=float, default=8.0, help="candidate depths within +- SPAN m of the proposal depth")
    p.add_argument("--step", type=float, default=0.05, help="candidate spacing (m)")
    p.add_argument("--match-iou", type=float, default=0.5, help="2D IoU for matching a proposal to a GT")
    p.add_argument("--batch-size", type=int, default=4, help="images per forward pass")
    p.add_argument("--max-frames", type=int, default=None, help="only the first N frames")
    add_threads(p)
    add_overrides(p, "override a config value of the checkpoint")
    p.add_argument("--json", default=None, help="write the summary here")
    add_progress(p)


def run(args: argparse.Namespace) -> int:
    import json
    import os
    import sys
    from pathlib import Path

    import torch
    from tqdm import tqdm

    from monojsg.datasets import ShardFrames, collate
    from monojsg.datasets.config import LoaderConfig
    from monojsg.diagnostics.refine_ceiling import CeilingReport, format_ceiling
    from monojsg.models import build_model
    from monojsg.models.monojsg_model import detection_proposals
    from monojsg.schema import ShardError
    from monojsg.train.checkpoint import CheckpointError, load_model_weights, open_checkpoint

    apply_threads(args)
    try:
        ckpt, cfg = open_checkpoint(args.checkpoint, args.overrides)
    except CheckpointError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    cfg.model.refine.enabled = False  # the detector alone
    model = build_model(cfg.model)
    load_model_weights(model, ckpt["model"], args.checkpoint)
    model.eval()
    try:
        # the model reads only the image and calibration; the NOC targets come at --noc-stride
        loader = LoaderConfig.from_dict({**dict(cfg.data.loader), "noc_stride": args.noc_stride})
        frames = ShardFrames(args.shards, loader, augment=False, split=args.split)
        report = CeilingReport(args.span, args.step, iou_threshold=args.match_iou)
    except (ShardError, FileNotFoundError, ValueError) as exc:
        print(f"error: {args.shards}: {exc}", file=sys.stderr)
        return 2
    n = len(frames) if args.max_frames is None else min(args.max_frames, len(frames))
    bar = tqdm(total=n, unit="img", disable=args.no_progress, desc="diagnose")
    for start in range(0, n, args.batch_size):
        idx = range(start, min(start + args.batch_size, n))
        try:
            batch = collate([frames[i] for i in idx])
        except ShardError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        if "boxes2d" not in batch:
            print(f"error: {args.shards}: the shards carry no labels (needed for the ceiling)", file=sys.stderr)
            return 2
        with torch.no_grad():
            out = model(batch)
            props, _ = detection_proposals(model.decode(out, batch, k=args.top_k), args.top_k)
            report.update(props, out["noc"], cfg.model.down_ratio, batch, args.noc_stride)
        bar.update(len(idx))
    bar.close()
    summary = {"checkpoint": str(args.checkpoint), "shards": str(args.shards), "noc_stride": args.noc_stride,
               "top_k": args.top_k, "frames": n, **report.summary()}
    print(format_ceiling(summary))
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(summary, indent=2))
        os.replace(tmp, path)
    return 0 if summary.get("matched") else 1
