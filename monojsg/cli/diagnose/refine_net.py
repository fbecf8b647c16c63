"""``monojsg diagnose refine-net``: can the refinement network learn depth from a perfect cue?"""

from __future__ import annotations

import argparse

from monojsg.cli.args import add_overrides, add_threads

HELP = "train the refinement network alone on cars with exact NOC: does it read depth from the cue?"
DESCRIPTION = """\
Trains the refinement network (no detector) on random one-car images of the synthetic default's
input size whose NOC map is exact and whose proposals carry the true dims, yaw and projected
centre, then reports the median |depth error| of held-out proposals before and after refinement
(monojsg.diagnostics.refine_probe). The cue is perfect, so a cost volume the network cannot learn from
here is a network problem, not a data one. One row per --variant:

  paper     the paper's cost volume [F(p), F(p^), p, p^] (model.refine defaults)
  residual  plus p^ - p in candidate steps (model.refine.residual_input)
  scale     plus the ROI's log size in feature cells (model.refine.roi_scale_input)
  all       residual + scale

--coverage P keeps the exact NOC on the car's own cells of a share P of the rows and puts uniform
junk elsewhere (background and the rows lidar missed), with the kept cells as the NOC confidence.
Geometric features only (refine.features=geo): the random feature maps carry no signal. About
40 s per variant and 100 steps on one CPU thread. Writes --json if given.
"""

VARIANTS = {
    "paper": {},
    "residual": {"residual_input": True},
    "scale": {"roi_scale_input": True},
    "all": {"residual_input": True, "roi_scale_input": True},
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--variant", nargs="+", choices=list(VARIANTS), default=["paper", "residual"],
                   help="cost-volume variants, one row each (default: paper residual)")
    p.add_argument("--steps", type=int, default=100, help="training steps per variant")
    p.add_argument("--batch", type=int, default=24, help="proposals per step")
    p.add_argument("--coverage", type=float, default=None,
                   help="keep the exact NOC on the car's cells of this share of the rows only, uniform junk "
                        "elsewhere (as lidar covers part of a car); the kept cells are the NOC confidence")
    p.add_argument("--lr", type=float, default=2e-3, help="Adam learning rate (the stage-2 configs' 2e-3)")
    add_overrides(p, "a model.refine option for every variant, e.g. --set num_candidates=16")
    p.add_argument("--seed", type=int, default=0)
    add_threads(p, default=1)
    p.add_argument("--json", default=None, help="write the rows here")


def run(args: argparse.Namespace) -> int:
    import json
    import sys
    from pathlib import Path

    import torch

    from monojsg.diagnostics.refine_probe import learn_perfect_cue
    from monojsg.models.config import RefineConfig
    from monojsg.train.config import ConfigError, from_dict, parse_overrides

    torch.set_num_threads(max(1, args.threads))
    try:
        base = {"features": "geo", **{k.removeprefix("model.refine."): v for k, v in parse_overrides(args.overrides)}}
        cfgs = [(name, from_dict(RefineConfig, {**base, **VARIANTS[name]}, "model.refine")) for name in args.variant]
    except ConfigError as exc:
        print(f"error: {exc} (--set KEY=VALUE takes a model.refine option)", file=sys.stderr)
        return 2
    rows = []
    print(f"{'variant':<10} {'median |dz| before':>19} {'after':>8} {'change':>8} {'improved':>9} {'s':>6}")
    for name, cfg in cfgs:
        r = learn_perfect_cue(cfg, steps=args.steps, batch=args.batch, lr=args.lr, seed=args.seed, coverage=args.coverage)
        rows.append({"variant": name, **base, **VARIANTS[name], **r})
        print(f"{name:<10} {r['median_abs_err_before_m']:>17.3f} m {r['median_abs_err_after_m']:>6.3f} m"
              f" {100 * r['median_rel_change']:>+7.1f}% {100 * r['frac_improved']:>8.0f}% {r['seconds']:>6.0f}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2, default=str))
    return 0
