"""Training throughput of a config (``monojsg bench train``): iterations/s, samples/s, data wait, peak memory.

Runs the real trainer (:class:`monojsg.train.trainer.Trainer`: the same forward, loss, backward,
clipping and AdamW step as ``monojsg train``) and reports over the timed iterations. No checkpoint
is kept, no validation runs, and the weights are random.
"""

from __future__ import annotations


class _Replay:
    """Two prebuilt batches, replayed ``n`` times per epoch (the loader's protocol, no resume)."""

    def __init__(self, batches: list[dict], n: int) -> None:
        self.batches, self.n = batches, n

    def __iter__(self):
        for i in range(self.n):
            yield self.batches[i % len(self.batches)]


def measure(config: str, overrides: list[str], iters: int = 10, warmup: int = 2, amp: str | None = None,
            fake: bool = False, device: str = "auto", threads: int = 0) -> dict:  # fmt: skip
    """One setting in this process: the trainer's per-iteration timings → the summary figures.

    ``config``: a YAML config or packaged name, with ``overrides`` (``KEY=VALUE``); ``amp``: a
    ``train.amp`` setting (None: the config's); ``fake``: replay two synthetic batches instead of
    reading the config's train shards; ``threads``: torch CPU threads (0: torch default).
    """
    import resource
    import tempfile

    import torch

    from monojsg.train.config import load_config, resolve_config_path
    from monojsg.train.trainer import Trainer, resolve_amp, resolve_channels_last

    if threads > 0:
        torch.set_num_threads(threads)
    n_total = warmup + iters
    sets = [*overrides, f"train.max_iters={n_total}", "train.ckpt_every=0", "train.log_every=1000000000",
            "train.val_every=0", "train.progress=false", "train.tensorboard=false", "data.val_shards=null",
            "model.init_from=null", "model.backbone.pretrained=null"]  # fmt: skip
    if amp is not None:
        sets.append(f"train.amp={amp}")
    cfg = load_config(resolve_config_path(config), sets)
    dev = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device)
    loader = None
    h, w = (int(v) for v in cfg.data.loader.get("input_size", (384, 1280)))
    if fake:
        from monojsg.testing.fake_batch import make_fake_batch

        k = int(cfg.data.loader.get("max_objects", 50))
        batches = [make_fake_batch(cfg.data.batch_size, h, w, max_objects=k, objects_per_image=min(k, 6), seed=s)
                   for s in range(2)]  # fmt: skip
        if dev.type == "cuda":
            batches = [{key: v.pin_memory() if torch.is_tensor(v) else v for key, v in b.items()} for b in batches]
        loader = _Replay(batches, n_total)
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    with tempfile.TemporaryDirectory(prefix="monojsg-bench-train-") as tmp:
        trainer = Trainer(cfg, tmp, train_loader=loader, device=dev)
        trainer.fit()
    times = trainer.step_times[warmup:]
    wait = sum(t[0] for t in times)
    step = sum(t[1] for t in times)
    wall = wait + step
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {
        "config": str(config), "overrides": list(overrides), "device": str(dev),
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
        "threads": torch.get_num_threads(),
        "amp": {True: "auto", False: "off"}.get(cfg.train.amp, str(cfg.train.amp)) if isinstance(cfg.train.amp, bool) else str(cfg.train.amp),
        "amp_dtype": str(resolve_amp(cfg.train.amp, dev) or torch.float32).replace("torch.", ""),
        "channels_last": resolve_channels_last(cfg.train.channels_last, dev), "compile": cfg.train.compile,
        "refine": cfg.model.refine.enabled, "batch_size": cfg.data.batch_size, "input_size": [h, w],
        "data": "fake (replayed)" if fake else str(cfg.data.train_shards), "iters": len(times),
        "iterations_per_s": len(times) / wall if wall > 0 else None,
        "samples_per_s": sum(t[2] for t in times) / wall if wall > 0 else None,
        "step_s_mean": step / max(1, len(times)), "data_wait_share": wait / wall if wall > 0 else None,
        "peak_cuda_mb": torch.cuda.max_memory_allocated(dev) / 2**20 if dev.type == "cuda" else None,
        "peak_rss_mb": rss, "skipped_steps": trainer.skipped_steps,
    }  # fmt: skip


def format_rows(rows: list[dict]) -> str:
    """The table of :func:`measure` rows (one per amp setting)."""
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
