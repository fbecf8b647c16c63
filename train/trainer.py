"""The training program shared by both stages.

The trainer only calls ``model(batch)``, ``model.loss(outputs, batch)`` and
``model.predict(batch, outputs)``, so stage 2 (``model.refine.enabled``) needs no change here.

Per iteration: forward (autocast per ``train.amp``: bf16 on CUDA by default), loss, backward, gradient clipping, AdamW step, LR schedule
step. Every ``log_every`` iterations a JSONL record (``log.jsonl``) and TensorBoard scalars
(``tb/``) with every loss term, the LR and samples/s; a tqdm bar shows the loss. Checkpoints
(``last.pt`` and ``iter_XXXXXXX.pt``) hold model, optimizer, scheduler, scaler, epoch, iteration,
the loader's state and the RNG states, so ``resume`` continues the same run: on CPU with the same
seed the loss curve after a resume equals the uninterrupted one.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from monojsg.models import build_model, set_train_mode

from . import distributed as distr
from .checkpoint import (
    load_checkpoint,
    load_model_weights,
    prune_checkpoints,
    read_model_state,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from .config import ExperimentConfig, OptimConfig, save_config, to_dict
from .data import move_to

#: Validation scalars printed on the console (all of them go to log.jsonl / TensorBoard).
HEADLINE_VAL_KEYS = ("val/frames", "val/detections", "val/Car_bev_moderate_R40_loose", "val/Car_3d_moderate_R40_loose",
                     "val/Car_bev_moderate_R40_strict", "val/Car_3d_moderate_R40_strict")  # fmt: skip

#: Consecutive non-finite losses tolerated (steps skipped) before the run stops with an error.
MAX_NONFINITE_STEPS = 20


class WarmupSchedule:
    """LR factor per iteration: linear warm-up from ``warmup_ratio`` to 1, then cosine / step / constant."""

    def __init__(self, cfg: OptimConfig, total_iters: int) -> None:
        if cfg.schedule not in ("cosine", "step", "constant"):
            raise ValueError(f"optim.schedule must be cosine, step or constant, got {cfg.schedule!r}")
        self.schedule = cfg.schedule
        self.total = max(1, int(total_iters))
        self.warmup = max(0, int(cfg.warmup_iters))
        self.warmup_ratio = float(cfg.warmup_ratio)
        self.milestones = [float(m) for m in cfg.milestones]
        self.gamma = float(cfg.gamma)
        self.min_ratio = float(cfg.min_lr_ratio)

    def __call__(self, it: int) -> float:
        if it < self.warmup:
            return self.warmup_ratio + (1 - self.warmup_ratio) * it / self.warmup
        if self.schedule == "constant":
            return 1.0
        if self.schedule == "step":
            return self.gamma ** sum(it >= m * self.total for m in self.milestones)
        span = max(1, self.total - self.warmup)
        t = min(1.0, (it - self.warmup) / span)
        return self.min_ratio + (1 - self.min_ratio) * 0.5 * (1 + math.cos(math.pi * t))


def seed_everything(seed: int, deterministic: bool = True) -> None:
    """Seed python, numpy and torch; with ``deterministic`` ask torch for deterministic kernels."""
    import random

    random.seed(seed)
    np.random.seed(seed % (2**32))  # noqa: NPY002 - seeds the legacy global RNG used by third-party code
    torch.manual_seed(seed)
    if deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False


#: ``train.amp`` values → autocast dtype (``None``: full precision).
AMP_MODES = ("auto", "bf16", "fp16", "off")


def resolve_amp(mode: bool | str, device: torch.device) -> torch.dtype | None:
    """``train.amp`` → the autocast dtype on ``device``: ``auto`` is bf16 on CUDA (fp16 where the GPU
    has no bf16) and off on CPU; ``bf16`` / ``fp16`` are honoured on CPU too; ``true`` / ``false`` are
    ``auto`` / ``off``.

    Raises:
        ValueError naming ``train.amp`` for anything else.
    """
    if isinstance(mode, bool):
        mode = "auto" if mode else "off"
    mode = str(mode).lower()
    if mode not in AMP_MODES:
        raise ValueError(f"train.amp must be one of {AMP_MODES} (or true/false), got {mode!r}")
    if mode == "off" or (mode == "auto" and device.type != "cuda"):
        return None
    if mode == "auto":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return torch.bfloat16 if mode == "bf16" else torch.float16


def resolve_channels_last(mode: bool | str, device: torch.device) -> bool:
    """``train.channels_last``: ``auto`` (CUDA only), ``on`` / ``true``, ``off`` / ``false``."""
    if isinstance(mode, bool):
        return mode
    mode = str(mode).lower()
    if mode not in ("auto", "on", "off"):
        raise ValueError(f"train.channels_last must be auto, on or off, got {mode!r}")
    return mode == "on" or (mode == "auto" and device.type == "cuda")


def build_initialised_model(cfg: ExperimentConfig, log=print, test_time_inputs: Iterable = ()) -> nn.Module:
    """``build_model`` + the weight files named in the config (``backbone.pretrained``, ``init_from``).

    Models never read files; this is where they are read. ``test_time_inputs``: the refinement's
    controlled inputs (:mod:`monojsg.models.refine_inputs`), handed to ``build_model``.
    """
    mc = cfg.model
    torch.manual_seed(cfg.seed)
    model = build_model(mc, test_time_inputs)
    if mc.backbone.pretrained:
        from .checkpoint import CheckpointError

        path = Path(mc.backbone.pretrained)
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise CheckpointError(f"{path}: model.backbone.pretrained not found (weights are never downloaded)") from None
        except Exception as exc:
            raise CheckpointError(f"{path}: cannot be read as a state dict ({exc})") from None
        loader = getattr(model, "load_backbone_pretrained", None)
        if loader is None:
            raise CheckpointError(f"{type(model).__name__} cannot load backbone weights")
        rep = loader(state, str(path))
        log(f"pretrained backbone {path}: {len(rep['loaded'])} tensors loaded, {len(rep['missing'])} missing, "
            f"{len(rep['unexpected'])} unused, {len(rep['mismatched'])} shape-mismatched")  # fmt: skip
    if mc.init_from:
        rep = load_model_weights(model, read_model_state(mc.init_from), str(mc.init_from))
        log(f"init_from {mc.init_from}: {len(rep['loaded'])} tensors loaded, {len(rep['missing'])} not in the file "
            f"(e.g. {rep['missing'][:3]}), {len(rep['unexpected'])} unused")  # fmt: skip
    return model


class Trainer:
    """One training run in ``work_dir``.

    Args:
        cfg: the experiment config.
        work_dir: run folder (config.yaml, log.jsonl, tb/, last.pt, iter_*.pt, val/).
        train_loader / val_loader: iterables of collated batches (the batch contract). Optional
            methods used when present: ``set_epoch(e)``, ``state_dict()`` / ``load_state_dict(s)``
            (exact mid-epoch resume). Built from ``cfg.data`` when not given.
        val_gt: ``{frame_id: KittiObjects}`` ground truth in original image coordinates for the
            validation hook (built from ``cfg.data.val_shards`` when not given).
        callbacks: ``f(trainer, iteration, record)`` called after every logged iteration (tests).
        test_time_inputs: the refinement's controlled inputs (:mod:`monojsg.models.refine_inputs`;
            the command line builds them from ``model.refine`` with the diagnostics).
    """

    def __init__(
        self,
        cfg: ExperimentConfig,
        work_dir: str | Path,
        *,
        train_loader: Iterable | None = None,
        val_loader: Iterable | None = None,
        val_gt: dict | None = None,
        device: str | torch.device | None = None,
        callbacks: list | None = None,
        test_time_inputs: Iterable = (),
    ) -> None:
        self.cfg = cfg
        self.test_time_inputs = tuple(test_time_inputs)
        self.work_dir = Path(work_dir)
        self.dist = distr.current()
        if device is None:
            device = f"cuda:{self.dist.local_rank}" if torch.cuda.is_available() else "cpu"
        self.device = torch.device(device)
        self.callbacks = list(callbacks or [])
        self.train_loader = train_loader
        self.val_loader = val_loader
        self.val_gt = val_gt
        self.iteration = 0
        self.epoch = 0
        self._tb = None
        self._log_file = None
        self._loader_restored = False
        self._last_val_iter = -1
        self.skipped_steps = 0  # non-finite losses (steps skipped on every rank)
        self.stopped_by_time_budget = False
        #: per iteration: (seconds waiting for the batch, seconds of the step, images over all ranks)
        self.step_times: list[tuple[float, float, int]] = []

    # ------------------------------------------------------------------ setup
    def _print(self, msg: str) -> None:
        if self.dist.is_main:
            print(msg, flush=True)

    def _setup(self) -> None:
        cfg = self.cfg
        seed_everything(cfg.seed, cfg.train.deterministic)
        if self.train_loader is None:
            from .data import build_loader

            self.train_loader = build_loader(cfg, "train", self.dist)
        if self.val_loader is None and cfg.data.val_shards and self.dist.is_main:
            from .data import build_loader

            self.val_loader = build_loader(cfg, "val", self.dist)
        tc = cfg.train
        self.amp_dtype = resolve_amp(tc.amp, self.device)
        self.channels_last = resolve_channels_last(tc.channels_last, self.device)
        if self.device.type == "cuda":
            # cudnn autotuning picks the fastest kernels per input shape; determinism needs it off
            torch.backends.cudnn.benchmark = bool(tc.cudnn_benchmark and not tc.deterministic)
        self.model = build_initialised_model(cfg, self._print, self.test_time_inputs).to(self.device)
        if self.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)  # 4-D weights only
        if tc.compile:
            # in place: the module keeps its parameter names (checkpoints stay loadable without it)
            for part in ("backbone", "heads"):
                getattr(self.model, part).compile(mode=tc.compile_mode)
        self.net: nn.Module = self.model
        if self.dist.enabled:
            self.net = nn.parallel.DistributedDataParallel(
                self.model,
                device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=cfg.train.find_unused_parameters,
            )
        # every rank must agree on whether to validate (barrier inside validate)
        self._has_val = self.val_loader is not None or bool(cfg.data.val_shards)
        params = [p for p in self.model.parameters() if p.requires_grad]
        if not params:
            raise ValueError("no trainable parameters (check model.freeze_prefixes / freeze_detector)")
        oc = cfg.optim
        self.optimizer = torch.optim.AdamW(params, lr=oc.lr, betas=tuple(oc.betas), weight_decay=oc.weight_decay,
                                           fused=True)  # fused kernel: ~2.5× faster than the default on CPU too
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, WarmupSchedule(oc, cfg.train.max_iters))
        self.use_amp = self.amp_dtype is not None
        # a loss scaler only for fp16 (bf16 has float32's exponent range)
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=self.amp_dtype == torch.float16)
        if self.dist.is_main:
            self.work_dir.mkdir(parents=True, exist_ok=True)
            save_config(cfg, self.work_dir / "config.yaml")
        distr.barrier()

    def _open_logs(self) -> None:
        if not self.dist.is_main:
            return
        self._log_file = open(self.work_dir / "log.jsonl", "a")
        if self.cfg.train.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(self.work_dir / "tb"))
            except Exception as exc:  # tensorboard missing or broken: JSONL still works
                warnings.warn(f"TensorBoard logging disabled: {exc}", stacklevel=2)

    def _close_logs(self) -> None:
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    def _write_record(self, record: dict[str, Any]) -> None:
        if self._log_file is not None:
            self._log_file.write(json.dumps(record) + "\n")
            self._log_file.flush()
        if self._tb is not None:
            for k, v in record.items():
                if isinstance(v, int | float) and k not in ("iter", "epoch"):
                    self._tb.add_scalar(k, v, record["iter"])

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict[str, Any]:
        loader_state = self.train_loader.state_dict() if hasattr(self.train_loader, "state_dict") else None
        return {
            "iteration": self.iteration,
            "epoch": self.epoch,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "loader": loader_state,
            "rng": rng_state(),
            "world_size": self.dist.world_size,
            "config": to_dict(self.cfg),
        }

    def save(self, periodic: bool) -> None:
        state = self.state()  # every rank: the loader state may involve collectives
        if not self.dist.is_main:
            return
        save_checkpoint(self.work_dir / "last.pt", state)
        if periodic:
            save_checkpoint(self.work_dir / f"iter_{self.iteration:07d}.pt", state)
            prune_checkpoints(self.work_dir, self.cfg.train.keep_checkpoints)

    def resume(self, path: str | Path) -> None:
        ck = load_checkpoint(path, map_location=self.device)
        self.model.load_state_dict(ck["model"])
        self.optimizer.load_state_dict(ck["optimizer"])
        self.scheduler.load_state_dict(ck["scheduler"])
        # LambdaLR restores the schedule object's fields from the checkpoint; the config wins, so a
        # resume with a larger train.max_iters extends the schedule (identical when nothing changed).
        self.scheduler.lr_lambdas[0] = WarmupSchedule(self.cfg.optim, self.cfg.train.max_iters)
        self.scaler.load_state_dict(ck["scaler"])
        self.iteration = int(ck["iteration"])
        self.epoch = int(ck["epoch"])
        if ck.get("loader") is not None and hasattr(self.train_loader, "load_state_dict"):
            # the shard loader resumes on any world size / workers / batch size whose ranks x workers divides
            # its canonical partition count (per-partition offsets)
            if hasattr(self.train_loader, "set_epoch"):
                self.train_loader.set_epoch(self.epoch)
            self.train_loader.load_state_dict(ck["loader"])
            self._loader_restored = True
        set_rng_state(ck["rng"])
        self._print(f"resumed from {path} at iteration {self.iteration} (epoch {self.epoch})")

    # ------------------------------------------------------------------ loop
    def _out_of_time(self, t_start: float) -> bool:
        """``train.time_budget_s`` spent (on any rank: the ranks stop at the same iteration)."""
        budget = self.cfg.train.time_budget_s
        if not budget:
            return False
        flag = torch.tensor([float(time.perf_counter() - t_start > budget)], device=self.device)
        if self.dist.enabled:
            import torch.distributed as dist

            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item() > 0)

    def _all_finite(self, total: torch.Tensor) -> bool:
        """Whether the loss is finite on **every** rank (one all-reduce under DDP).

        The skip decision must be the same on all ranks: a rank that skips its backward while another
        runs it would leave DDP's gradient all-reduce unmatched (a hang or diverged weights).
        """
        flag = torch.isfinite(total.detach()).float().reshape(1)
        if self.dist.enabled:
            flag = distr.all_reduce_mean(flag)  # 1.0 exactly iff every rank is finite
        return bool(flag.item() == 1.0)

    def fit(self, resume: str | Path | None = None) -> dict[str, Any]:
        """Train to ``train.max_iters``; returns a summary (final losses, validation metrics, time)."""
        self._setup()
        if resume:
            self.resume(resume)
        self._open_logs()
        tc = self.cfg.train
        bar = None
        if self.dist.is_main and tc.progress:
            from tqdm import tqdm

            bar = tqdm(total=tc.max_iters, initial=self.iteration, desc="train", dynamic_ncols=True)
        t_start = time.perf_counter()
        last_record: dict[str, Any] = {}
        val_metrics: dict[str, Any] = {}
        nonfinite = 0
        stalled_epochs = 0
        try:
            while self.iteration < tc.max_iters and not self.stopped_by_time_budget:
                if hasattr(self.train_loader, "set_epoch") and not self._loader_restored:
                    self.train_loader.set_epoch(self.epoch)
                self._loader_restored = False
                got_batch = False
                t_ready = time.perf_counter()
                for batch in self.train_loader:
                    got_batch = True
                    t0 = time.perf_counter()
                    data_wait = t0 - t_ready  # time spent waiting for this batch
                    batch = move_to(batch, self.device, self.channels_last)
                    set_train_mode(self.model, self.cfg.model)
                    with torch.autocast(self.device.type, dtype=self.amp_dtype or torch.float32, enabled=self.use_amp):
                        outputs = self.net(batch)
                    total, terms = self.model.loss(outputs, batch)
                    finite = self._all_finite(total)
                    self.optimizer.zero_grad(set_to_none=True)
                    if finite:
                        nonfinite = 0
                        self.scaler.scale(total).backward()
                        if self.cfg.optim.grad_clip:
                            self.scaler.unscale_(self.optimizer)
                            grad_norm = float(torch.nn.utils.clip_grad_norm_(
                                [p for p in self.model.parameters() if p.requires_grad], self.cfg.optim.grad_clip))  # fmt: skip
                        else:
                            grad_norm = float("nan")
                        self.scaler.step(self.optimizer)
                        self.scaler.update()
                    else:
                        nonfinite += 1
                        self.skipped_steps += 1
                        grad_norm = float("nan")
                        warnings.warn(f"non-finite loss at iteration {self.iteration} (on at least one rank); "
                                      "step skipped on every rank", stacklevel=1)  # fmt: skip
                        if nonfinite > MAX_NONFINITE_STEPS:
                            raise FloatingPointError(f"{nonfinite} consecutive non-finite losses; stopping")
                    lr = self.optimizer.param_groups[0]["lr"]
                    self.scheduler.step()
                    self.iteration += 1
                    dt = time.perf_counter() - t0
                    n_img = int(batch["image"].shape[0]) * self.dist.world_size
                    self.step_times.append((data_wait, dt, n_img))
                    if self.iteration % tc.log_every == 0 or self.iteration == tc.max_iters:
                        names = list(terms)
                        vals = distr.all_reduce_mean(
                            torch.stack([total.detach().float()] + [terms[k].detach().float() for k in names]))  # fmt: skip
                        vals = vals.cpu().tolist()
                        last_record = {"iter": self.iteration, "epoch": self.epoch, "lr": lr, "loss": vals[0],
                                       **{f"loss/{k}": v for k, v in zip(names, vals[1:])},
                                       "grad_norm": grad_norm, "samples_per_s": n_img / max(dt, 1e-9),
                                       "data_wait_s": data_wait,
                                       "time": time.perf_counter() - t_start}  # fmt: skip
                        self._write_record(last_record)
                        for cb in self.callbacks:
                            cb(self, self.iteration, last_record)
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(loss=f"{float(total):.3f}", sps=f"{n_img / max(dt, 1e-9):.1f}")
                    if tc.ckpt_every and self.iteration % tc.ckpt_every == 0:
                        self.save(periodic=True)
                    if tc.val_every and self.iteration % tc.val_every == 0 and self._has_val:
                        val_metrics = self.validate()
                    if self.iteration >= tc.max_iters:
                        break
                    if self._out_of_time(t_start):
                        self.stopped_by_time_budget = True
                        break
                    t_ready = time.perf_counter()
                else:
                    self.epoch += 1
                    stalled_epochs = 0 if got_batch else stalled_epochs + 1
                    if stalled_epochs >= 2:
                        raise RuntimeError("the training loader yields no batches (empty shards or too few frames?)")
            if self.dist.enabled:  # BN statistics are per rank; finish with rank 0's everywhere
                import torch.distributed as dist

                for buf in self.model.buffers():
                    dist.broadcast(buf, 0)
            self.save(periodic=False)
            if self._has_val and self._last_val_iter != self.iteration:
                val_metrics = self.validate()
        finally:
            if bar is not None:
                bar.close()
            self._close_logs()
        summary = {"iterations": self.iteration, "epochs": self.epoch, "final": last_record, "val": val_metrics,
                   "skipped_steps": self.skipped_steps, "stopped_by_time_budget": self.stopped_by_time_budget,
                   "seconds": time.perf_counter() - t_start, "work_dir": str(self.work_dir)}  # fmt: skip
        if self.dist.is_main:
            (self.work_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary

    # ------------------------------------------------------------------ validation
    @torch.no_grad()
    def validate(self) -> dict[str, Any]:
        """Predict on the val loader, write KITTI result files, evaluate (when the evaluator exists)."""
        from .validation import run_validation

        was_training = self.model.training
        self.model.eval()
        metrics: dict[str, Any] = {}
        try:
            if self.dist.is_main and self.val_loader is not None:
                metrics = run_validation(self, self.val_loader)
        finally:
            if was_training:
                set_train_mode(self.model, self.cfg.model)
            distr.barrier()
        self._last_val_iter = self.iteration
        if metrics and self.dist.is_main:
            flat = {f"val/{k}": v for k, v in metrics.items() if isinstance(v, int | float)}
            self._write_record({"iter": self.iteration, "epoch": self.epoch, **flat})
            shown = ", ".join(f"{k}={flat[k]:.2f}" for k in HEADLINE_VAL_KEYS if k in flat)
            self._print(f"validation @ {self.iteration}: {shown} (all metrics: log.jsonl, val/)")
        return metrics
