"""Test-time inputs: the one hook through which an instrument replaces what the refinement reads.

The cost volume of :class:`~monojsg.models.monojsg_model.MonoJSG` reads, per forward pass, the
proposals' geometry (2D box, projected centre, prior depth ẑ and σ_z, dims, rotation_y), a NOC map
and an optional per-cell NOC confidence. To measure what limits the refinement (how good must the
NOC be? the box?) an instrument swaps one of these for a controlled one — lidar NOC, noisy NOC, the
matched GT's box — without the model knowing any instrument. :class:`RefineInputs` is what the
refinement is about to read; a test-time input (:class:`InputHook`) is a callable ``(inputs, batch) → inputs``.
``MonoJSG(cfg, test_time_inputs=[...])`` (or ``build_model(cfg, test_time_inputs=[...])``) applies
them in order on every forward pass, in training and in inference alike, after the proposals are
matched to the GT and before the cost volume. The method itself has none.

The instruments live in :mod:`monojsg.diagnostics.test_time` (``from_config(cfg.model.refine)``
turns the config keys ``model.refine.noc_source / noc_noise / noc_dropout / box_source`` into them);
the command line plugs them in (``monojsg train``, ``infer``, ``diagnose …``). A config that asks
for one (:meth:`~monojsg.models.config.RefineConfig.test_time_settings`) while none is plugged in
is refused, so a diagnostic setting is never silently ignored. Nothing here reads files; a test-time
input reads only the batch (labels, lidar targets) it is given.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from torch import Tensor

from .cost_volume import Proposals


@dataclass(frozen=True)
class RefineInputs:
    """What the refinement reads on one forward pass (``dataclasses.replace`` to change a field).

    Attributes:
        proposals: the N proposals (:class:`~monojsg.models.cost_volume.Proposals`).
        noc: ``Tensor[B, 3, h, w]`` the NOC map the cost volume samples (the NOC head's by default,
            with its autograd graph; an input that replaces it detaches what it returns).
        noc_weight: ``Tensor[B, 1, h, w]`` per-cell NOC confidence, or None (1 everywhere).
        gt_index: ``Tensor[N]`` each proposal's best-IoU GT slot in its image (−1: the image has
            none), or None when the batch has no labels.
        matched: ``Tensor[N]`` bool, best 2D IoU ≥ ``refine.iou_threshold`` (the positives), or None.
    """

    proposals: Proposals
    noc: Tensor
    noc_weight: Tensor | None = None
    gt_index: Tensor | None = None
    matched: Tensor | None = None


@runtime_checkable
class InputHook(Protocol):
    """A controlled replacement of part of :class:`RefineInputs`.

    ``name`` is a short label for logs (e.g. ``"noc=lidar"``). ``__call__`` returns the inputs with
    its part replaced; it raises ``KeyError`` naming what is missing when the batch lacks what it
    needs (labels, lidar NOC targets).
    """

    name: str

    def __call__(self, inputs: RefineInputs, batch: dict) -> RefineInputs: ...


def check_test_time_inputs(inputs) -> tuple[InputHook, ...]:
    """``inputs`` as a tuple, each checked to be a :class:`InputHook`."""
    out = tuple(inputs)
    for x in out:
        if not isinstance(x, InputHook):
            raise TypeError(f"test-time inputs must be InputHook callables with a name, got {type(x).__name__}")
    return out
