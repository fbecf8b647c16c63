"""Test helper: run a ``monojsg`` job in its own process group and signal it mid-way."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Sequence

from monojsg import storage


def committed_shards(out_dir: str | os.PathLike[str]) -> int:
    """Shards listed in ``out_dir``'s manifest now (0 while there is none or it is being replaced)."""
    try:
        return len(json.loads(storage.read_text(storage.join(out_dir, "manifest.json")))["shards"])
    except (storage.StorageError, json.JSONDecodeError, KeyError):
        return 0


def signal_when_committed(
    cmd: Sequence[str], out_dir: str | os.PathLike[str], at_least: int, sig: int = signal.SIGKILL, timeout_s: float = 120.0
) -> tuple[int | None, int, str]:
    """Start ``cmd`` in a new session, send ``sig`` to its whole group once ``at_least`` shards are committed.

    Returns ``(shards committed when signalled or None, return code, stderr)``. The group is SIGKILLed
    on the way out whatever happens, so no worker outlives the test.
    """
    proc = subprocess.Popen(list(cmd), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    at = None
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            n = committed_shards(out_dir)
            if n >= at_least:
                at = n
                os.killpg(proc.pid, sig)
                break
            time.sleep(0.01)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return at, proc.returncode, err.decode(errors="replace")
