"""The preprocessing engine: one job machinery for every dataset converter.

- :mod:`.tasks`: the unit of work (:class:`ShardTask`: one shard from its frames), the worker-side
  :func:`run_task`, and :func:`plan_frame_shards` for datasets whose frames are ids (KITTI);
- :mod:`.executors`: in-process, local processes with retries of dead workers, Ray;
- :mod:`.commit`: the commit protocol (replace, never delete first; one manifest per (dataset, split));
- :mod:`.lease`: one job at a time per (dataset, split) of an output folder;
- :mod:`.fingerprint`: when a shard of an earlier run may be reused;
- :mod:`.faults`: the fault-injection checkpoints of the protocol's tests;
- :mod:`.job`: :func:`run_job`, which ties them together.

The state machine is written down in ``docs/engine.md``.

``monojsg.preprocessing.kitti`` and ``monojsg.preprocessing.waymo`` plan their tasks and call
:func:`run_job`; see ``docs/preprocessing.md``.
"""

from .commit import PreviousStateError
from .executors import BACKENDS, InProcessExecutor, LocalExecutor, RayExecutor, describe_exit, make_executor
from .fingerprint import FINGERPRINT_MODES
from .job import JobResult, job_summary, percentiles, run_job, summarize_shards
from .lease import LeaseHeld, LeaseLost
from .tasks import (
    ON_ERROR_CHOICES,
    SKIP_CAUSES,
    FrameFailure,
    FrameFunctionSource,
    JobError,
    ShardTask,
    TaskOutcome,
    TaskRunner,
    failure_from,
    plan_frame_shards,
    run_task,
)

__all__ = [
    "BACKENDS",
    "FINGERPRINT_MODES",
    "ON_ERROR_CHOICES",
    "SKIP_CAUSES",
    "LeaseHeld",
    "LeaseLost",
    "PreviousStateError",
    "FrameFailure",
    "FrameFunctionSource",
    "InProcessExecutor",
    "JobError",
    "JobResult",
    "LocalExecutor",
    "RayExecutor",
    "ShardTask",
    "TaskOutcome",
    "TaskRunner",
    "describe_exit",
    "failure_from",
    "job_summary",
    "make_executor",
    "percentiles",
    "plan_frame_shards",
    "run_job",
    "run_task",
    "summarize_shards",
]
