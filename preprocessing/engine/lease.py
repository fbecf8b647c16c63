"""The lease: one job at a time writes a (dataset, split) of an output folder.

The lease is a small JSON object next to the manifest, ``manifest-<dataset>-<split>.lease``::

    {"job_id": "3f9c0a1b2d4e", "host": "node-7", "pid": 4711, "started": 1766371200.0,
     "heartbeat": 1766371260.0, "expiry_s": 120.0}

- **Taken atomically before any write** with :func:`monojsg.storage.put_if_absent`: ``O_CREAT|O_EXCL``
  locally, a conditional PUT (``If-None-Match: *``) on S3; elsewhere (GCS, fsspec schemes, S3
  without boto3) a best effort — check, write, read back — said in the log.
- **Renewed** by a heartbeat thread every ``expiry_s / 4`` seconds, each renewal conditional on the
  version it wrote last (``If-Match`` on S3): a job whose lease was taken over notices it at its
  next renewal, stops, and commits nothing (:meth:`Lease.check` before the commit).
- **A second job** on the same (dataset, split) exits with :class:`LeaseHeld`, naming the holder.
- **A dead holder** — its heartbeat older than its expiry, or a pid of this host that no longer
  exists — is taken over with a message (conditional on the version read, so two jobs cannot both
  take it over); ``--break-lease`` takes any lease over.
- **Released** (deleted) at the end of the job, whether it committed or failed.

Jobs of other splits or datasets in the same folder hold their own leases and never touch each
other's files.
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from monojsg import storage

from .faults import checkpoint
from .tasks import JobError

#: Seconds without a heartbeat after which a lease counts as abandoned.
LEASE_EXPIRY_S = 120.0


class LeaseHeld(JobError):
    """Another live job holds the lease; the message names it."""


class LeaseLost(JobError):
    """This job's lease was taken over (its heartbeat stalled past the expiry); nothing is committed."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def describe_holder(h: dict[str, Any], now: float | None = None) -> str:
    now = time.time() if now is None else now
    age = now - float(h.get("heartbeat", 0.0))
    started = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(float(h.get("started", 0.0))))
    return (f"job {h.get('job_id')} (pid {h.get('pid')} on {h.get('host')}, started {started} UTC, "
            f"last heartbeat {age:.0f} s ago, expiry {float(h.get('expiry_s', LEASE_EXPIRY_S)):.0f} s)")


def stale_reason(h: dict[str, Any], now: float | None = None) -> str | None:
    """Why the holder ``h`` is dead (None while it is alive)."""
    now = time.time() if now is None else now
    age = now - float(h.get("heartbeat", 0.0))
    if age > float(h.get("expiry_s", LEASE_EXPIRY_S)):
        return f"its heartbeat is {age:.0f} s old"
    if h.get("host") == socket.gethostname() and isinstance(h.get("pid"), int) and not _pid_alive(h["pid"]):
        return f"its process {h['pid']} on this host has ended"
    return None


class Lease:
    """The lease of one job (see the module docstring)."""

    def __init__(self, uri: str, job_id: str, what: str, expiry_s: float = LEASE_EXPIRY_S,
                 log: Callable[[str], None] | None = None) -> None:
        self.uri, self.job_id, self.what = uri, job_id, what
        self.expiry_s = float(expiry_s)
        self.log = log or (lambda m: None)
        self.started = time.time()
        self.version: str | None = None
        self.lost: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def _body(self) -> bytes:
        return json.dumps({"job_id": self.job_id, "host": socket.gethostname(), "pid": os.getpid(),
                           "started": self.started, "heartbeat": time.time(), "expiry_s": self.expiry_s},
                          sort_keys=True).encode()

    def acquire(self, break_lease: bool = False) -> None:
        """Take the lease (or raise :class:`LeaseHeld`); see the module docstring."""
        if storage.conditional_writes(self.uri) != "atomic":
            self.log(f"warning: {self.uri}: this store offers no conditional create to monojsg; the lease is a best "
                     "effort (check, write, read back) — do not start two jobs on one split at once")
        for _ in range(5):
            v = storage.put_if_absent(self.uri, self._body())
            if v is not None:
                self.version = v
                checkpoint("lease_taken")
                return
            got = storage.read_versioned(self.uri)
            if got is None:  # released meanwhile: try again
                continue
            data, version = got
            try:
                holder = json.loads(data)
                if not isinstance(holder, dict):
                    raise ValueError
            except ValueError:
                holder = {"job_id": "?", "heartbeat": 0.0}
            why = "--break-lease" if break_lease else stale_reason(holder)
            if why is None:
                raise LeaseHeld(f"{self.uri}: {self.what} is being written by {describe_holder(holder)}; "
                                "wait for that job to end, or pass --break-lease if it is dead")
            v = storage.put_if_match(self.uri, self._body(), version)
            if v is not None:
                self.version = v
                self.log(f"warning: {self.uri}: took over the lease of {describe_holder(holder)} ({why}); "
                         "what it left behind is checked by this job")
                checkpoint("lease_taken")
                return
        raise LeaseHeld(f"{self.uri}: could not take the lease of {self.what} (it changed hands 5 times meanwhile)")

    def renew(self) -> bool:
        """One heartbeat; False when the lease is no longer ours (then :attr:`lost` says why)."""
        with self._lock:
            if self.lost is not None or self.version is None:
                return False
            try:
                v = storage.put_if_match(self.uri, self._body(), self.version)
            except OSError as exc:  # a transient store error: the next heartbeat tries again
                self.log(f"warning: {self.uri}: heartbeat failed ({exc}); retrying")
                return True
            if v is None:
                got = storage.read_versioned(self.uri)
                holder = json.loads(got[0]) if got is not None else None
                self.lost = ("the lease file vanished" if holder is None
                             else f"it was taken over by {describe_holder(holder)}")
                return False
            self.version = v
            return True

    def _beat(self) -> None:
        while not self._stop.wait(self.expiry_s / 4.0):
            if not self.renew():
                self.log(f"error: {self.uri}: lost the lease: {self.lost}; this job will commit nothing")
                return

    def start_heartbeat(self) -> None:
        self._thread = threading.Thread(target=self._beat, name="monojsg-lease", daemon=True)
        self._thread.start()

    def check(self) -> None:
        """Raise :class:`LeaseLost` unless the lease is still this job's (read back from the store)."""
        if self.lost is None:
            got = storage.read_versioned(self.uri)
            holder = json.loads(got[0]) if got is not None else None
            if holder is None:
                self.lost = "the lease file vanished"
            elif holder.get("job_id") != self.job_id:
                self.lost = f"it was taken over by {describe_holder(holder)}"
        if self.lost is not None:
            raise LeaseLost(f"{self.uri}: this job lost its lease on {self.what} ({self.lost}); nothing was committed "
                            "by it, the committed dataset is the other job's")

    def release(self) -> None:
        """Stop the heartbeat and delete the lease if it is still ours."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        with self._lock:
            if self.lost is not None or self.version is None:
                return
            got = storage.read_versioned(self.uri)
            if got is not None and got[1] == self.version:
                storage.delete(self.uri)
            self.version = None
        checkpoint("lease_released")
