"""Executors: run :class:`~.tasks.ShardTask` s in this process, on local worker processes, or on Ray.

All three call the same :class:`~.tasks.TaskRunner` on the same tasks, so their shards are
byte-identical; they differ only in where the runner runs:

- :class:`InProcessExecutor` (``workers=1``): in this process, no start-up, no pickling.
- :class:`LocalExecutor` (``workers>1``): one spawned process per worker, each fed one task at a
  time over its own pipe, so the parent always knows which task each worker runs. A worker that
  dies (the OOM killer's SIGKILL, a segfault) is noticed at once through its process sentinel:
  its task is retried on a fresh worker up to ``max_retries`` times, then the job fails with an
  error naming the task and the cause ("worker killed by signal 9 (SIGKILL), possibly out of
  memory"). The other workers go on undisturbed. Workers ignore SIGINT (they are started with it
  blocked, so a Ctrl-C during a start is neither lost by the job nor raised in the worker): on Ctrl-C the parent
  stops them (SIGTERM) and the job keeps only complete shards, without tracebacks from workers.
- :class:`RayExecutor`: one Ray task per shard on ``ray.init(address=...)`` (a running cluster)
  or a local Ray instance, with Ray's own retries of tasks whose worker died
  (``max_retries``); pending and running tasks are cancelled when the job stops (bad input with
  ``on_error="fail"``, a bug, Ctrl-C). The output folder must be reachable from every node: a
  shared file system, or an object-store URI.

``run(tasks, runner, on_outcome, on_tick, poll, on_dead)``: ``on_outcome(task, outcome)`` is called in
this process as each task ends (it may raise :class:`~.tasks.JobError` to stop the job);
``on_tick(n)`` reports converted frames for progress; ``poll()`` is called regularly while waiting.
A task whose worker died ``max_retries`` + 1 times raises :class:`~.tasks.JobError` naming it, or,
when ``on_dead(task, cause, exit_code)`` is given (``--on-error skip``), is handed to it and the job
goes on with the other tasks (the job records the task's frames as skipped, cause ``worker``).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import sys
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from multiprocessing.connection import wait
from typing import Any

from .tasks import JobError, ShardTask, TaskOutcome, TaskRunner

BACKENDS = ("local", "ray")

#: Environment of the worker processes: one BLAS / OpenMP thread each (a multi-threaded BLAS on a
#: loaded machine made the per-frame matrix products 10-30× slower).
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: Seconds between ``poll()`` calls while waiting for workers.
POLL_S = 0.2
#: Seconds a stopping worker gets after SIGTERM before SIGKILL.
STOP_GRACE_S = 3.0

OnOutcome = Callable[[ShardTask, TaskOutcome], None]
#: ``(task, cause, exit code or None)`` of a task that killed its worker on every attempt.
OnDead = Callable[[ShardTask, str, "int | None"], None]


def _noop(*_a: Any) -> None:
    return None


def describe_exit(exitcode: int | None) -> str:
    """Human cause of a worker's end from its exit code (negative: killed by that signal)."""
    if exitcode is None:
        return "worker vanished"
    if exitcode < 0:
        sig = -exitcode
        try:
            name = signal.Signals(sig).name
        except ValueError:
            name = "unknown signal"
        hint = ", possibly out of memory" if sig == signal.SIGKILL else ""
        return f"worker killed by signal {sig} ({name}){hint}"
    return (f"worker exited with code {exitcode} (its error is printed above; a script that starts workers "
            "must guard its top level with `if __name__ == '__main__':`)")


#: OpenBLAS entry points that set / get its thread count (numpy's bundled scipy-openblas, a system OpenBLAS).
_BLAS_SETTERS = (("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
                 ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
                 ("openblas_set_num_threads", "openblas_get_num_threads"))


@contextlib.contextmanager
def blas_threads(n: int = 1) -> Iterator[None]:
    """Run the block with ``n`` OpenBLAS threads (what :data:`WORKER_ENV` gives worker processes).

    For in-process conversion, where numpy was loaded before the job could set the environment:
    the loaded OpenBLAS libraries are found in ``/proc/self/maps`` and set through their C API,
    then restored. A no-op where there is none (or no ``/proc``).
    """
    import ctypes

    restore = []
    try:
        with open("/proc/self/maps") as f:
            libs = sorted({line.split()[-1] for line in f if "openblas" in line.lower() and ".so" in line})
    except OSError:
        libs = []
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for set_name, get_name in _BLAS_SETTERS:
            if hasattr(lib, set_name) and hasattr(lib, get_name):
                setter, getter = getattr(lib, set_name), getattr(lib, get_name)
                setter.argtypes = [ctypes.c_int]
                restore.append((setter, int(getter())))
                setter(n)
                break
    try:
        yield
    finally:
        for setter, old in restore:
            setter(old)


class InProcessExecutor:
    """Runs every task in this process, in plan order (one BLAS thread, as a worker process)."""

    name = "in-process"

    def start(self) -> None:
        return None

    def run(self, tasks: Sequence[ShardTask], runner: TaskRunner, on_outcome: OnOutcome,
            on_tick: Callable[[int], None] = _noop, poll: Callable[[], None] = _noop,
            on_dead: OnDead | None = None) -> None:  # a task that kills this process ends the job
        with blas_threads(1):
            for task in tasks:
                try:
                    outcome = runner(task, on_tick)
                except JobError:
                    raise
                except Exception as exc:
                    raise JobError(f"{task.label}: internal error {type(exc).__name__}: {exc}\n"
                                   f"{traceback.format_exc()}") from None
                on_outcome(task, outcome)
                poll()


# --- local processes ------------------------------------------------------------------------------


def _worker_main(conn) -> None:
    """Body of a local worker: run the tasks it is sent, one at a time, until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    # Born with SIGINT blocked (see LocalExecutor._spawn): a Ctrl-C that arrived while it started is
    # pending here and is discarded now that SIGINT is ignored.
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})

    def tick(n: int) -> None:
        conn.send(("tick", n))

    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        runner, task = msg
        try:
            outcome = runner(task, tick)
        except BaseException as exc:  # a bug in this task: report it, the parent stops the job
            conn.send(("bug", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
            continue
        conn.send(("done", outcome))


@dataclass
class _Worker:
    proc: Any
    conn: Any
    task: int | None = None
    ticks: int = 0


class LocalExecutor:
    """``workers`` spawned processes with per-task retries of dead workers (see the module docstring)."""

    name = "local"

    def __init__(self, workers: int, max_retries: int = 1, log: Callable[[str], None] | None = None) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = int(workers)
        self.max_retries = max(0, int(max_retries))
        self.log = log or (lambda m: print(m, file=sys.stderr))
        self.ctx = mp.get_context("spawn")  # no fork: the parent may hold pyarrow / BLAS threads
        self.retries: list[str] = []
        self.on_dead: OnDead | None = None

    def start(self) -> None:
        return None  # workers start with the first tasks

    def _spawn(self) -> _Worker:
        parent, child = self.ctx.Pipe(duplex=True)
        proc = self.ctx.Process(target=_worker_main, args=(child,), daemon=True, name="monojsg-worker")
        saved = {k: os.environ.get(k) for k in WORKER_ENV}
        os.environ.update({k: os.environ.get(k) or v for k, v in WORKER_ENV.items()})
        # The child is born with SIGINT blocked (the mask survives exec), so a Ctrl-C while it starts
        # up cannot raise in its bootstrap; _worker_main ignores it, then unblocks. Blocking (not
        # ignoring) it here keeps a Ctrl-C that lands during the start pending for this process: it
        # is delivered when the mask is restored.
        old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            proc.start()
        except BaseException:
            signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
            raise
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        child.close()
        worker = _Worker(proc, parent)
        try:
            signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)  # a pending Ctrl-C is raised here
        except BaseException:
            self._stop([worker])  # the caller never sees this worker: stop it before going on
            raise
        return worker

    def run(self, tasks: Sequence[ShardTask], runner: TaskRunner, on_outcome: OnOutcome,
            on_tick: Callable[[int], None] = _noop, poll: Callable[[], None] = _noop,
            on_dead: OnDead | None = None) -> None:
        self.on_dead = on_dead
        queue = deque(range(len(tasks)))
        attempts = [0] * len(tasks)
        pool: list[_Worker] = []
        try:
            while queue or any(w.task is not None for w in pool):
                for w in [w for w in pool if w.task is None and not w.proc.is_alive()]:  # died while idle
                    pool.remove(w)
                    w.conn.close()
                while queue and (len(pool) < self.workers or any(w.task is None for w in pool)):
                    w = next((w for w in pool if w.task is None), None)
                    if w is None:
                        w = self._spawn()
                        pool.append(w)
                    i = queue.popleft()
                    w.task, w.ticks = i, 0
                    attempts[i] += 1
                    try:
                        w.conn.send((runner, tasks[i]))
                    except OSError:  # it died between the check and the send: its sentinel reports it
                        pass
                busy = [w for w in pool if w.task is not None]
                ready = set(wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=POLL_S))
                for w in busy:
                    if w.conn in ready:
                        self._receive(w, tasks, on_outcome, on_tick)
                for w in list(pool):
                    if w.task is not None and w.proc.sentinel in ready and not w.proc.is_alive():
                        while w.task is not None and w.conn.poll():  # a result sent just before the end
                            if not self._receive(w, tasks, on_outcome, on_tick):
                                break
                        if w.task is not None:
                            self._died(w, tasks, attempts, queue, on_tick)
                        pool.remove(w)
                        w.conn.close()
                poll()
        finally:
            self._stop(pool)

    def _receive(self, w: _Worker, tasks, on_outcome, on_tick) -> bool:
        """Handle one message of ``w``; False at the end of its pipe (it died: its sentinel reports it)."""
        try:
            kind, payload = w.conn.recv()
        except (EOFError, OSError):
            return False
        if kind == "tick":
            w.ticks += payload
            on_tick(payload)
        elif kind == "done":
            task = tasks[w.task]
            w.task = None
            on_outcome(task, payload)
        else:
            raise JobError(f"{tasks[w.task].label}: internal error in worker (pid {w.proc.pid}): {payload}")
        return True

    def _died(self, w: _Worker, tasks, attempts, queue, on_tick) -> None:
        i = w.task
        task = tasks[i]
        w.task = None
        cause = describe_exit(w.proc.exitcode)
        if w.ticks:
            on_tick(-w.ticks)  # its frames will be converted again
        if attempts[i] > self.max_retries:
            msg = (f"{task.label}: {cause} (pid {w.proc.pid}); gave up after {attempts[i]} attempt(s) "
                   f"(--max-retries {self.max_retries})")
            if self.on_dead is None:
                raise JobError(msg)
            self.on_dead(task, msg, w.proc.exitcode)
            return
        msg = f"warning: {task.label}: {cause} (pid {w.proc.pid}); retrying ({attempts[i]}/{self.max_retries})"
        self.retries.append(msg)
        self.log(msg)
        queue.appendleft(i)

    def _stop(self, pool: list[_Worker]) -> None:
        for w in pool:
            if w.task is None:
                try:
                    w.conn.send(None)
                except OSError:
                    pass
            elif w.proc.is_alive():
                w.proc.terminate()
        deadline = time.monotonic() + STOP_GRACE_S
        for w in pool:
            w.proc.join(max(0.0, deadline - time.monotonic()))
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join()
            w.conn.close()


# --- Ray ----------------------------------------------------------------------------------------------


def _ray_task(runner: TaskRunner, task: ShardTask) -> TaskOutcome:
    with blas_threads(1):  # a Ray worker has imported numpy already: set the loaded OpenBLAS
        return runner(task, None)


#: The node address of a Ray instance this process starts itself (no ``--ray-address``): loopback only.
LOOPBACK = "127.0.0.1"


class RayExecutor:
    """One Ray task per shard (see the module docstring).

    Args:
        address: a running cluster's address (``ray://…`` or ``host:port``; ``auto``); None starts a
            local Ray instance with ``num_cpus`` CPUs unless Ray is already initialised.
        max_retries: Ray's retries of a task whose worker died.
    """

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, max_retries: int = 1) -> None:
        self.address = address
        self.num_cpus = num_cpus
        self.max_retries = max(0, int(max_retries))
        self._owned = False

    def start(self) -> None:
        try:
            import ray
        except ImportError:
            raise JobError("--backend ray needs Ray: pip install 'monojsg[ray]'") from None
        if not ray.is_initialized():
            from monojsg import storage

            kw: dict[str, Any] = {"log_to_driver": False, "include_dashboard": False}
            if self.address is None:  # a local instance of our own: keep its traffic on the loopback
                kw["_node_ip_address"] = LOOPBACK
                if self.num_cpus:
                    kw["num_cpus"] = self.num_cpus
            if os.environ.get(storage.OPTIONS_ENV):  # --storage-options reach the cluster's workers
                kw["runtime_env"] = {"env_vars": {storage.OPTIONS_ENV: os.environ[storage.OPTIONS_ENV]}}
            try:
                ray.init(address=self.address, **kw)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise JobError(f"cannot connect to the Ray cluster at {self.address!r}: {exc}") from None
            self._owned = True

    def close(self) -> None:
        if self._owned:
            import ray

            ray.shutdown()
            self._owned = False

    def run(self, tasks: Sequence[ShardTask], runner: TaskRunner, on_outcome: OnOutcome,
            on_tick: Callable[[int], None] = _noop, poll: Callable[[], None] = _noop,
            on_dead: OnDead | None = None) -> None:
        import ray
        from ray import exceptions as rex

        self.start()
        remote = ray.remote(num_cpus=1, max_retries=self.max_retries, retry_exceptions=False)(_ray_task)
        runner_ref = ray.put(runner)
        pending = {remote.remote(runner_ref, t): t for t in tasks}
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_S)
                for ref in done:
                    task = pending.pop(ref)
                    try:
                        outcome = ray.get(ref)
                    except rex.RayTaskError as exc:
                        raise JobError(f"{task.label}: internal error in a Ray worker: {exc}") from None
                    except (rex.WorkerCrashedError, rex.OutOfMemoryError, rex.NodeDiedError, rex.ObjectLostError,
                            rex.RayError) as exc:
                        msg = (f"{task.label}: Ray worker died ({type(exc).__name__}: "
                               f"{str(exc).splitlines()[0] if str(exc) else ''}); gave up after "
                               f"{self.max_retries + 1} attempt(s) (--max-retries {self.max_retries})")
                        if on_dead is None:
                            raise JobError(msg) from None
                        on_dead(task, msg, None)
                        continue
                    on_tick(outcome.frames + len(outcome.skipped))
                    on_outcome(task, outcome)
                poll()
        finally:
            for ref in pending:
                try:
                    ray.cancel(ref, force=True)
                except Exception:  # noqa: BLE001 - already finished or gone
                    pass
            if pending:
                ray.wait(list(pending), num_returns=len(pending), timeout=STOP_GRACE_S)


def make_executor(backend: str, workers: int, max_retries: int = 1, ray_address: str | None = None,
                  log: Callable[[str], None] | None = None):
    """The executor of ``backend`` (``local``: in-process for one worker, processes otherwise)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "ray":
        return RayExecutor(ray_address, num_cpus=workers if ray_address is None else None, max_retries=max_retries)
    if workers <= 1:
        return InProcessExecutor()
    return LocalExecutor(workers, max_retries, log)
