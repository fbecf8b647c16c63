"""The preprocessing engine: one job machinery for every dataset converter.

- :mod:`.tasks`: the unit of work (:class:`ShardTask`: one shard from its frames), the worker-side
  :func:`run_task`, and :func:`plan_frame_shards` for datasets whose frames are ids (KITTI);
- :mod:`.executors`: in-process, local processes with retries of dead workers, Ray;
- :mod:`.commit`: ``manifest.json`` as the commit point (object stores have no rename);
- :mod:`.fingerprint`: when a shard of an earlier run may be reused;
- :mod:`.job`: :func:`run_job`, which ties them together.

``monojsg.preprocessing.kitti`` and ``monojsg.preprocessing.waymo`` plan their tasks and call
:func:`run_job`; see ``docs/preprocessing.md``.
"""

from .executors import BACKENDS, InProcessExecutor, LocalExecutor, RayExecutor, describe_exit, make_executor
from .job import JobResult, job_summary, percentiles, run_job, summarize_shards
from .tasks import (
    ON_ERROR_CHOICES,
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
    "ON_ERROR_CHOICES",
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
