"""The NOC-quality curve: how good must the NOC be for the refinement to pay (``monojsg diagnose refine-curve``).

A **diagnostic**: its points feed the cost volume lidar NOC (plus noise), and with the GT-box
points the labels, at test time (``docs/refinement.md``, "Findings"). Each point trains stage 2 on
the same fixed stage-1 checkpoint (the detector frozen, the same iterations and seed) and is
evaluated with the same test-time inputs: median |depth error| before / after refinement of the
top-K detections matched to a GT, and Car AP|R40 refined / unrefined. Resumable per point.
"""

from __future__ import annotations

import json
import os
from pathlib import Path


def curve_points(noise: list[float], dropout: float = 0.0, predicted: bool = True,
                 box_sources: tuple[str, ...] | list[str] = ("predicted",)) -> list[dict]:  # fmt: skip
    """The curve's points: per box source, one lidar point per noise σ (all with ``dropout``), then the
    NOC head's own prediction (unless not ``predicted``). Each ``{name, source, noise, dropout, box}``."""
    pts = []
    for box in dict.fromkeys(box_sources):
        tag = "" if box == "predicted" else "_gtbox"
        pts += [{"name": f"lidar_noise{s:g}_drop{dropout:g}{tag}", "source": "lidar", "noise": float(s),
                 "dropout": float(dropout), "box": box} for s in noise]  # fmt: skip
        if predicted:
            pts.append({"name": f"predicted{tag}", "source": "predicted", "noise": 0.0, "dropout": 0.0, "box": box})
    return pts


def _write_json(path: Path, data) -> None:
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


def refine_curve(cfg_path: str | Path, overrides: list[str], out_dir: str | Path, points: list[dict], init: str,
                 train_shards: str, val_shards: str, iters: int = 300, seed: int = 0,
                 max_val_frames: int | None = None, plot_only: bool = False) -> int:  # fmt: skip
    """Train and evaluate each point (resumable), then write ``curve.json`` and ``curve.png`` under ``out_dir``.

    Every point trains stage 2 of the config at ``cfg_path`` (+ ``overrides``) from the fixed stage-1
    checkpoint ``init`` (detector frozen) with the point's test-time inputs
    (:func:`monojsg.diagnostics.test_time.from_config`) and evaluates it on ``val_shards`` with the
    same inputs (:func:`~monojsg.diagnostics.refine_eval.evaluate_refinement`). Prints one line per
    point and the table; returns the exit code (2 with the error on stderr).
    """
    import sys
    import time

    import torch

    from monojsg.evaluation.kitti import read_shard_ground_truth
    from monojsg.models import build_model
    from monojsg.schema import ShardError
    from monojsg.train.checkpoint import CheckpointError, load_checkpoint, load_model_weights
    from monojsg.train.config import ConfigError, load_config
    from monojsg.train.data import build_loader
    from monojsg.train.distributed import DistInfo
    from monojsg.train.trainer import Trainer

    from .refine_eval import evaluate_refinement
    from .test_time import from_config

    out = Path(out_dir)
    (out / "points").mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    gt = None
    t_all = time.perf_counter()
    for pt in points:
        pdir = out / "points" / pt["name"]
        result = pdir / "result.json"
        if result.is_file():
            res = json.loads(result.read_text())
            print(f"[{pt['name']}] reused {result}")
            rows.append(_row(pt, res))
            continue
        if plot_only:
            print(f"[{pt['name']}] not finished: left out (--plot-only)")
            continue
        sets = [*overrides, "model.refine.enabled=true", f"model.init_from={init}", "model.freeze_detector=true",
                f"model.refine.noc_source={pt['source']}", f"model.refine.noc_noise={pt['noise']}",
                f"model.refine.noc_dropout={pt['dropout']}", f"model.refine.box_source={pt['box']}",
                f"train.max_iters={iters}", f"seed={seed}",
                f"data.train_shards={train_shards}", "data.val_shards=null", "train.val_every=0",
                "train.progress=false"]  # fmt: skip
        t0 = time.perf_counter()
        try:
            cfg = load_config(cfg_path, sets)
            last = pdir / "last.pt"
            done = last.is_file() and int(load_checkpoint(last)["iteration"]) >= iters
            if not done:
                print(f"[{pt['name']}] training stage 2 for {iters} iterations "
                      f"({'resuming' if last.is_file() else 'from ' + str(init)})", flush=True)  # fmt: skip
                Trainer(cfg, pdir, test_time_inputs=from_config(cfg.model.refine)).fit(resume=last if last.is_file() else None)
            ck = load_checkpoint(last)
            cfg.model.init_from = None
            model = build_model(cfg.model, from_config(cfg.model.refine))
            load_model_weights(model, ck["model"], str(last))
            cfg.data.val_shards = val_shards
            loader = build_loader(cfg, "val", DistInfo())
            if gt is None:
                gt = read_shard_ground_truth(val_shards, split=cfg.data.val_split)
            torch.manual_seed(seed)  # the evaluation's NOC noise draws
            res = evaluate_refinement(model, loader, torch.device("cpu"), cfg.model.classes, gt,
                                      max_frames=max_val_frames)  # fmt: skip
        except (ConfigError, CheckpointError, ShardError, FileNotFoundError, KeyError, ValueError) as exc:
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
    summary = {"config": str(cfg_path), "init_from": str(init), "iters": iters, "seed": seed,
               "train_shards": str(train_shards), "val_shards": str(val_shards), "dropout": next((p["dropout"] for p in points if p["source"] == "lidar"), 0.0),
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
