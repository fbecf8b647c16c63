"""Checkpoints: tensors and plain values only, with a format version, written atomically.

A checkpoint is a dict loadable with ``torch.load(path, weights_only=True)``::

    {"format": "monojsg-checkpoint", "format_version": 1,
     "iteration": int, "epoch": int, "model": state_dict, "optimizer": ..., "scheduler": ...,
     "scaler": ..., "loader": loader state (plain), "rng": {...}, "config": resolved config (plain)}

``model`` holds the bare (non-DDP) module's state dict. :func:`read_model_state` also accepts a
bare state dict file (e.g. exported weights).
"""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from monojsg.storage import fsync_dir

CHECKPOINT_FORMAT = "monojsg-checkpoint"
CHECKPOINT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint cannot be used; the message names the file."""


def rng_state() -> dict[str, Any]:
    """Python, numpy and torch RNG states as tensors / plain values."""
    np_state = np.random.get_state()  # noqa: NPY002 - the legacy global RNG is what third-party code draws from
    return {
        "python": _plain(random.getstate()),
        "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_rng_state(state: dict[str, Any]) -> None:
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))  # noqa: NPY002
    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _plain(x: Any) -> Any:
    if isinstance(x, tuple | list):
        return [_plain(v) for v in x]
    return x


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` (plus the format stamp) to ``path`` durably: a temporary file, fsynced, renamed,
    then the directory fsynced — a power cut leaves the old file or the new one, never an empty one."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    data = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, **payload}
    tmp = p.with_name(f".{p.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            torch.save(data, fh)
            fh.flush()
            os.fsync(fh.fileno())  # the bytes are on disk before the name points at them
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(p.parent)  # the rename itself is durable
    return p


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a training checkpoint (``weights_only=True``), checking the format and version."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: checkpoint not found")
    try:
        data = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"{p}: cannot be read as a checkpoint ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{p}: not a monojsg training checkpoint")
    if data.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{p}: checkpoint format version {data.get('format_version')} (expected {CHECKPOINT_VERSION})")
    return data


def read_model_state(path: str | Path) -> dict[str, torch.Tensor]:
    """Model weights from a training checkpoint or a bare state-dict file (``weights_only=True``)."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: weights file not found")
    try:
        data = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"{p}: cannot be read as a state dict ({exc})") from None
    if isinstance(data, dict) and data.get("format") == CHECKPOINT_FORMAT:
        return data["model"]
    if isinstance(data, dict) and isinstance(data.get("state_dict"), dict):
        return data["state_dict"]
    if isinstance(data, dict) and all(torch.is_tensor(v) for v in data.values()):
        return data
    raise CheckpointError(f"{p}: holds no state dict")


def load_model_weights(model: nn.Module, state: dict[str, torch.Tensor], source: str) -> dict[str, list[str]]:
    """Load matching tensors (name and shape) into ``model``; the rest is reported, not an error.

    Raises:
        CheckpointError if nothing matches (a wrong file).
    """
    own = model.state_dict()
    state = {k[len("module."):] if k.startswith("module.") else k: v for k, v in state.items()}
    ok = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    if not ok:
        raise CheckpointError(f"{source}: no tensor matches the model")
    model.load_state_dict(ok, strict=False)
    return {
        "loaded": sorted(ok),
        "missing": sorted(k for k in own if k not in ok),
        "unexpected": sorted(k for k in state if k not in own),
        "mismatched": sorted(k for k in state if k in own and own[k].shape != state[k].shape),
    }


def checkpoint_config(ckpt: dict[str, Any], source: str, overrides: list[str] | None = None):
    """The resolved :class:`~monojsg.train.config.ExperimentConfig` stored in ``ckpt`` plus ``--set`` overrides.

    Validated by the trainer's own loader (the same checks as a YAML file); ``model.init_from`` is
    cleared (the weights come from the checkpoint). Raises :class:`CheckpointError` naming ``source``.
    """
    import tempfile

    import yaml

    from .config import ConfigError, load_config, to_dict

    if "config" not in ckpt:
        raise CheckpointError(f"{source}: checkpoint holds no config")
    with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as fh:
        yaml.safe_dump(to_dict(ckpt["config"]), fh)
        cfg_path = fh.name
    try:
        cfg = load_config(cfg_path, overrides)
    except ConfigError as exc:
        raise CheckpointError(f"{source}: {exc}") from None
    finally:
        os.unlink(cfg_path)
    cfg.model.init_from = None
    return cfg


def prune_checkpoints(work_dir: Path, keep: int) -> None:
    """Keep the ``keep`` newest ``iter_*.pt`` files."""
    files = sorted(work_dir.glob("iter_*.pt"))
    for f in files[: max(0, len(files) - keep)]:
        f.unlink(missing_ok=True)


def open_checkpoint(path: str | Path, overrides: list[str] | None = None) -> tuple[dict[str, Any], Any]:
    """``(checkpoint, config)``: :func:`load_checkpoint` then :func:`checkpoint_config` with ``--set`` overrides.

    What ``infer``, ``export`` and ``diagnose refine`` start from; raises :class:`CheckpointError`.
    """
    ckpt = load_checkpoint(path)
    return ckpt, checkpoint_config(ckpt, str(path), overrides)
