"""``monojsg diagnose refine-curve CONFIG --init-from S1 --noise ...``: refinement gain against NOC quality."""

from __future__ import annotations

import argparse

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
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch default)")
    p.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                   help="more config overrides for every point (e.g. optim.lr=2e-3)")


def _points(args) -> list[dict]:
    pts = []
    for box in dict.fromkeys(args.box_source):
        tag = "" if box == "predicted" else "_gtbox"
        pts += [{"name": f"lidar_noise{s:g}_drop{args.dropout:g}{tag}", "source": "lidar", "noise": float(s),
                 "dropout": float(args.dropout), "box": box} for s in args.noise]  # fmt: skip
        if not args.no_predicted:
            pts.append({"name": f"predicted{tag}", "source": "predicted", "noise": 0.0, "dropout": 0.0, "box": box})
    return pts


def _write_json(path, data) -> None:
    import json
    import os

    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def _row(pt: dict, res: dict) -> dict:
    d = res["depth"]
    ar, au = res["ap_refined"], res["ap_unrefined"]
    key = "Car_3d_moderate_R40_loose"
    return {
        "name": pt["name"], "noc_source": pt["source"], "noc_noise": pt["noise"], "noc_dropout": pt["dropout"],
        "box_source": pt.get("box", "predicted"),
        "noc_l1": d.get("refine_noc_l1"), "head_noc_l1": d.get("head_noc_l1"), "matched": d.get("matched"),
        "median_before_m": d.get("median_abs_err_before_m"), "median_after_m": d.get("median_abs_err_after_m"),
        "median_rel_change": d.get("median_rel_change"), "frac_improved": d.get("frac_improved"),
        "car_3d_mod_r40_iou05_refined": ar.get(key), "car_3d_mod_r40_iou05_unrefined": au.get(key),
        "car_bev_mod_r40_iou05_refined": ar.get("Car_bev_moderate_R40_loose"),
        "car_bev_mod_r40_iou05_unrefined": au.get("Car_bev_moderate_R40_loose"),
    }  # fmt: skip


def _plot(rows: list[dict], path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    boxes = list(dict.fromkeys(r.get("box_source", "predicted") for r in rows))

    def gain(r):
        return -100.0 * r["median_rel_change"] if r["median_rel_change"] is not None else float("nan")

    def ap_gain(r):
        a, b = r["car_3d_mod_r40_iou05_refined"], r["car_3d_mod_r40_iou05_unrefined"]
        return a - b if a is not None and b is not None else float("nan")

    for a, f, lab in ((ax[0], gain, "median |Δz| reduction (%)"),
                      (ax[1], ap_gain, "Car 3D AP|R40@0.5 mod.: refined − unrefined")):  # fmt: skip
        for k, box in enumerate(boxes):
            sub = [r for r in rows if r.get("box_source", "predicted") == box and r["noc_l1"] is not None]
            lidar = sorted((r for r in sub if r["noc_source"] == "lidar"), key=lambda r: r["noc_l1"])
            what = "detector's box" if box == "predicted" else "GT box (diagnostic)"
            if lidar:
                a.plot([r["noc_l1"] for r in lidar], [f(r) for r in lidar], "o-", color=f"C{2 * k}",
                       label=f"lidar NOC + noise σ, {what}")  # fmt: skip
                for r in lidar:
                    a.annotate(f"σ={r['noc_noise']:g}", (r["noc_l1"], f(r)), textcoords="offset points", xytext=(4, 4), fontsize=8)
            for r in (r for r in sub if r["noc_source"] == "predicted"):
                a.plot([r["noc_l1"]], [f(r)], "s", color=f"C{2 * k + 1}", label=f"NOC head's prediction, {what}")
        head = next((r["head_noc_l1"] for r in rows if r["head_noc_l1"] is not None), None)
        if head is not None:
            a.axvline(head, color="0.4", ls="--", lw=1, label=f"trained NOC head: L1 {head:.3f}")
        a.axhline(0, color="k", lw=0.5)
        a.set_xlabel("NOC L1 of the cost volume's map (lidar cells)")
        a.set_ylabel(lab)
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    fig.suptitle("MonoJSG refinement gain against NOC quality (diagnostic: lidar NOC at test time)", fontsize=10)
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)


def run(args: argparse.Namespace) -> int:
    import json
    import sys
    import time
    from pathlib import Path

    import torch

    from monojsg.cli.train import resolve_config_path
    from monojsg.models import build_model
    from monojsg.schema import ShardError
    from monojsg.train.checkpoint import CheckpointError, load_checkpoint, load_model_weights
    from monojsg.train.config import ConfigError, load_config
    from monojsg.train.data import build_loader
    from monojsg.train.distributed import DistInfo
    from monojsg.train.trainer import Trainer
    from monojsg.train.validation import evaluate_refinement, ground_truth_from_shards

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    out = Path(args.out_dir)
    (out / "points").mkdir(parents=True, exist_ok=True)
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
    if not _points(args):
        print("error: no point to run (--noise is empty and --no-predicted given)", file=sys.stderr)
        return 2
    rows: list[dict] = []
    gt = None
    t_all = time.perf_counter()
    for pt in _points(args):
        pdir = out / "points" / pt["name"]
        result = pdir / "result.json"
        if result.is_file():
            res = json.loads(result.read_text())
            print(f"[{pt['name']}] reused {result}")
            rows.append(_row(pt, res))
            continue
        if args.plot_only:
            print(f"[{pt['name']}] not finished: left out (--plot-only)")
            continue
        sets = [*args.overrides, "model.refine.enabled=true", f"model.init_from={init}", "model.freeze_detector=true",
                f"model.refine.noc_source={pt['source']}", f"model.refine.noc_noise={pt['noise']}",
                f"model.refine.noc_dropout={pt['dropout']}", f"model.refine.box_source={pt['box']}",
                f"train.max_iters={args.iters}", f"seed={args.seed}",
                f"data.train_shards={train_shards}", "data.val_shards=null", "train.val_every=0",
                "train.progress=false"]  # fmt: skip
        t0 = time.perf_counter()
        try:
            cfg = load_config(cfg_path, sets)
            last = pdir / "last.pt"
            done = last.is_file() and int(load_checkpoint(last)["iteration"]) >= args.iters
            if not done:
                print(f"[{pt['name']}] training stage 2 for {args.iters} iterations "
                      f"({'resuming' if last.is_file() else 'from ' + str(init)})", flush=True)  # fmt: skip
                Trainer(cfg, pdir).fit(resume=last if last.is_file() else None)
            ck = load_checkpoint(last)
            cfg.model.init_from = None
            model = build_model(cfg.model)
            load_model_weights(model, ck["model"], str(last))
            cfg.data.val_shards = val_shards
            loader = build_loader(cfg, "val", DistInfo())
            if gt is None:
                gt = ground_truth_from_shards(val_shards, split=cfg.data.val_split)
            torch.manual_seed(args.seed)  # the evaluation's NOC noise draws
            res = evaluate_refinement(model, loader, torch.device("cpu"), cfg.model.classes, gt,
                                      max_frames=args.max_val_frames)  # fmt: skip
        except (ConfigError, CheckpointError, ShardError, FileNotFoundError, KeyError) as exc:
            print(f"error: [{pt['name']}] {exc}", file=sys.stderr)
            return 2
        res.update(point=pt, iterations=int(ck["iteration"]), init_from=str(init), seconds=time.perf_counter() - t0)
        _write_json(result, res)
        row = _row(pt, res)
        rows.append(row)
        rel = row["median_rel_change"]
        print(f"[{pt['name']}] NOC L1 {row['noc_l1']}; median |Δz| {row['median_before_m']} → {row['median_after_m']} m"
              f" ({'n/a' if rel is None else f'{100 * rel:+.1f} %'}); {time.perf_counter() - t0:.0f} s", flush=True)  # fmt: skip
    if not rows:
        print("error: no finished point to draw", file=sys.stderr)
        return 2
    summary = {"config": str(cfg_path), "init_from": str(init), "iters": args.iters, "seed": args.seed,
               "train_shards": str(train_shards), "val_shards": str(val_shards), "dropout": args.dropout,
               "diagnostic": "noc_source=lidar uses lidar NOC and box_source=gt the labels at test time", "points": rows,
               "head_noc_l1": next((r["head_noc_l1"] for r in rows if r["head_noc_l1"] is not None), None)}  # fmt: skip
    _write_json(out / "curve.json", summary)
    _plot(rows, out / "curve.png")
    print(f"{'point':<32} {'NOC L1':>7} {'median before':>14} {'after':>8} {'change':>8} {'3D AP@0.5 unref':>16} {'refined':>8}")
    for r in rows:
        def f(v, fmt):
            return format(v, fmt) if v is not None else "n/a"
        rel = None if r["median_rel_change"] is None else 100 * r["median_rel_change"]
        print(f"{r['name']:<32} {f(r['noc_l1'], '7.3f')} {f(r['median_before_m'], '14.3f')} {f(r['median_after_m'], '8.3f')}"
              f" {f(rel, '+7.1f')}% {f(r['car_3d_mod_r40_iou05_unrefined'], '16.2f')} {f(r['car_3d_mod_r40_iou05_refined'], '8.2f')}")  # fmt: skip
    print(f"trained NOC head L1: {summary['head_noc_l1']}; wrote {out / 'curve.json'} and {out / 'curve.png'} "
          f"in {time.perf_counter() - t_all:.0f} s")  # fmt: skip
    return 0
