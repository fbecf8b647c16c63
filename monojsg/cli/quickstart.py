"""``monojsg quickstart``: the main job on the embedded default, end to end, in minutes on a CPU.

Generates a small synthetic KITTI-format dataset, preprocesses it into shards, writes sanity
pictures and a report of the supervision, trains the detector briefly, trains the refinement
briefly, writes refined and unrefined KITTI results and evaluates them, together with the ground
truth fed back as predictions on the same frames (the sanity reference). Every stage is an ordinary
``monojsg`` command, printed before it runs, so a user can re-run or change any of them; a stage
whose command is not part of this installation is skipped with a note. It ends with a verdict:
each stage's status, where the pictures and the report are, and what the AP means.
"""

from __future__ import annotations

import argparse

HELP = "run the whole pipeline on a small synthetic dataset (the embedded default)"
DESCRIPTION = __doc__


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out-dir", default="runs/quickstart", help="folder for everything the quick start writes")
    p.add_argument("--frames", type=int, default=48, help="synthetic frames to generate")
    p.add_argument("--val-fraction", type=float, default=0.25, help="fraction of frames in the val split")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic scenes and of training")
    p.add_argument("--workers", type=int, default=2, help="worker processes for generation and preprocessing")
    p.add_argument(
        "--train-iters", type=int, default=60, help="stage-1 iterations (a demonstration, not a trained model)"
    )
    p.add_argument("--refine-iters", type=int, default=20, help="stage-2 iterations (detector frozen)")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads for training and inference (1 is fastest on a busy machine)",
    )
    p.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                   help="config overrides for both trainings, after the quick start's own (dotted keys, YAML values; "
                        "e.g. data.loader.input_size=[64,192] for a faster run)")  # fmt: skip
    p.add_argument("--skip-training", action="store_true", help="stop after the data path (synth, preprocess, viz)")


def run(args: argparse.Namespace) -> int:
    import shlex
    import time
    from pathlib import Path

    from monojsg.cli import COMMANDS, main

    available = {(g, leaf) for (g, leaf), mod in COMMANDS.items() if _importable(mod)}
    out = Path(args.out_dir)
    kitti = out / "kitti"
    shards = out / "shards"
    t0 = time.perf_counter()
    log: list[tuple[str, str, float]] = []

    def stage(name: str, key: tuple[str, str | None], argv: list[str], output: Path | None = None) -> bool:
        """Run one command as the next numbered stage; with ``output`` its printed output goes to that
        file instead of the terminal."""
        import contextlib

        name = f"{len(log) + 1}. {name}"
        if key not in available:
            print(f"\n== {name}: skipped ('monojsg {' '.join(k for k in key if k)}' is not available)")
            log.append((name, "skipped", 0.0))
            return False
        print(f"\n== {name}\n$ monojsg {shlex.join(argv)}" + (f" > {output}" if output else ""), flush=True)
        t = time.perf_counter()
        if output is None:
            rc = main(argv)
        else:
            output.parent.mkdir(parents=True, exist_ok=True)
            with open(output, "w") as f, contextlib.redirect_stdout(f):
                rc = main(argv)
        dt = time.perf_counter() - t
        log.append((name, "ok" if rc == 0 else f"failed (exit {rc})", dt))
        if rc != 0:
            raise SystemExit(rc)
        return True

    w = str(args.workers)
    stage(
        "synthetic KITTI-format scenes",
        ("synth", "kitti"),
        ["synth", "kitti", "--out-dir", str(kitti), "--frames", str(args.frames), "--seed", str(args.seed),
         "--val-fraction", str(args.val_fraction), "--workers", w, "--resume"],
    )  # fmt: skip
    for split in ("train", "val"):
        stage(
            f"preprocess ({split}) → Parquet shards",
            ("preprocess", "kitti"),
            ["preprocess", "kitti", "--root-path", str(kitti), "--out-dir", str(shards / split), "--split", split,
             "--workers", w, "--resume"],
        )  # fmt: skip
    stage(
        "sanity pictures of the supervision",
        ("viz", "noc"),
        ["viz", "noc", str(shards / "val"), "--sample", "4", "--grid", "2x2", "--out-dir", str(out / "viz")],
    )
    stage(
        "depth-energy curves (paper Fig. 4)",
        ("viz", "energy"),
        ["viz", "energy", str(shards / "val"), "--sample", "2", "--class", "Car", "--out-dir", str(out / "viz")],
    )
    stage(
        "report of the supervision (tables, coverage, galleries)",
        ("report", None),
        ["report", str(shards / "train"), "--compare", str(shards / "val"), "--names", "train", "val",
         "--out-dir", str(out / "report"), "--no-progress"],
    )  # fmt: skip
    if not args.skip_training:
        _training_stages(args, out, shards, kitti, stage)

    print(verdict(log, out, time.perf_counter() - t0, args.train_iters, args.frames))
    return 0


#: The AP the verdict quotes: KITTI's leaderboard setting.
VERDICT_KEY = ("Car", "3d", "moderate", "R40", "strict")


def _ap(path, key=VERDICT_KEY) -> tuple[float | None, int | None]:
    """``(AP, number of GT at that difficulty)`` from an ``eval kitti --json`` file (None where absent)."""
    import json
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        return None, None
    cls, metric, diff, mode, overlap = key
    try:
        data = json.loads(p.read_text())
        return data["flat"][f"{cls}_{metric}_{diff}_{mode}_{overlap}"], int(data["results"][cls]["num_gt"][diff])
    except (KeyError, ValueError, TypeError):
        return None, None


def r40_ceiling(num_gt: int) -> float:
    """The largest AP|R40 the devkit can give with ``num_gt`` ground truths: it stores one precision per
    recall threshold it reaches, at most one per true positive, and averages positions 1…40, so a
    perfect detector scores ``100 · (min(num_gt, 41) − 1) / 40`` (100 from 41 GT on)."""
    return 100.0 * (min(max(num_gt, 1), 41) - 1) / 40.0


def verdict(log: list[tuple[str, str, float]], out, elapsed_s: float, train_iters: int, frames: int) -> str:
    """The quick start's closing summary: every stage's status and time, where the pictures and the report
    are, and the AP of the refined / unrefined results beside the ground truth fed back as predictions."""
    from pathlib import Path

    out = Path(out)
    failed = [n for n, st, _ in log if st not in ("ok", "skipped")]
    lines = [f"\n== quick start {'FAILED' if failed else 'finished'} in {elapsed_s:.0f} s; outputs under {out}/"]
    for name, status, dt in log:
        lines.append(f"  {name:<60} {status:<18} {dt:7.1f} s")
    if (out / "viz").is_dir():
        lines.append(f"pictures: {out / 'viz'}/ (noc_grid.png: NOC, masks and boxes of 4 val frames; energy_*.png)")
    if (out / "report" / "index.html").is_file():
        lines.append(f"report:   {out / 'report' / 'index.html'} (open in a browser; tables: objects.parquet, "
                     "frames.parquet)")  # fmt: skip
    results = out / "results"
    evals = {tag: _ap(results / f"eval_{tag}.json") for tag in ("refined", "proposals", "gt")}
    aps = {tag: v for tag, (v, _) in evals.items()}
    if any(v is not None for v in aps.values()):
        cls, metric, diff, mode, overlap = VERDICT_KEY
        lines.append(f"{cls} {metric.upper()} AP|{mode} ({diff}, {overlap} IoU 0.7) on the val frames:")
        names = {"refined": "refined (stage 2)", "proposals": "proposals (stage 1, --no-refine)",
                 "gt": "ground truth fed back as predictions (sanity reference)"}  # fmt: skip
        for tag, v in aps.items():
            if v is not None:
                lines.append(f"  {names[tag]:<58} {v:6.2f}")
        lines.append(
            f"  AP near 0 is expected here: {train_iters} stage-1 iterations on {frames} synthetic scenes "
            "demonstrate the pipeline, they do not train a detector (configs of real runs: docs/training.md)."
        )
        gt, n_gt = evals["gt"]
        if gt is not None:
            ceiling = r40_ceiling(n_gt or 0)
            cap = "" if ceiling == 100.0 else f" (the devkit's ceiling with {n_gt} {diff} GT)"
            if gt < ceiling - 0.5:
                lines.append(f"  WARNING: the ground truth scores {gt:.2f}, not {ceiling:.2f}{cap}: "
                             "the evaluation or the labels are off.")  # fmt: skip
            else:
                lines.append(f"  The ground truth scores {ceiling:.2f}{cap}, so the evaluation path is sound; "
                             f"full tables: {results}/eval_*.txt")  # fmt: skip
    lines.append("verdict: " + ("FAILED at " + failed[0] if failed else "every stage ran"))
    return "\n".join(lines)


def _training_stages(args, out, shards, kitti, stage) -> None:
    from importlib.resources import files

    cfg1 = str(files("monojsg") / "configs" / "synth.yaml")
    cfg2 = str(files("monojsg") / "configs" / "synth_refine.yaml")
    common = [
        f"data.train_shards={shards / 'train'}",
        f"data.val_shards={shards / 'val'}",
        f"seed={args.seed}",
        "train.ckpt_every=1000000",  # only last.pt
    ]
    extra = list(args.overrides)
    threads = ["--threads", str(args.threads)]
    stage1 = out / "work" / "stage1"
    stage2 = out / "work" / "stage2"
    if stage("train the proposal detector (stage 1)", ("train", None),
             ["train", cfg1, "--work-dir", str(stage1), *threads, *_resume(stage1), "--set", *common,
              f"train.max_iters={args.train_iters}", "optim.warmup_iters=10", *extra]):  # fmt: skip
        stage(
            "train the cost-volume refinement (stage 2)",
            ("train", None),
            ["train", cfg2, "--work-dir", str(stage2), *threads, *_resume(stage2), "--set", *common,
             f"train.max_iters={args.refine_iters}", "optim.warmup_iters=5", "model.freeze_detector=true",
             f"model.init_from={stage1 / 'last.pt'}", *extra],
        )  # fmt: skip
    ckpt = stage2 / "last.pt" if (stage2 / "last.pt").exists() else stage1 / "last.pt"
    val_ids = kitti / "ImageSets" / "val.txt"
    for tag, extra in (("refined", []), ("proposals", ["--no-refine"])):
        res = out / "results" / tag
        if stage(f"inference on val ({tag})", ("infer", None),
                 ["infer", str(ckpt), "--shards", str(shards / "val"), "--out-dir", str(res), *threads,
                  "--no-progress", *extra]):  # fmt: skip
            stage(
                f"KITTI evaluation ({tag})",
                ("eval", "kitti"),
                ["eval", "kitti", "--gt-dir", str(kitti / "training" / "label_2"), "--pred-dir", str(res),
                 "--ids", str(val_ids), "--quiet", "--json", str(out / "results" / f"eval_{tag}.json")],
                output=out / "results" / f"eval_{tag}.txt",
            )  # fmt: skip
    gt_pred = out / "results" / "gt_as_predictions"
    _write_gt_as_predictions(kitti / "training" / "label_2", val_ids, gt_pred)
    stage(
        "KITTI evaluation of the GT as predictions (reference)",
        ("eval", "kitti"),
        ["eval", "kitti", "--gt-dir", str(kitti / "training" / "label_2"), "--pred-dir", str(gt_pred), "--ids",
         str(val_ids), "--quiet", "--json", str(out / "results" / "eval_gt.json")],
        output=out / "results" / "eval_gt.txt",
    )  # fmt: skip


def _write_gt_as_predictions(label_dir, ids_file, out_dir) -> None:
    """The val labels as KITTI result files (DontCare dropped): the evaluation's sanity reference.

    Scores are distinct (1, 0.9999, 0.9998, … in file order) so that no two detections tie at a
    recall threshold of the devkit."""
    import numpy as np

    from monojsg.geometry import read_kitti_label, read_split_file, write_kitti_label

    out_dir.mkdir(parents=True, exist_ok=True)
    k = 0
    for fid in read_split_file(ids_file):
        objs = read_kitti_label(label_dir / f"{fid}.txt")
        objs = objs[np.asarray([c != "DontCare" for c in objs.cls], bool)]
        objs.score = np.maximum(1.0 - 1e-4 * (k + np.arange(len(objs))), 0.01)
        k += len(objs)
        write_kitti_label(out_dir / f"{fid}.txt", objs, with_score=True)


def _resume(work_dir) -> list[str]:
    """Continue an earlier quick start's training instead of starting it again."""
    return ["--resume"] if (work_dir / "last.pt").exists() else []


def _importable(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None
