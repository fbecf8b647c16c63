"""Test helper: run a ``monojsg`` job in its own process group and signal it mid-way."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from collections.abc import Sequence

from monojsg import storage


def committed_shards(out_dir: str | os.PathLike[str]) -> int:
    """Shards the job has finished so far in ``out_dir``: listed in the split's journal while the job runs, in
    its manifest after the commit (0 while there is neither, or one is being replaced)."""
    n = 0
    for uri in storage.list_files(out_dir):
        if uri.endswith(".journal") or (uri.rsplit("/", 1)[-1].startswith("manifest-") and uri.endswith(".json")):
            try:
                d = json.loads(storage.read_text(uri))
                n = max(n, len(d.get("entries", d.get("shards", []))))
            except (storage.StorageError, json.JSONDecodeError, AttributeError):
                pass
    return n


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


_JOB_ID = re.compile(r"-[0-9a-f]{12}\.parquet$")


def folder_keys(out_dir: str | os.PathLike[str]) -> list[str]:
    """The folder's file names with each shard's job id removed (``kitti-training-00000-<job>.parquet`` →
    ``kitti-training-00000.parquet``): two runs of the same plan give the same list."""
    return sorted(_JOB_ID.sub(".parquet", u.replace("\\", "/").rsplit("/", 1)[-1]) for u in storage.list_files(out_dir))


def shard_contents(out_dir: str | os.PathLike[str], split: str | None = None) -> list[tuple[str, list[str], str]]:
    """``(task key, frame ids, sha256)`` of the committed shards in order: equal for runs of the same input
    whatever their job ids."""
    from monojsg.schema import Manifest

    return [(s.task_key, s.frame_ids, s.sha256) for s in Manifest.read(out_dir, split=split).shards]


def journal_entries(out_dir: str | os.PathLike[str]) -> list[str]:
    """The files listed in the split journals of ``out_dir`` (the shards a failed or killed job finished)."""
    files = []
    for uri in storage.list_files(out_dir, suffix=".journal"):
        files += [e["file"] for e in json.loads(storage.read_text(uri))["entries"]]
    return sorted(files)


def data_checksums(out_dir: str | os.PathLike[str]) -> list[str]:
    """The committed shards' data checksums (their footers' ``data_sha256``): equal for the same frames even when
    the footers differ (a touched input changes the fingerprint a shard records, not its rows)."""
    import pyarrow.parquet as pq

    from monojsg.schema import Manifest, read_shard_info

    out = []
    for e in Manifest.read(out_dir).shards:
        uri = storage.join(out_dir, e.file)
        with storage.open_input(uri) as f:
            out.append(read_shard_info(pq.ParquetFile(f), e.num_bytes)["data_sha256"])
    return out
