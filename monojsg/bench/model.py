"""Benchmark of the stage-1 detector: forward and forward+backward time and peak memory.

``monojsg bench model`` runs, at batch 1 and 1280×384 by default, on the CPU (and on CUDA when
available or asked for):

- **forward** (inference): ``model(batch)`` + decoding (``predict``), ``eval()`` and ``no_grad``;
- **forward+backward** (one training step without the optimizer): ``model(batch)``, ``model.loss``,
  ``backward`` on a geometrically exact batch (:func:`~monojsg.testing.fake_batch.make_fake_batch`);

as medians over ``repeats`` after ``warmup`` runs. Peak memory: on CUDA
``torch.cuda.max_memory_allocated``; on the CPU the peak RSS of a fresh child process that builds
the model and the batch and runs only that configuration (the CPU allocator keeps no peak), next
to the peak RSS of a child that only builds them (the baseline of Python + torch + weights + batch).
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from typing import Any

import torch

from monojsg.models.config import HeadConfig, ModelConfig


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_rss_mb() -> float:
    """Peak RSS of this process (MB): ``VmHWM`` on Linux, which starts afresh at ``exec``.

    ``ru_maxrss`` is not used on Linux: it survives ``fork`` + ``exec``, so a child started by a big
    parent would report the parent's peak.
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 2**20 if sys.platform == "darwin" else rss / 1024.0


def _setup(input_size: tuple[int, int], batch_size: int, head_conv: int, device: torch.device):
    from monojsg.models import build_model
    from monojsg.testing.fake_batch import make_fake_batch

    torch.manual_seed(0)
    cfg = ModelConfig(heads=HeadConfig(head_conv=head_conv))
    model = build_model(cfg).to(device)
    h, w = input_size
    batch = make_fake_batch(batch_size, h, w, max_objects=50, objects_per_image=8, seed=0)
    batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
    return model, batch


def _forward(model, batch) -> None:
    model.eval()
    with torch.no_grad():
        model.predict(batch, model(batch))


def _forward_backward(model, batch) -> None:
    model.train()
    model.zero_grad(set_to_none=True)
    total, _ = model.loss(model(batch), batch)
    total.backward()


def measure(
    input_size: tuple[int, int] = (384, 1280),
    batch_size: int = 1,
    device: str = "cpu",
    repeats: int = 3,
    warmup: int = 1,
    head_conv: int = 256,
) -> dict[str, Any]:
    """Median ms of forward and forward+backward (and the CUDA peak memory)."""
    dev = torch.device(device)
    model, batch = _setup(input_size, batch_size, head_conv, dev)
    out: dict[str, Any] = {"device": str(dev), "input_size": list(input_size), "batch_size": batch_size,
                           "parameters_m": sum(p.numel() for p in model.parameters()) / 1e6,
                           "threads": torch.get_num_threads()}  # fmt: skip
    for name, fn in (("forward", _forward), ("forward_backward", _forward_backward)):
        times = []
        if dev.type == "cuda":
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats(dev)
        for i in range(warmup + repeats):
            _sync(dev)
            t = time.perf_counter()
            fn(model, batch)
            _sync(dev)
            if i >= warmup:
                times.append(1000 * (time.perf_counter() - t))
        out[f"{name}_ms"] = statistics.median(times)
        if dev.type == "cuda":
            out[f"{name}_peak_mb"] = torch.cuda.max_memory_allocated(dev) / 2**20
    return out


def _child_main(mode: str, h: int, w: int, batch_size: int, head_conv: int, threads: int) -> None:
    """Entry point of the peak-RSS child: build, run ``mode`` once, print the peak RSS (MB)."""
    torch.set_num_threads(threads)
    model, batch = _setup((h, w), batch_size, head_conv, torch.device("cpu"))
    if mode == "forward":
        _forward(model, batch)
    elif mode == "forward_backward":
        _forward_backward(model, batch)
    print(json.dumps({"peak_rss_mb": _peak_rss_mb()}))


def cpu_peak_memory(input_size: tuple[int, int] = (384, 1280), batch_size: int = 1, head_conv: int = 256,
                    threads: int = 1) -> dict[str, float]:  # fmt: skip
    """Peak RSS (MB) of fresh processes: ``baseline`` (model and batch built), ``forward``, ``forward_backward``."""
    out = {}
    for mode in ("baseline", "forward", "forward_backward"):
        code = (f"from monojsg.bench.model import _child_main; "
                f"_child_main({mode!r}, {input_size[0]}, {input_size[1]}, {batch_size}, {head_conv}, {threads})")  # fmt: skip
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
        if res.returncode != 0:
            raise RuntimeError(f"peak-memory child ({mode}) failed:\n{res.stderr[-2000:]}")
        out[mode] = json.loads(res.stdout.strip().splitlines()[-1])["peak_rss_mb"]
    return out


def format_report(timing: dict[str, Any], memory: dict[str, float] | None = None) -> str:
    h, w = timing["input_size"]
    lines = [
        f"detector (CenterNet3D, DLA-34, {timing['parameters_m']:.1f} M parameters) on {timing['device']}, "
        f"batch {timing['batch_size']}, {w}×{h}, {timing['threads']} thread(s)",
        f"  forward + decode (inference): {timing['forward_ms']:9.1f} ms",
        f"  forward + loss + backward:    {timing['forward_backward_ms']:9.1f} ms",
    ]
    if "forward_peak_mb" in timing:
        lines.append(f"  peak CUDA memory: forward {timing['forward_peak_mb']:.0f} MB, "
                     f"forward+backward {timing['forward_backward_peak_mb']:.0f} MB")  # fmt: skip
    if memory:
        lines.append(f"  peak RSS (fresh process): model + batch only {memory['baseline']:.0f} MB, forward {memory['forward']:.0f} MB, "
                     f"forward+backward {memory['forward_backward']:.0f} MB")  # fmt: skip
    return "\n".join(lines)
