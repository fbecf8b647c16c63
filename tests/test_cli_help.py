"""Every command's --help explains every option once: no option without help text, no default
printed twice ("(default: None) (default: None)") and none printed where there is nothing to say."""

from __future__ import annotations

import argparse
import re

from monojsg.cli import build_parser


def _leaves(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield path, parser
    for sub in subs:
        for name, child in sub.choices.items():
            yield from _leaves(child, (*path, name))


def test_every_option_of_every_command_has_help_and_one_default():
    leaves = list(_leaves(build_parser()))
    assert len(leaves) >= 20
    problems = []
    for path, parser in leaves:
        cmd = "monojsg " + " ".join(path)
        text = parser.format_help()
        flat = re.sub(r"\s*\n\s*", " ", text)
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction) or action.help == argparse.SUPPRESS:
                continue
            name = "/".join(action.option_strings) or action.dest
            if not (action.help or "").strip():
                problems.append(f"{cmd} {name}: no help text")
        if re.search(r"\(default: [^()]*\)\s*\(default:", flat):
            problems.append(f"{cmd}: a default printed twice")
        for bad in ("(default: None)", "(default: False)", "(default: [])"):
            if bad in flat:
                problems.append(f"{cmd}: prints {bad}")
        for m in re.finditer(r"default:?[^()]{0,80}\(default: ", flat):
            problems.append(f"{cmd}: a default in the help text and again appended: {m.group(0)!r}")
    assert not problems, "\n".join(problems)
