"""``monojsg bench train CONFIG``: training throughput (iterations/s, samples/s, data wait, peak memory)."""

from __future__ import annotations

import argparse

HELP = "time training steps of a config: iterations/s, samples/s, data-wait share, peak memory"
DESCRIPTION = """\
Runs the real trainer (monojsg.train.Trainer: the same forward, loss, backward, clipping and AdamW
step as `monojsg train`) for --warmup + --iters iterations of CONFIG and reports, over the last
--iters: iterations/s, samples/s, the share of the wall time spent waiting for the next batch
(data wait), and peak memory (torch.cuda.max_memory_allocated on CUDA, peak RSS of the process on
the CPU). No checkpoint is kept, no validation runs, and the weights are random (model.init_from
and backbone.pretrained are cleared: throughput does not depend on them).

--amp off bf16 compares mixed-precision settings (train.amp), each in a fresh process (clean peak
memory). Data: the config's train shards (data.train_shards, the real loader with its workers),
or --fake: two synthetic batches of the configured size built once and replayed (the model alone,
data wait ~0). Shrink a config for a CPU with --set, e.g.
  monojsg bench train synth --fake --amp off bf16 --set data.batch_size=2
Timings on a machine shared with other jobs are pessimistic; compare figures of one run.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", metavar="CONFIG", help="YAML config or packaged config name (kitti_monojsg, synth, ...)")
    p.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                   help="override config values (dotted keys, YAML values)")
    p.add_argument("--iters", type=int, default=10, help="timed iterations")
    p.add_argument("--warmup", type=int, default=2, help="iterations before the timed ones")
    p.add_argument("--amp", nargs="+", default=None, metavar="MODE",
                   help="train.amp settings to compare (auto, bf16, fp16, off); default: the config's")
    p.add_argument("--fake", action="store_true", help="replay two synthetic batches instead of reading shards")
    p.add_argument("--device", default="auto", help="cpu, cuda, cuda:1 … or auto")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch default)")
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")


class _Replay:
    """Two prebuilt batches, replayed ``n`` times per epoch (the loader's protocol, no resume)."""

    def __init__(self, batches: list[dict], n: int) -> None:
        self.batches, self.n = batches, n

    def __iter__(self):
        for i in range(self.n):
            yield self.batches[i % len(self.batches)]


def measure(args: argparse.Namespace, amp: str | None) -> dict:
    """One setting in this process: the trainer's per-iteration timings → the summary figures."""
    import resource
    import tempfile

    import torch

    from monojsg.cli.train import resolve_config_path
    from monojsg.train.config import load_config
    from monojsg.train.trainer import Trainer, resolve_amp, resolve_channels_last

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    n_total = args.warmup + args.iters
    sets = [*args.overrides, f"train.max_iters={n_total}", "train.ckpt_every=0", "train.log_every=1000000000",
            "train.val_every=0", "train.progress=false", "train.tensorboard=false", "data.val_shards=null",
            "model.init_from=null", "model.backbone.pretrained=null"]  # fmt: skip
    if amp is not None:
        sets.append(f"train.amp={amp}")
    cfg = load_config(resolve_config_path(args.config), sets)
    device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device)
    loader = None
    h, w = (int(v) for v in cfg.data.loader.get("input_size", (384, 1280)))
    if args.fake:
        from monojsg.testing.fake_batch import make_fake_batch

        k = int(cfg.data.loader.get("max_objects", 50))
        batches = [make_fake_batch(cfg.data.batch_size, h, w, max_objects=k, objects_per_image=min(k, 6), seed=s)
                   for s in range(2)]  # fmt: skip
        if device.type == "cuda":
            batches = [{key: v.pin_memory() if torch.is_tensor(v) else v for key, v in b.items()} for b in batches]
        loader = _Replay(batches, n_total)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    with tempfile.TemporaryDirectory(prefix="monojsg-bench-train-") as tmp:
        trainer = Trainer(cfg, tmp, train_loader=loader, device=device)
        trainer.fit()
    times = trainer.step_times[args.warmup:]
    wait = sum(t[0] for t in times)
    step = sum(t[1] for t in times)
    wall = wait + step
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {
        "config": str(args.config), "overrides": list(args.overrides), "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "threads": torch.get_num_threads(),
        "amp": {True: "auto", False: "off"}.get(cfg.train.amp, str(cfg.train.amp)) if isinstance(cfg.train.amp, bool) else str(cfg.train.amp),
        "amp_dtype": str(resolve_amp(cfg.train.amp, device) or torch.float32).replace("torch.", ""),
        "channels_last": resolve_channels_last(cfg.train.channels_last, device), "compile": cfg.train.compile,
        "refine": cfg.model.refine.enabled, "batch_size": cfg.data.batch_size, "input_size": [h, w],
        "data": "fake (replayed)" if args.fake else str(cfg.data.train_shards), "iters": len(times),
        "iterations_per_s": len(times) / wall if wall > 0 else None,
        "samples_per_s": sum(t[2] for t in times) / wall if wall > 0 else None,
        "step_s_mean": step / max(1, len(times)), "data_wait_share": wait / wall if wall > 0 else None,
        "peak_cuda_mb": torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None,
        "peak_rss_mb": rss, "skipped_steps": trainer.skipped_steps,
    }  # fmt: skip


def _format(rows: list[dict]) -> str:
    head = f"{'amp':>6} {'dtype':>9} {'it/s':>8} {'samples/s':>10} {'step s':>8} {'data wait':>10} {'peak MB':>9}"
    lines = [f"bench train {rows[0]['config']} on {rows[0]['device_name']} ({rows[0]['threads']} threads), batch "
             f"{rows[0]['batch_size']} at {rows[0]['input_size'][0]}x{rows[0]['input_size'][1]}, refine="
             f"{'on' if rows[0]['refine'] else 'off'}, data: {rows[0]['data']}, {rows[0]['iters']} timed iterations", head]  # fmt: skip
    for r in rows:
        mem = r["peak_cuda_mb"] if r["peak_cuda_mb"] is not None else r["peak_rss_mb"]
        lines.append(f"{r['amp']:>6} {r['amp_dtype']:>9} {r['iterations_per_s']:8.3f} {r['samples_per_s']:10.2f} "
                     f"{r['step_s_mean']:8.3f} {100 * r['data_wait_share']:9.1f}% {mem:9.0f}")  # fmt: skip
    lines.append("peak MB: CUDA max allocated on a GPU, else the process's peak RSS")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import json
    import subprocess
    import sys
    from pathlib import Path

    from monojsg.train.config import ConfigError

    modes = args.amp or [None]
    rows: list[dict] = []
    try:
        if len(modes) == 1:
            rows.append(measure(args, modes[0]))
        else:  # each setting in a fresh process: clean peak memory, no warm caches from the other
            for mode in modes:
                cmd = [sys.executable, "-m", "monojsg", "bench", "train", args.config, "--iters", str(args.iters),
                       "--warmup", str(args.warmup), "--amp", mode, "--device", args.device, "--threads",
                       str(args.threads), "--json", "-"] + (["--fake"] if args.fake else []) + \
                      (["--set", *args.overrides] if args.overrides else [])  # fmt: skip
                proc = subprocess.run(cmd, capture_output=True, text=True)
                if proc.returncode != 0:
                    print(f"error: bench train --amp {mode} failed:\n{proc.stderr[-2000:]}", file=sys.stderr)
                    return 2
                rows.append(json.loads(proc.stdout.strip().splitlines()[-1])[0])
    except (ConfigError, ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json == "-":
        print(json.dumps(rows))
        return 0
    print(_format(rows))
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(rows, indent=2))
    return 0
