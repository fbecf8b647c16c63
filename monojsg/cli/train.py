"""``monojsg train CONFIG.yaml [--set key=value ...] [--resume [CKPT]] [--work-dir D]``."""

from __future__ import annotations

import argparse

from monojsg.cli.args import add_overrides, add_threads, apply_threads

HELP = "train the detector (stage 1) or MonoJSG (stage 2, model.refine.enabled) from shards"
DESCRIPTION = """\
Train from a YAML config (a path, or the name of a packaged config: kitti, waymo, synth).
Values are overridden with --set using dotted keys and YAML values, e.g.

  monojsg train synth --set data.train_shards=runs/shards/train data.val_shards=runs/shards/val \\
      train.max_iters=300 optim.lr=2e-3 --work-dir runs/synth

The resolved config is saved as WORK_DIR/config.yaml; logs go to WORK_DIR/log.jsonl and
WORK_DIR/tb (TensorBoard); checkpoints to WORK_DIR/last.pt and WORK_DIR/iter_*.pt. --resume without
a path continues from WORK_DIR/last.pt (model, optimizer, schedule, AMP scaler, epoch and the
loader's position). Multi-GPU: torchrun --nproc-per-node N -m monojsg train CONFIG ...
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", metavar="CONFIG", help="YAML config file, or a packaged config name (kitti, waymo, synth)")
    add_overrides(p)
    p.add_argument("--resume", nargs="?", const="auto", default=None, metavar="CKPT",
                   help="resume from CKPT, or from WORK_DIR/last.pt when no path is given")  # fmt: skip
    p.add_argument("--work-dir", default=None, help="run folder (default: runs/<config name>)")
    add_threads(p)


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from monojsg.diagnostics.test_time import from_config
    from monojsg.schema import ShardError
    from monojsg.train.checkpoint import CheckpointError
    from monojsg.train.config import ConfigError, load_config, resolve_config_path
    from monojsg.train.distributed import cleanup, init_distributed
    from monojsg.train.trainer import Trainer

    apply_threads(args)
    cfg_path = resolve_config_path(args.config)
    try:
        cfg = load_config(cfg_path, args.overrides)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    work_dir = Path(args.work_dir) if args.work_dir else Path("runs") / Path(cfg_path).stem
    resume = None
    if args.resume:
        resume = work_dir / "last.pt" if args.resume == "auto" else Path(args.resume)
        if not resume.is_file():
            print(f"error: --resume: {resume} not found", file=sys.stderr)
            return 2
    try:
        test_time_inputs = from_config(cfg.model.refine)  # the diagnostics' controlled inputs, if asked for
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    info = init_distributed()
    try:
        summary = Trainer(cfg, work_dir, test_time_inputs=test_time_inputs).fit(resume=resume)
    except (ConfigError, CheckpointError, ShardError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        cleanup()
    if info.is_main:
        final = summary.get("final") or {}
        print(f"trained {summary['iterations']} iterations in {summary['seconds']:.0f} s; "
              f"final loss {final.get('loss', float('nan')):.4f}; checkpoint {work_dir / 'last.pt'}")  # fmt: skip
        val = summary.get("val") or {}
        for k in ("frames", "detections", "Car_bev_easy_R40_loose", "Car_bev_moderate_R40_loose",
                  "Car_3d_moderate_R40_loose", "Car_3d_moderate_R40_strict"):  # fmt: skip
            if k in val:
                print(f"  val {k}: {val[k]:.4g}")
    return 0
