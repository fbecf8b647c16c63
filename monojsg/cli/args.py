"""Argument groups the commands share, defined once: ``--set``, ``--threads``, ``--device``,
``--no-progress``, ``--storage-options`` and the options of a preprocessing job (with
:func:`job_kwargs`, what they give ``run_job``, and :data:`INTERRUPTED`, what a job says on Ctrl-C).

Each ``add_*`` adds its flags to a command's parser (the command still chooses its defaults where
they differ, e.g. ``--threads 1`` for a benchmark); :func:`apply_threads` is the one place that
turns ``--threads`` into torch's setting.
"""

from __future__ import annotations

import argparse

STORAGE_OPTIONS_HELP = (
    "options of the object-store file system for s3:// or gs:// paths, as JSON or key=value,key=value "
    "(e.g. endpoint_url=http://127.0.0.1:9000,region=us-east-1); credentials otherwise come from the "
    "standard environment (AWS_ACCESS_KEY_ID, AWS_ENDPOINT_URL, GOOGLE_APPLICATION_CREDENTIALS, ...)"
)


def add_overrides(p: argparse.ArgumentParser, help: str = "override config values (dotted keys, YAML values)") -> None:
    """``--set KEY=VALUE [KEY=VALUE ...]`` (repeatable) into ``args.overrides``."""
    p.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                   help=f"{help}; repeatable, several per --set")  # fmt: skip


def add_threads(p: argparse.ArgumentParser, default: int = 0) -> None:
    """``--threads N``: torch CPU threads (0: torch's default)."""
    p.add_argument("--threads", type=int, default=default, help="torch CPU threads (0: torch's default)")


def apply_threads(args: argparse.Namespace) -> None:
    """``torch.set_num_threads(args.threads)`` when it is > 0."""
    if getattr(args, "threads", 0) > 0:
        import torch

        torch.set_num_threads(args.threads)


def add_device(p: argparse.ArgumentParser, default: str = "auto") -> None:
    """``--device``: cpu, cuda, cuda:1 … or auto (cuda when available)."""
    p.add_argument("--device", default=default, help="cpu, cuda, cuda:1 … or auto (cuda when available)")


def add_progress(p: argparse.ArgumentParser) -> None:
    """``--no-progress``: no tqdm progress bar."""
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")


def add_storage_options(p: argparse.ArgumentParser) -> None:
    """``--storage-options``: credentials / endpoint for ``s3://`` and ``gs://`` paths (monojsg.storage)."""
    p.add_argument("--storage-options", default=None, metavar="OPTS", help=STORAGE_OPTIONS_HELP)


def add_job_arguments(p: argparse.ArgumentParser, unit: str, inputs: str) -> None:
    """The options of a resumable preprocessing job (``preprocess kitti``, ``preprocess waymo``).

    Args:
        unit: what one task converts ("shard", "segment"). inputs: what the fingerprint reads of the
            input ("input files'", "the segment's files'").
    """
    p.add_argument("--out-dir", required=True,
                   help="output folder (or URI) for the shards and the split's manifest; any number of splits and "
                        "datasets may share one (docs/engine.md)")
    p.add_argument("--workers", type=int, default=1,
                   help=f"1: convert in this process; N: N worker processes (or N CPUs of a local Ray instance), each "
                        f"converting whole {unit}s (output does not depend on it)")  # fmt: skip
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help=f"local processes, or one Ray task per {unit} (needs 'pip install monojsg[ray]')")
    p.add_argument("--ray-address", default=None,
                   help="address of a running Ray cluster for --backend ray (default: start a local Ray instance)")
    p.add_argument("--max-retries", type=int, default=1,
                   help=f"retries of a {unit} whose worker died (OOM kill, crash) before the job fails naming it")
    p.add_argument("--resume", action="store_true",
                   help=f"reuse shards whose fingerprint matches (config, code, library versions, schema version, "
                        f"{inputs} paths relative to --root-path, sizes and mtimes) and the shards a failed or killed "
                        "run finished (its journal); prints what is reused and why the rest is redone")  # fmt: skip
    p.add_argument("--on-error", choices=("fail", "skip"), default="fail",
                   help=f"bad input: stop with a non-zero exit code naming the file ({unit}), or record it as "
                        "skipped in the manifest with its cause (data, io; a task that kills its worker on every "
                        "attempt: worker) and go on")  # fmt: skip
    p.add_argument("--fingerprint", choices=("stat", "content"), default="stat",
                   help="how --resume recognises unchanged input files: stat = path relative to --root-path, size and "
                        "mtime (keeps working after cp -a / rsync -a to another place); content = also the sha256 of "
                        "their bytes (for copies that do not keep mtimes; reads every input once more)")
    p.add_argument("--break-lease", action="store_true",
                   help="take this split's lease even if another job seems to hold it (use only when that job is dead: "
                        "a dead holder's lease is taken over by itself once its heartbeat is older than its expiry, "
                        "or at once on the same host)")
    p.add_argument("--rebuild-manifest", action="store_true",
                   help="if the split's manifest is corrupt (not JSON), rebuild it from the shards' own footers (each "
                        "records its key, fingerprint and data checksum) instead of refusing")
    add_progress(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


#: What a preprocessing job prints when interrupted (``{out}``: its output folder).
INTERRUPTED = ("interrupted: the committed dataset in {out} is unchanged; the shards finished so far are in this "
               "split's journal — rerun with --resume to go on")


def job_kwargs(args: argparse.Namespace) -> dict:
    """The keyword arguments of ``monojsg.preprocessing.engine.run_job`` the job options give."""
    return {"fingerprint_mode": args.fingerprint, "break_lease": args.break_lease,
            "rebuild_manifest": args.rebuild_manifest}
