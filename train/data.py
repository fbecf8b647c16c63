"""Training / validation loaders from the config (``monojsg.datasets`` shard loader) and their batches on the device."""

from __future__ import annotations

import dataclasses
from typing import Any

import torch

from .config import ConfigError, ExperimentConfig
from .distributed import DistInfo


def loader_configs(cfg: ExperimentConfig) -> tuple[Any, Any]:
    """``data.loader`` → ``(LoaderConfig, StreamConfig)`` of ``monojsg.datasets`` (validated there).

    ``data.loader`` holds the fields of both: how a frame becomes a sample (``input_size``,
    ``flip_prob``, …) and how shards are streamed (``shuffle_row_groups``, ``canonical_partitions``,
    ``shuffle_buffer``, ``read_ahead``, ``download_ahead``, ``cache_dir``, ``cache_bytes``,
    ``storage_options``, ``persistent_workers``, ``normalize_on_device``).
    """
    from monojsg.datasets.config import LoaderConfig, StreamConfig

    d = dict(cfg.data.loader)
    stream = {k: d.pop(k) for k in list(d) if k in StreamConfig.keys()}
    try:
        lc = LoaderConfig.from_dict(d)
        sc = StreamConfig.from_dict(stream)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"data.loader: {exc}") from None
    if tuple(lc.classes) != tuple(cfg.model.classes):
        raise ConfigError(f"data.loader.classes {lc.classes} differ from model.classes {cfg.model.classes}")
    return lc, sc


def loader_config(cfg: ExperimentConfig) -> Any:
    """``data.loader`` → ``monojsg.datasets.config.LoaderConfig`` (the sample fields only)."""
    return loader_configs(cfg)[0]


def build_loader(cfg: ExperimentConfig, split: str, dist_info: DistInfo) -> Any:
    """The shard loader of ``split`` (``train``: shuffled, augmented, this rank's share; ``val``:
    every frame in manifest order, not augmented, in one process — the trainer validates on rank 0).

    On CUDA the ``uint8`` image goes to the GPU and is normalised there (``normalize_on_device``).

    Raises:
        ConfigError when the split's shard directory is not configured.
    """
    from monojsg.datasets import build_loader as build_shard_loader

    lc, sc = loader_configs(cfg)
    d = cfg.data
    device = None
    if sc.normalize_on_device and torch.cuda.is_available():
        device = torch.device("cuda", dist_info.local_rank)
    if split == "train":
        if not d.train_shards:
            raise ConfigError("data.train_shards is not set (a shard directory written by `monojsg preprocess`)")
        return build_shard_loader(d.train_shards, lc, batch_size=d.batch_size, num_workers=d.num_workers,
                                  shuffle=True, seed=cfg.seed, rank=dist_info.rank,
                                  world_size=dist_info.world_size, stream=sc, device=device,
                                  split=d.train_split)  # fmt: skip
    if split == "val":
        if not d.val_shards:
            raise ConfigError("data.val_shards is not set")
        # validation runs now and then: its workers do not wait (holding memory) through training
        val_stream = dataclasses.replace(sc, persistent_workers=False)
        return build_shard_loader(d.val_shards, lc, batch_size=d.val_batch_size, num_workers=d.num_workers,
                                  shuffle=False, seed=cfg.seed, rank=0, world_size=1, augment=False,
                                  drop_last=False, stream=val_stream, device=device, split=d.val_split)  # fmt: skip
    raise ValueError(f"unknown split {split!r}")


def move_to(batch: dict, device: torch.device, channels_last: bool = False) -> dict:
    """The batch's tensors on ``device``: non-blocking copies (the shard loader pins its batches on
    CUDA), the image in channels-last layout when asked."""
    if device.type != "cpu":
        batch = {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}
    if channels_last and torch.is_tensor(batch.get("image")) and batch["image"].dim() == 4:
        batch = {**batch, "image": batch["image"].contiguous(memory_format=torch.channels_last)}
    return batch
