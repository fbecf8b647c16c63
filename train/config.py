"""Typed experiment configuration: dataclasses, YAML files and ``--set key=value`` overrides.

A config file is a YAML mapping whose keys are the fields of :class:`ExperimentConfig` (nested
mappings for nested dataclasses); anything not given keeps its default. Overrides use dotted paths
and YAML values: ``--set optim.lr=1e-3 data.loader.input_size=[96,320] model.init_from=runs/a/last.pt``.
Unknown keys and values of the wrong type are errors that name the file (or ``--set``) and key.
The resolved config is written to the work directory as ``config.yaml``; loading it gives the same
config back.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import yaml

from monojsg.models.config import ModelConfig


class ConfigError(ValueError):
    """A config file or override is invalid; the message names the source and the key."""


@dataclass
class DataConfig:
    """Where the shards are and how batches are made (the loader's own options go in ``loader``).

    ``loader`` holds ``monojsg.datasets`` ``LoaderConfig`` fields (``input_size: [H, W]``,
    ``max_objects``, ``flip_prob``, ``noc_stride``, ...) and the stream's ``StreamConfig`` fields
    (``shuffle_row_groups``, ``canonical_partitions``, ``shuffle_buffer``, ``read_ahead``, ``download_ahead``,
    ``cache_dir``, ``cache_bytes``, ``storage_options``, ``persistent_workers``, ``normalize_on_device``;
    docs/loader.md); they
    are validated by the loader itself. ``train_shards`` / ``val_shards`` may be object-store URIs;
    ``train_split`` / ``val_split`` name the split in a folder that holds several (train and val
    written into one output folder); with one split in the folder they may stay unset.
    """

    train_shards: str | None = None
    val_shards: str | None = None
    train_split: str | None = None
    val_split: str | None = None
    batch_size: int = 8  # per process (the official code: 8 per GPU)
    num_workers: int = 2
    loader: dict[str, Any] = field(default_factory=dict)
    val_batch_size: int = 4
    #: validate on at most this many val frames (None: all).
    val_max_frames: int | None = None


@dataclass
class OptimConfig:
    """AdamW with linear warm-up and a decay schedule."""

    lr: float = 4e-3  # the paper's learning rate (the official config uses 3e-4)
    weight_decay: float = 1e-5  # official config
    betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float | None = 35.0  # max grad norm (official config)
    warmup_iters: int = 500
    warmup_ratio: float = 0.001  # lr at iteration 0 = lr · warmup_ratio
    schedule: str = "cosine"  # cosine | step | constant
    #: step schedule: decay points as fractions of the total iterations (official: epochs 16 and 18 of 20).
    milestones: tuple[float, ...] = (0.8, 0.9)
    gamma: float = 0.1
    min_lr_ratio: float = 0.01  # cosine floor as a fraction of lr


@dataclass
class TrainLoopConfig:
    """Length, logging, checkpoints and validation of a run (iterations count optimizer steps)."""

    max_iters: int = 1000
    #: stop after this many seconds of training even before ``max_iters`` (a fixed-time budget, e.g.
    #: ``scripts/device_run.sh``); the run then checkpoints and validates as at the end. None: no limit.
    time_budget_s: float | None = None
    log_every: int = 20
    ckpt_every: int = 500
    keep_checkpoints: int = 3  # periodic checkpoints kept besides last.pt
    val_every: int = 0  # 0: validate only at the end (when val_shards are set)
    #: mixed precision of the forward pass: ``auto`` (bf16 on CUDA, off on CPU), ``bf16``, ``fp16``
    #: (with a gradient scaler) or ``off``; ``true`` / ``false`` (older configs) mean ``auto`` / ``off``.
    #: bf16 autocast works on CPU too when asked for explicitly.
    amp: bool | str = "auto"
    #: channels-last (NHWC) model and images: ``auto`` (on CUDA only), ``on``, ``off``.
    channels_last: bool | str = "auto"
    #: ``torch.backends.cudnn.benchmark`` on CUDA (ignored with ``deterministic``, which needs it off).
    cudnn_benchmark: bool = True
    #: ``torch.compile`` the backbone and the heads in place (parameter names unchanged).
    compile: bool = False
    compile_mode: str = "default"  # torch.compile mode: default | reduce-overhead | max-autotune
    deterministic: bool = True
    tensorboard: bool = True
    progress: bool = True
    find_unused_parameters: bool = False  # DDP
    #: torch CPU threads (``torch.set_num_threads``) for the run; 0 keeps torch's default (one per core).
    #: ``monojsg train --threads N`` overrides it. The CPU presets (kitti_cpu.yaml, waymo_cpu.yaml) set it.
    threads: int = 0


@dataclass
class ExperimentConfig:
    """Everything ``monojsg train`` needs."""

    seed: int = 0
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainLoopConfig = field(default_factory=TrainLoopConfig)


# ----------------------------------------------------------------------------- dict <-> dataclass
def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check / convert a YAML value to the annotated type ``tp``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: invalid value {value!r}")
    if is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping for {_type_name(tp)}, got {value!r}")
        return from_dict(tp, value, where)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin is list:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return [_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value)] if args else list(value)
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        if not args:
            return dict(value)
        return {_coerce(k, args[0], where): _coerce(v, args[1], f"{where}.{k}") for k, v in value.items()}
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads "4e-3" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            if isinstance(value, int | float):
                return str(value)
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type, data: dict[str, Any], where: str = "config") -> Any:
    """Build dataclass ``cls`` from a (partial) mapping, checking keys and types."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(names)}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in data.items()}
    return cls(**kwargs)


def to_dict(obj: Any) -> Any:
    """Dataclass → plain dict / list / scalars (tuples become lists), for YAML and checkpoints."""
    if is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_dict(v) for v in obj]
    return obj


def _set_path(d: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = d
    for k in keys[:-1]:
        if not isinstance(node.get(k, {}), dict):
            raise ConfigError(f"--set {dotted}: {k!r} is not a section")
        node = node.setdefault(k, {})
    node[keys[-1]] = value


def parse_overrides(items: list[str] | None) -> list[tuple[str, Any]]:
    """``["a.b=1", "c=[1,2]"]`` → ``[("a.b", 1), ("c", [1, 2])]`` (values parsed as YAML)."""
    out = []
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value")
        key, raw = item.split("=", 1)
        key = key.strip()
        if not key:
            raise ConfigError(f"--set {item!r}: empty key")
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {item!r}: value is not valid YAML ({exc})") from None
        out.append((key, value))
    return out


def _deep_merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and k != "class_mean_dims":
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> ExperimentConfig:
    """Read a YAML config (optional ``_base_: other.yaml`` relative to it), apply ``--set`` overrides.

    Raises:
        ConfigError naming the file / override and the offending key.
    """
    data: dict[str, Any] = {}
    source = "config"
    if path is not None:
        data = _read_yaml(Path(path))
        source = str(path)
    for key, value in parse_overrides(overrides):
        _set_path(data, key, value)
    try:
        return from_dict(ExperimentConfig, data, where=source)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{source}: {exc}") from None


def _read_yaml(p: Path, depth: int = 0) -> dict[str, Any]:
    if not p.is_file():
        raise ConfigError(f"{p}: config file not found")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" (line {mark.line + 1})" if mark is not None else ""
        raise ConfigError(f"{p}{line}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: the top level must be a mapping")
    base = data.pop("_base_", None)
    if base is not None:
        if depth > 8:
            raise ConfigError(f"{p}: _base_ chain too deep")
        data = _deep_merge(_read_yaml((p.parent / base).resolve(), depth + 1), data)
    return data


def save_config(cfg: ExperimentConfig, path: str | Path) -> Path:
    """Write the resolved config as YAML (atomically)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    tmp.replace(p)
    return p


def replace(cfg: Any, **changes: Any) -> Any:
    """``dataclasses.replace`` re-exported for callers building configs in code."""
    return dataclasses.replace(cfg, **changes)


def resolve_config_path(name: str) -> Path:
    """A file path, or ``monojsg/configs/<name>.yaml`` for a packaged config name."""
    from importlib.resources import files

    p = Path(name)
    if p.is_file():
        return p
    packaged = Path(str(files("monojsg") / "configs" / f"{p.stem if p.suffix else name}.yaml"))
    if not p.suffix and packaged.is_file():
        return packaged
    return p
