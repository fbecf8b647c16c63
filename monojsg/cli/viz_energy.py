"""``monojsg viz energy``: depth-energy curves of each object's GT NOC (the paper's Fig. 4)."""

from __future__ import annotations

import argparse

HELP = "depth-energy curves per object: mean reprojection error of its NOC as its depth moves"
DESCRIPTION = (
    "For every object with NOC samples, the geometric energy mean||p - pi(K, R*noc + P_o(dz))|| as the box "
    "centre slides along its viewing ray by dz in [-range, +range] m, from the ground-truth NOC targets. One "
    "PNG per frame with a subplot per object and the GT depth marked; the minimum should sit at dz = 0."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("shards", help="shard directory written by 'monojsg preprocess' (or one of its manifest files)")
    p.add_argument("--split", default=None,
                   help="the split to read when the directory holds several (train and val written into one folder)")
    sel = p.add_mutually_exclusive_group()
    sel.add_argument("--frame-id", nargs="+", help="frame id(s)")
    sel.add_argument("--index", type=int, nargs="+", help="frame index(es) in manifest order")
    sel.add_argument("--sample", type=int, help="N random frames (deterministic with --seed)")
    p.add_argument("--seed", type=int, default=0, help="seed of --sample")
    p.add_argument("--out-dir", required=True, help="folder for energy_<frame_id>.png and energy_summary.json")
    p.add_argument("--class", dest="classes", nargs="+", help="only these classes")
    p.add_argument("--range", dest="range_m", type=float, default=1.6, help="half-width of the dz range (m)")
    p.add_argument("--steps", type=int, default=81, help="number of dz samples")
    p.add_argument("--min-samples", type=int, default=5, help="skip objects with fewer NOC samples")


def run(args: argparse.Namespace) -> int:
    import json
    import sys
    from pathlib import Path

    import numpy as np

    from monojsg.schema import ShardError, ShardReader
    from monojsg.visualization import frame_energy_curves, plot_energy_curves
    from monojsg.visualization.select import select_indices

    try:
        reader = ShardReader(args.shards, split=args.split)
        idx = select_indices(reader, args.frame_id, args.index, args.sample, args.seed)
    except (ShardError, KeyError, IndexError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out_dir)
    deltas = np.linspace(-args.range_m, args.range_m, args.steps)
    summary = []
    for i in idx:
        rec = reader[i]
        curves = frame_energy_curves(rec, deltas, args.classes, args.min_samples)
        if not curves:
            of = f" of class {', '.join(args.classes)}" if args.classes else ""
            print(f"{rec.frame_id}: no object{of} with ≥ {args.min_samples} NOC samples; nothing written")
            continue
        stem = rec.frame_id.replace("/", "_")
        path = plot_energy_curves(
            curves, f"{rec.dataset} frame {rec.frame_id}: GT geometric energy", out / f"energy_{stem}.png"
        )
        print(path)
        summary += [
            {"frame_id": rec.frame_id, "object": c["object"], "class": c["class"], "argmin_delta_m": c["argmin_delta"]}
            for c in curves
        ]
    reader.close()
    if summary:
        worst = max(abs(s["argmin_delta_m"]) for s in summary)
        print(f"{len(summary)} objects; largest |argmin dz| = {worst:.3f} m (step {deltas[1] - deltas[0]:.3f} m)")
        (out / "energy_summary.json").write_text(json.dumps(summary, indent=1))
    return 0
