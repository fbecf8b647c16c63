"""monojsg models: the CenterNet/DLA-34 proposal detector (stage 1) and, via ``refine.enabled``, MonoJSG.

Interface used by the trainer, inference and the refinement::

    model = build_model(cfg)                 # cfg: ModelConfig; test_time_inputs=[...] (diagnostics only)
    outputs = model(batch)                   # dict of tensors (features, heatmap, depth, log_sigma_z, noc, ...)
    total, terms = model.loss(outputs, batch)
    dets = model.predict(batch, outputs)     # list[KittiObjects], original image coordinates

Models never read files: ``monojsg.train`` loads ``backbone.pretrained`` and ``init_from`` and
hands the state dicts over.
"""

from __future__ import annotations

from collections.abc import Iterable

from torch import nn

from .config import (
    DEFAULT_CLASS_MEAN_DIMS,
    DEFAULT_CLASSES,
    BackboneConfig,
    DecodeConfig,
    HeadConfig,
    LossConfig,
    ModelConfig,
    RefineConfig,
)
from .detector import DETECTOR_PREFIXES, CenterNet3D


def build_model(cfg: ModelConfig, test_time_inputs: Iterable = ()) -> nn.Module:
    """The stage-1 :class:`CenterNet3D`, or ``monojsg.models.monojsg_model.MonoJSG`` when ``cfg.refine.enabled``.

    ``test_time_inputs`` are the refinement's controlled inputs (:mod:`monojsg.models.refine_inputs`;
    ``monojsg.diagnostics.test_time.from_config(cfg.refine)``); the stage-1 detector takes none.

    Parameters matching ``cfg.freeze_prefixes`` (and the detector's prefixes with
    ``cfg.freeze_detector``) get ``requires_grad = False``; see :func:`frozen_prefixes`.
    """
    if cfg.refine.enabled:
        from .monojsg_model import MonoJSG

        model: nn.Module = MonoJSG(cfg, test_time_inputs)
    else:
        if tuple(test_time_inputs):
            raise ValueError("test-time inputs act on the refinement; model.refine.enabled is false")
        model = CenterNet3D(cfg)
    prefixes = frozen_prefixes(model, cfg)
    for name, p in model.named_parameters():
        if name.startswith(prefixes):
            p.requires_grad_(False)
    return model


def frozen_prefixes(model: nn.Module, cfg: ModelConfig) -> tuple[str, ...]:
    """Parameter-name prefixes frozen by ``cfg``: ``freeze_prefixes`` plus, with ``freeze_detector``,
    the model's ``detector_prefixes`` attribute (default :data:`DETECTOR_PREFIXES`)."""
    prefixes = tuple(cfg.freeze_prefixes)
    if cfg.freeze_detector:
        prefixes += tuple(getattr(model, "detector_prefixes", DETECTOR_PREFIXES))
    return prefixes


def set_train_mode(model: nn.Module, cfg: ModelConfig) -> nn.Module:
    """``model.train()``, but batch-norm layers inside frozen prefixes stay in eval mode (frozen statistics)."""
    model.train()
    prefixes = frozen_prefixes(model, cfg)
    if prefixes:
        for name, module in model.named_modules():
            if isinstance(module, nn.modules.batchnorm._BatchNorm) and (name + ".").startswith(prefixes):
                module.eval()
    return model


__all__ = [
    "DEFAULT_CLASSES",
    "DEFAULT_CLASS_MEAN_DIMS",
    "DETECTOR_PREFIXES",
    "BackboneConfig",
    "CenterNet3D",
    "DecodeConfig",
    "HeadConfig",
    "LossConfig",
    "ModelConfig",
    "RefineConfig",
    "build_model",
    "frozen_prefixes",
    "set_train_mode",
]
