"""The ``monojsg`` command line.

Every leaf command lives in its own module ``monojsg.cli.<name>`` that defines::

    HELP: str                                   # one line for the parent's --help
    DESCRIPTION: str                            # optional, longer text for the command's own --help
    def add_arguments(parser: argparse.ArgumentParser) -> None
    def run(args: argparse.Namespace) -> int    # exit code

The user commands are ``monojsg.cli.<name>``; the benchmark and diagnostic commands are grouped in
``monojsg.cli.bench`` and ``monojsg.cli.diagnose``. Options several commands share (``--set``,
``--threads``, ``--device``, ``--no-progress``, ``--storage-options``, a preprocessing job's options)
are defined once in :mod:`monojsg.cli.args`. Command modules import heavy dependencies (torch,
open3d, ...) inside ``run`` so that ``monojsg --help`` stays fast. Nothing in the package imports
the CLI (``tests/test_house.py``).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from monojsg import __version__
from monojsg.cli.args import add_storage_options

# (group, leaf) -> module; a leaf of None is a command without sub-commands.
COMMANDS: dict[tuple[str, str | None], str] = {
    ("quickstart", None): "monojsg.cli.quickstart",
    ("synth", "kitti"): "monojsg.cli.synth_kitti",
    ("preprocess", "kitti"): "monojsg.cli.preprocess_kitti",
    ("preprocess", "waymo"): "monojsg.cli.preprocess_waymo",
    ("train", None): "monojsg.cli.train",
    ("infer", None): "monojsg.cli.infer",
    ("export", None): "monojsg.cli.export",
    ("eval", "kitti"): "monojsg.cli.eval_kitti",
    ("eval", "waymo"): "monojsg.cli.eval_waymo",
    ("viz", "noc"): "monojsg.cli.viz_noc",
    ("viz", "energy"): "monojsg.cli.viz_energy",
    ("report", None): "monojsg.cli.report",
    ("diagnose", "refine"): "monojsg.cli.diagnose.refine",
    ("diagnose", "refine-curve"): "monojsg.cli.diagnose.refine_curve",
    ("diagnose", "refine-net"): "monojsg.cli.diagnose.refine_net",
    ("bench", "preprocess"): "monojsg.cli.bench.preprocess",
    ("bench", "synth"): "monojsg.cli.bench.synth",
    ("bench", "loader"): "monojsg.cli.bench.loader",
    ("bench", "model"): "monojsg.cli.bench.model",
    ("bench", "train"): "monojsg.cli.bench.train",
    ("bench", "eval-kitti"): "monojsg.cli.bench.eval_kitti",
    ("bench", "eval-waymo"): "monojsg.cli.bench.eval_waymo",
    ("bench", "preprocess-waymo"): "monojsg.cli.bench.preprocess_waymo",
    ("bench", "report"): "monojsg.cli.bench.report",
}

#: Commands that read or write datasets or shards, which may live in object stores: they take
#: ``--storage-options`` (credentials / endpoint for ``s3://``, ``gs://`` URIs; see monojsg.storage).
STORAGE_COMMANDS = frozenset({
    ("preprocess", "kitti"), ("preprocess", "waymo"), ("train", None), ("infer", None), ("eval", "waymo"),
    ("viz", "noc"), ("viz", "energy"), ("diagnose", "refine"), ("diagnose", "refine-curve"), ("report", None),
    ("bench", "preprocess"), ("bench", "loader"), ("bench", "preprocess-waymo"), ("bench", "report"), ("bench", "train"),
})

GROUP_HELP = {
    "synth": "generate the embedded default dataset (synthetic KITTI-format scenes)",
    "preprocess": "one-time jobs: turn a dataset into versioned Parquet shards",
    "eval": "evaluate results with the official protocols",
    "viz": "sanity pictures of targets and predictions",
    "diagnose": "what limits a trained model, measured from its own inputs",
    "bench": "benchmarks of the data path, the model and the evaluators",
}


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Keeps the line breaks of a command's description and shows every flag's default."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="monojsg",
        description="MonoJSG: data preparation, training, refinement, evaluation and visual checks.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"monojsg {__version__}")
    top = parser.add_subparsers(dest="command", metavar="COMMAND")
    top.required = True
    groups: dict[str, argparse._SubParsersAction] = {}
    for (group, leaf), module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        kwargs = dict(
            help=module.HELP,
            description=getattr(module, "DESCRIPTION", module.HELP),
            formatter_class=_HelpFormatter,
        )
        if leaf is None:
            sub = top.add_parser(group, **kwargs)
        else:
            if group not in groups:
                gp = top.add_parser(group, help=GROUP_HELP.get(group, group), description=GROUP_HELP.get(group))
                groups[group] = gp.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
                groups[group].required = True
            sub = groups[group].add_parser(leaf, **kwargs)
        module.add_arguments(sub)
        if (group, leaf) in STORAGE_COMMANDS and not any("--storage-options" in a.option_strings for a in sub._actions):
            add_storage_options(sub)
        sub.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "storage_options", None):
        from monojsg import storage

        try:
            storage.set_default_options(args.storage_options)
        except ValueError as exc:
            parser.error(str(exc))
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
