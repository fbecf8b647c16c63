"""Inference over a shard set: a checkpoint's model → one KITTI result file per frame + ``timing.json``.

The one implementation behind ``monojsg infer`` (the step alone) and ``monojsg test`` (inference then
evaluation against the labels the shards store)::

    net = load_inference_model("runs/kitti_cpu/last.pt")            # the checkpoint's own config
    summary = infer_shards(net, "runs/shards/kitti/val", "runs/kitti_cpu/test/val/results")

Result files are ``<out_dir>/<frame id>.txt`` (:func:`monojsg.geometry.result_file_name`), 16 KITTI
fields with the score, in the original image coordinates.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from monojsg.geometry import result_file_name, write_kitti_label

from .checkpoint import CheckpointError, load_model_weights, open_checkpoint
from .config import ExperimentConfig


@dataclass
class InferenceModel:
    """A model ready for :func:`infer_shards`: built from ``cfg``, weights from ``checkpoint``, in eval mode."""

    model: nn.Module
    cfg: ExperimentConfig
    checkpoint: str
    device: torch.device
    checkpoint_has_refinement: bool  # the checkpoint's own config trained the refinement

    @property
    def refine(self) -> bool:
        return bool(self.cfg.model.refine.enabled)


def resolve_device(name: str = "auto") -> torch.device:
    """``auto``: the first CUDA device when there is one, else the CPU; otherwise ``torch.device(name)``."""
    return torch.device(("cuda" if torch.cuda.is_available() else "cpu") if name == "auto" else name)


def load_inference_model(
    checkpoint: str | os.PathLike,
    overrides: Sequence[str] = (),
    *,
    cfg: ExperimentConfig | None = None,
    no_refine: bool = False,
    refine_options: dict[str, Any] | None = None,
    inputs_for: Callable[[Any], tuple] | None = None,
    device: str = "auto",
    log: Callable[[str], None] | None = None,
) -> InferenceModel:
    """Open ``checkpoint`` and build its model for inference.

    Args:
        overrides: ``--set`` values on the checkpoint's config (ignored when ``cfg`` is given).
        cfg: build this config's model instead of the checkpoint's (``monojsg test CONFIG CKPT``); the
            checkpoint must fit it: a detector tensor it lacks or holds in another shape is an error.
        no_refine: the detector alone (the refinement is not even built).
        refine_options: ``model.refine`` fields to set (``infer``'s diagnostic flags).
        inputs_for: ``model.refine`` config → the model's test-time inputs (the hook of
            :func:`monojsg.models.build_model`; the diagnostics' ``from_config``), None for none.
        log: where warnings go (default: stderr).
    Raises:
        CheckpointError naming the file; ValueError for test-time inputs the model cannot take.
    """
    log = log or (lambda m: print(m, file=sys.stderr))
    ckpt, own = open_checkpoint(checkpoint, list(overrides))
    cfg = own if cfg is None else cfg
    for key, value in (refine_options or {}).items():
        setattr(cfg.model.refine, key, value)
    had_refine = bool(own.model.refine.enabled)
    if no_refine:
        cfg.model.refine.enabled = False
    from monojsg.models import build_model

    model = build_model(cfg.model, inputs_for(cfg.model.refine) if inputs_for is not None else ())
    report = load_model_weights(model, ckpt["model"], str(checkpoint))
    bad = [k for k in report["missing"] + report["mismatched"] if not k.startswith("refiner.")]
    if bad:
        raise CheckpointError(f"{checkpoint}: does not fit the config's model ({len(bad)} tensors missing or of another "
                              f"shape, e.g. {bad[0]}); was it trained with another config?")  # fmt: skip
    if cfg.model.refine.enabled and any(k.startswith("refiner.") for k in report["missing"]):
        log(f"warning: {checkpoint} has no trained refinement weights (stage-1 checkpoint?)")
    dev = resolve_device(device)
    model.to(dev).eval()
    return InferenceModel(model, cfg, str(checkpoint), dev, had_refine)


def _peak_rss_mb() -> float:
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024.0 * 1024.0) if sys.platform == "darwin" else rss / 1024.0


def infer_shards(
    net: InferenceModel,
    shards: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    batch_size: int = 1,
    max_frames: int | None = None,
    warmup: int = 1,
    resume: bool = False,
    progress: bool = True,
    on_batch: Callable[[dict, dict], None] | None = None,
    timing_file: str | os.PathLike | None = None,
    split: str | None = None,
) -> dict[str, Any]:
    """Run ``net`` over every frame of ``shards`` (the first ``max_frames``), write one result file per
    frame into ``out_dir`` and ``timing_file`` (default ``out_dir/timing.json``: per-image model time,
    forward + decoding and the refinement when on; frames/s; peak memory); returns that summary.

    ``resume`` skips frames whose result file exists; ``warmup`` batches are left out of the timing;
    ``on_batch(outputs, batch)`` sees every batch's raw outputs (e.g. a depth report); ``split``: the split
    to read when the folder holds several.
    Raises ShardError / ValueError for unreadable shards.
    """
    from monojsg.datasets import ShardFrames, collate
    from monojsg.datasets.config import LoaderConfig
    from tqdm import tqdm

    from .data import move_to

    model, device = net.model, net.device
    loader_cfg = LoaderConfig.from_dict(dict(net.cfg.data.loader))
    with ShardFrames(shards, loader_cfg, augment=False, split=split) as frames:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        ids = frames.frame_ids
        todo = list(range(len(ids) if max_frames is None else min(max_frames, len(ids))))
        if resume:
            todo = [i for i in todo if not (out / result_file_name(ids[i])).is_file()]
        times_ms: list[float] = []
        data_s = 0.0
        n_written = n_objects = 0
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        bar = tqdm(total=len(todo), unit="img", disable=not progress, desc="infer")
        t_start = time.perf_counter()
        for bi, start in enumerate(range(0, len(todo), batch_size)):
            t0 = time.perf_counter()
            batch = move_to(collate([frames[i] for i in todo[start : start + batch_size]]), device)
            data_s += time.perf_counter() - t0
            with torch.no_grad():
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                t1 = time.perf_counter()
                outputs = model(batch)
                dets = model.predict(batch, outputs)
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                dt = time.perf_counter() - t1
            if on_batch is not None:
                on_batch(outputs, batch)
            if bi >= warmup:
                times_ms += [1000.0 * dt / len(dets)] * len(dets)
            for fid, objs in zip(batch["frame_id"], dets):
                write_kitti_label(out / result_file_name(fid), objs, with_score=True)
                n_written += 1
                n_objects += len(objs)
            bar.update(len(dets))
            bar.set_postfix(ms=f"{1000.0 * dt / len(dets):.0f}")
        bar.close()
    wall = time.perf_counter() - t_start
    t = np.asarray(times_ms) if times_ms else np.zeros(0)
    rc = net.cfg.model.refine
    refine = net.refine
    summary = {
        "checkpoint": net.checkpoint,
        "shards": os.fspath(shards),
        "refine": refine,
        "checkpoint_has_refinement": net.checkpoint_has_refinement,
        **{key: (getattr(rc, key) if refine else None)
           for key in ("constraint", "top_k", "noc_source", "noc_noise", "noc_dropout", "box_source")},
        "frames": n_written,
        "objects": n_objects,
        "device": str(device),
        "threads": torch.get_num_threads(),
        "batch_size": batch_size,
        "input_size": list(loader_cfg.input_size),
        "model_ms_mean": float(t.mean()) if t.size else None,
        "model_ms_median": float(np.median(t)) if t.size else None,
        "model_ms_p95": float(np.percentile(t, 95)) if t.size else None,
        "timed_frames": int(t.size),
        "data_s": data_s,
        "wall_s": wall,
        "frames_per_s": n_written / wall if wall > 0 else None,
        "peak_rss_mb": _peak_rss_mb(),
        "peak_cuda_mb": torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None,
    }  # fmt: skip
    path = Path(timing_file) if timing_file is not None else out / "timing.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(summary, indent=2))
    os.replace(tmp, path)
    return summary


def format_summary(summary: dict[str, Any], out_dir: str | os.PathLike) -> str:
    """The one-line summary ``infer`` prints."""
    ms = (f"{summary['model_ms_mean']:.1f} ms/img (median {summary['model_ms_median']:.1f})"
          if summary["timed_frames"] else "n/a")  # fmt: skip
    return (f"infer: {summary['frames']} frames, {summary['objects']} objects → {out_dir}  | "
            f"refine={'on' if summary['refine'] else 'off'}  model {ms} on {summary['device']} "
            f"({summary['threads']} threads)  | peak RSS {summary['peak_rss_mb']:.0f} MB")  # fmt: skip
