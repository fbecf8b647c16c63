"""The preprocessing engine's options shared by ``preprocess kitti`` and ``preprocess waymo`` (``docs/engine.md``)."""

from __future__ import annotations

import argparse

INTERRUPTED = ("interrupted: the committed dataset in {out} is unchanged; the shards finished so far are in this "
               "split's journal — rerun with --resume to go on")


def add_engine_arguments(p: argparse.ArgumentParser) -> None:
    """``--fingerprint``, ``--break-lease``, ``--rebuild-manifest``."""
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


def engine_kwargs(args: argparse.Namespace) -> dict:
    """The keyword arguments of :func:`monojsg.preprocessing.engine.run_job` those options give."""
    return {"fingerprint_mode": args.fingerprint, "break_lease": args.break_lease,
            "rebuild_manifest": args.rebuild_manifest}
