"""Fault injection for the commit protocol's tests: a hard kill of the job at a named step.

Every transition of the state machine in ``docs/engine.md`` calls :func:`checkpoint` with its
name. When the environment variable :data:`FAULT_ENV` names that step (``STEP`` or ``STEP:N`` for
its N-th occurrence in the process), the process ends at once with :data:`FAULT_EXIT_CODE`
through ``os._exit`` — no ``finally`` block, no clean-up, as a SIGKILL or a power cut would leave
it. Unset (always, outside the tests) a checkpoint costs one dictionary lookup.
"""

from __future__ import annotations

import os
from collections import Counter

FAULT_ENV = "MONOJSG_ENGINE_FAULT"
FAULT_EXIT_CODE = 86

#: The steps, in the order a job passes them (``shard_written`` runs in the process that converts).
STEPS = ("lease_taken", "previous_read", "temporaries_removed", "journal_started", "shard_written",
         "shard_journaled", "lease_checked", "manifest_committed", "journal_removed", "superseded_removed",
         "lease_released")

_seen: Counter[str] = Counter()


def checkpoint(step: str) -> None:
    """End the process here if :data:`FAULT_ENV` asks for ``step`` (see the module docstring)."""
    want = os.environ.get(FAULT_ENV)
    if not want:
        return
    name, _, nth = want.partition(":")
    if name != step:
        return
    _seen[step] += 1
    if _seen[step] >= int(nth or 1):
        os._exit(FAULT_EXIT_CODE)
