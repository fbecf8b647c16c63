"""``monojsg bench train CONFIG``: training throughput (iterations/s, samples/s, data wait, peak memory)."""

from __future__ import annotations

import argparse

from monojsg.cli.args import add_device, add_overrides, add_threads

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
    add_overrides(p)
    p.add_argument("--iters", type=int, default=10, help="timed iterations")
    p.add_argument("--warmup", type=int, default=2, help="iterations before the timed ones")
    p.add_argument("--amp", nargs="+", default=None, metavar="MODE",
                   help="train.amp settings to compare (auto, bf16, fp16, off); default: the config's")
    p.add_argument("--fake", action="store_true", help="replay two synthetic batches instead of reading shards")
    add_device(p)
    add_threads(p)
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")


def run(args: argparse.Namespace) -> int:
    import json
    import subprocess
    import sys
    from pathlib import Path

    from monojsg.bench.train import format_rows, measure
    from monojsg.train.config import ConfigError

    modes = args.amp or [None]
    rows: list[dict] = []
    try:
        if len(modes) == 1:
            rows.append(measure(args.config, args.overrides, args.iters, args.warmup, modes[0], args.fake, args.device,
                                    args.threads))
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
    print(format_rows(rows))
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(rows, indent=2))
    return 0
