"""The controlled test-time inputs of the refinement, built from the config.

``from_config(cfg.model.refine)`` turns ``model.refine.box_source / noc_source / noc_noise /
noc_dropout`` into the test-time inputs that ``build_model(cfg, test_time_inputs=...)`` plugs into
MonoJSG (:mod:`monojsg.models.refine_inputs`): :class:`~monojsg.diagnostics.box_source.GtBoxInput`
first (the proposals' geometry), then :class:`~monojsg.diagnostics.noc_source.NocInput` (the NOC
map). Each uses labels or lidar at test time: a measuring device, never a result to report. The
method's config gives none. A new controlled input is a class with a ``name`` and
``__call__(inputs, batch) -> inputs``, a config key in ``RefineConfig.TEST_TIME_KEYS`` and a line here.
"""

from __future__ import annotations

from monojsg.models.config import RefineConfig
from monojsg.models.refine_inputs import InputHook

from .box_source import BOX_SOURCES, GtBoxInput
from .noc_source import NocInput


def from_config(rc: RefineConfig) -> tuple[InputHook, ...]:
    """The test-time inputs ``rc`` asks for, in the order they apply (``()`` for the method or ``refine.enabled: false``).

    Raises:
        ValueError naming the key for a value out of range or unknown.
    """
    if rc.box_source not in BOX_SOURCES:
        raise ValueError(f"model.refine.box_source must be one of {BOX_SOURCES}, got {rc.box_source!r}")
    noc = NocInput(rc.noc_source, rc.noc_noise, rc.noc_dropout)  # validates the NOC keys
    if not rc.enabled:
        return ()
    out: list[InputHook] = []
    if rc.box_source == "gt":
        out.append(GtBoxInput())
    if noc != NocInput():
        out.append(noc)
    return tuple(out)
