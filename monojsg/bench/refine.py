"""Benchmark of the refinement's added inference time and memory next to the detector alone.

``python -m monojsg.bench.refine [--k 20 50] [--threads 1] [--repeats 5]`` (and the
refinement section of ``monojsg bench model``) times, at batch 1 and 1280×384 by default:

- the detector alone: ``CenterNet3D.forward`` + decoding (what ``--no-refine`` runs);
- the refinement on top of it for each K: proposals, ROI align, cost volume, network, soft-argmax;

in one run, on the same random input, medians over ``repeats`` after a warm-up. Peak memory is
the peak RSS of a fresh child process running only that configuration on the CPU (the allocator
does not track CPU peaks), and ``torch.cuda.max_memory_allocated`` on CUDA.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from typing import Any

import torch

#: KITTI P2 (training/calib/000000.txt), the projection of the padded 1280×384 input.
KITTI_P2 = [[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_rss_mb() -> float:
    import resource

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 2**20 if sys.platform == "darwin" else rss / 1024.0


def measure(
    k_values: list[int],
    input_size: tuple[int, int] = (384, 1280),
    repeats: int = 5,
    device: str = "cpu",
    refine_overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Median ms of the detector alone and of the refinement for each K (same model, same input)."""
    from monojsg.models.config import ModelConfig, RefineConfig
    from monojsg.models.monojsg_model import MonoJSG

    dev = torch.device(device)
    cfg = ModelConfig(refine=RefineConfig(enabled=True, **(refine_overrides or {})))
    model = MonoJSG(cfg).to(dev).eval()
    H, W = input_size
    torch.manual_seed(0)
    batch = {"image": torch.randn(1, 3, H, W, device=dev), "P2": torch.tensor([KITTI_P2], device=dev)}
    det_ms: list[float] = []
    ref_ms: dict[int, list[float]] = {k: [] for k in k_values}
    with torch.no_grad():
        for it in range(repeats + 1):
            _sync(dev)
            t0 = time.perf_counter()
            out = super(MonoJSG, model).forward(batch)
            model.decode(out, batch)
            _sync(dev)
            t1 = time.perf_counter()
            if it > 0:
                det_ms.append(1000 * (t1 - t0))
            for k in k_values:
                model.cfg.refine.top_k = k
                _sync(dev)
                t2 = time.perf_counter()
                _, props = model._detections(out, batch)
                model.refiner(out["features"], out["noc"], batch["P2"], props, image=batch["image"])
                _sync(dev)
                if it > 0:
                    ref_ms[k].append(1000 * (time.perf_counter() - t2))
    det = statistics.median(det_ms)
    result: dict[str, Any] = {
        "device": str(dev),
        "threads": torch.get_num_threads(),
        "input_size": [H, W],
        "batch": 1,
        "num_candidates": cfg.refine.num_candidates,
        "roi_size": list(cfg.refine.roi_size),
        "detector_ms": det,
        "refine": {},
    }
    for k in k_values:
        r = statistics.median(ref_ms[k])
        result["refine"][str(k)] = {"added_ms": r, "added_ratio": r / det}
    return result


def _child_peak(k: int, input_size: tuple[int, int], threads: int) -> float:
    """Peak RSS (MB) of a fresh process running the detector (k = 0) or detector + refinement (top-K = k)."""
    code = (
        "import torch, sys, json\n"
        f"torch.set_num_threads({threads})\n"
        "from monojsg.bench.refine import _run_once, _peak_rss_mb\n"
        f"_run_once({k}, {tuple(input_size)!r})\n"
        "print(json.dumps(_peak_rss_mb()))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def _run_once(k: int, input_size: tuple[int, int]) -> None:
    from monojsg.models.config import ModelConfig, RefineConfig
    from monojsg.models.monojsg_model import MonoJSG

    cfg = ModelConfig(refine=RefineConfig(enabled=True, top_k=max(k, 1)))
    model = MonoJSG(cfg).eval()
    H, W = input_size
    batch = {"image": torch.randn(1, 3, H, W), "P2": torch.tensor([KITTI_P2])}
    with torch.no_grad():
        for _ in range(2):
            out = super(MonoJSG, model).forward(batch)
            if k > 0:
                _, props = model._detections(out, batch)
                model.refiner(out["features"], out["noc"], batch["P2"], props, image=batch["image"])


def peak_memory(k_values: list[int], input_size: tuple[int, int] = (384, 1280), threads: int = 1) -> dict[str, float]:
    """Peak RSS (MB) of fresh processes: ``detector`` alone and ``refine_K`` for each K."""
    res = {"detector": _child_peak(0, input_size, threads)}
    for k in k_values:
        res[f"refine_{k}"] = _child_peak(k, input_size, threads)
    return res


def format_report(timing: dict[str, Any], memory: dict[str, float] | None) -> str:
    lines = [
        f"refinement vs detector alone — {timing['device']}, {timing['threads']} thread(s), batch 1, "
        f"{timing['input_size'][1]}×{timing['input_size'][0]}, D = {timing['num_candidates']}, ROI {timing['roi_size']}",
        f"  detector (forward + decode): {timing['detector_ms']:.1f} ms",
    ]
    for k, r in timing["refine"].items():
        mem = ""
        if memory:
            mem = f"   peak RSS {memory[f'refine_{k}']:.0f} MB (detector alone {memory['detector']:.0f} MB)"
        lines.append(f"  + refinement K = {k:>3}: +{r['added_ms']:.1f} ms  (+{100 * r['added_ratio']:.1f} %){mem}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--k", type=int, nargs="+", default=[20, 50], help="proposals per image")
    ap.add_argument("--input-size", type=int, nargs=2, default=[384, 1280], metavar=("H", "W"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--no-memory", action="store_true", help="skip the peak-RSS child processes")
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    timing = measure(args.k, tuple(args.input_size), args.repeats, args.device)
    memory = None if args.no_memory or args.device != "cpu" else peak_memory(args.k, tuple(args.input_size), args.threads)
    print(format_report(timing, memory))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"timing": timing, "peak_rss_mb": memory}, fh, indent=2)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
