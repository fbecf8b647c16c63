"""``monojsg diagnose refine-curve CONFIG --init-from S1 --noise ...``: refinement gain against NOC quality."""

from __future__ import annotations

import argparse

from monojsg.cli.args import add_overrides, add_threads, apply_threads

HELP = "how good must the NOC be? train stage 2 per NOC quality (lidar NOC + noise) and plot the depth gain"
DESCRIPTION = """\
DIAGNOSTIC (it uses lidar NOC, and with --box-source gt the labels, at test time;
docs/refinement.md). For each --noise sigma (and
--dropout share), train stage 2 of CONFIG on the same fixed stage-1 checkpoint (--init-from; the
detector frozen, the same iterations and seed) with the cost volume fed the shards' lidar NOC plus
that noise (model.refine.noc_source=lidar), then evaluate on the val shards with the same NOC
setting: median |depth error| before / after refinement of the top-K detections matched to a GT
(2D IoU >= 0.5), and Car AP|R40 refined / unrefined. One more point trains and evaluates with the
NOC head's own prediction (noc_source=predicted), unless --no-predicted. --box-source gt
repeats the points with the matched GT's dims, yaw and projected centre placing the NOC
(model.refine.box_source=gt): the geometric cue made good, to see whether the learned refinement
uses it (with the detector's box the scale ambiguity caps it; docs/refinement.md).

Writes OUT/points/<name>/ (the stage-2 run, result.json), OUT/curve.json and OUT/curve.png (the
relative median gain and the Car 3D AP@0.5 gain against the NOC L1 of the cost volume's map at the
lidar cells, with the trained NOC head's L1 marked). Resumable per point: a finished point is
reused, an interrupted one resumes its training from its last.pt.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", metavar="CONFIG", help="stage-2 config (e.g. monojsg/configs/synth_refine.yaml) or packaged name")
    p.add_argument("--init-from", default=None, help="the fixed stage-1 checkpoint (default: the config's model.init_from)")
    p.add_argument("--out-dir", required=True, help="output folder (resumable)")
    p.add_argument("--noise", type=float, nargs="*", default=[0.0, 0.05, 0.1, 0.2, 0.4],
                   help="Gaussian sigma on each lidar NOC component, one point each (none: only the predicted point)")
    p.add_argument("--dropout", type=float, default=0.0, help="share of NOC cells replaced by uniform values (all points)")
    p.add_argument("--no-predicted", action="store_true", help="skip the point with the NOC head's own prediction")
    p.add_argument("--box-source", nargs="+", choices=["predicted", "gt"], default=["predicted"],
                   help="the box geometry that places the NOC, one set of points each: 'predicted' (the "
                        "detector's dims, yaw, projected centre) and/or 'gt' (the matched GT's: a DIAGNOSTIC "
                        "that uses labels at test time, model.refine.box_source)")
    p.add_argument("--plot-only", action="store_true",
                   help="train and evaluate nothing: draw curve.json / curve.png from the points of this set "
                        "that are finished under OUT/points (e.g. points run by several processes)")
    p.add_argument("--iters", type=int, default=300, help="stage-2 iterations per point")
    p.add_argument("--seed", type=int, default=0, help="seed of every point (training and the evaluation's noise)")
    p.add_argument("--train-shards", default=None, help="default: the config's data.train_shards")
    p.add_argument("--val-shards", default=None, help="default: the config's data.val_shards")
    p.add_argument("--max-val-frames", type=int, default=None, help="evaluate on the first N val frames only")
    add_threads(p)
    add_overrides(p, "more config overrides for every point (e.g. optim.lr=2e-3)")


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from monojsg.diagnostics.refine_curve import curve_points, refine_curve
    from monojsg.train.config import ConfigError, load_config, resolve_config_path

    apply_threads(args)
    cfg_path = resolve_config_path(args.config)
    try:
        base = load_config(cfg_path, args.overrides)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    init = args.init_from or base.model.init_from
    train_shards = args.train_shards or base.data.train_shards
    val_shards = args.val_shards or base.data.val_shards
    for what, v in (("--init-from (a stage-1 checkpoint)", init), ("--train-shards", train_shards), ("--val-shards", val_shards)):
        if not v:
            print(f"error: {what} is not set (nor in {cfg_path})", file=sys.stderr)
            return 2
    if not Path(init).is_file():
        print(f"error: --init-from {init}: not found", file=sys.stderr)
        return 2
    points = curve_points(args.noise, args.dropout, not args.no_predicted, args.box_source)
    if not points:
        print("error: no point to run (--noise is empty and --no-predicted given)", file=sys.stderr)
        return 2
    return refine_curve(cfg_path, args.overrides, args.out_dir, points, init, train_shards, val_shards, args.iters,
                        args.seed, args.max_val_frames, args.plot_only)  # fmt: skip
