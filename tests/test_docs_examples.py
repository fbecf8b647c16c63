"""The shell and Python examples of README.md and docs/*.md run as written.

Every fenced ``bash`` / ``sh`` / ``python`` block is executed, the blocks of one file in order in
one fresh folder (a later block may use what an earlier one wrote), where ``data/kitti`` is the
shipped KITTI samples (``../shared/data/kitti``: 8 frames, split files ``sample_train.txt`` /
``sample_val.txt``) and ``data/waymo`` the Waymo samples. A block that cannot run here says so on
the line above it, with the reason, and the test skips it by name (``../shared`` is the shared
folder beside a checkout, as in the README's sample commands)::

    <!-- docs-test: skip (needs the full KITTI dataset) -->

The ``monojsg`` the blocks call is the installed command with one change, so that the suite stays
fast: ``monojsg train`` gets ``--set`` overrides for a tiny run (:data:`TINY_TRAIN`) after the
example's own, and ``monojsg test`` the same small model (:data:`TINY_MODEL`). Everything else runs exactly as printed in the docs.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LANGS = {"bash": "bash", "sh": "bash", "shell": "bash", "python": "python"}
SKIP = re.compile(r"<!--\s*docs-test:\s*skip\s*\((?P<reason>.+)\)\s*-->")
#: ``--set`` overrides appended to every ``monojsg train`` and ``monojsg test`` of the examples: a small
#: model at a small input (the same for both, so that the test's CONFIG fits the trained checkpoint) ...
TINY_MODEL = ["model.heads.head_conv=32", "data.loader.input_size=[64,192]"]
#: ... trained for two iterations.
TINY_TRAIN = [*TINY_MODEL, "train.max_iters=2", "optim.warmup_iters=1", "data.num_workers=0", "train.val_every=0",
              "train.ckpt_every=1000000", "train.threads=1"]  # fmt: skip

WRAPPER = f"""#!{sys.executable}
import sys

from monojsg.cli import main

if __name__ == "__main__":  # worker processes (--workers N) start by importing this script
    argv = sys.argv[1:]
    if argv[:1] == ["train"]:
        argv += ["--set", *{TINY_TRAIN!r}]
    elif argv[:1] == ["test"]:
        argv += ["--set", *{TINY_MODEL!r}]
    sys.exit(main(argv))
"""


@dataclass
class Example:
    doc: Path
    line: int  # of the opening fence
    lang: str
    code: str
    skip: str | None

    @property
    def name(self) -> str:
        return f"{self.doc.relative_to(ROOT)}:{self.line}"


def examples(doc: Path) -> list[Example]:
    """The fenced shell / Python blocks of ``doc``, each with the skip reason written above it (or None)."""
    lines = doc.read_text(encoding="utf-8").splitlines()
    out, i = [], 0
    while i < len(lines):
        m = re.match(r"^```(\w*)\s*$", lines[i])
        if not m:
            i += 1
            continue
        j = i + 1
        while j < len(lines) and not lines[j].startswith("```"):
            j += 1
        lang = LANGS.get(m.group(1).lower())
        if lang:
            prev = next((ln for ln in reversed(lines[:i]) if ln.strip()), "")
            sk = SKIP.search(prev)
            out.append(Example(doc, i + 1, lang, "\n".join(lines[i + 1 : j]) + "\n", sk.group("reason") if sk else None))
        i = j + 1
    return out


ALL = [ex for doc in DOCS for ex in examples(doc)]


def test_examples_are_found_and_every_skip_names_its_reason():
    assert len(ALL) >= 10
    assert any(ex.doc.name == "README.md" and ex.skip is None for ex in ALL)
    for ex in ALL:
        assert ex.skip is None or len(ex.skip.strip()) >= 8, f"{ex.name}: say why it is skipped"


@pytest.fixture(scope="module")
def sandbox(tmp_path_factory, kitti_sample_root, waymo_sample_root):
    """A folder per document with ``data/kitti`` and ``data/waymo`` (the shipped samples) and a ``bin/``
    whose ``monojsg`` makes trainings tiny."""
    base = tmp_path_factory.mktemp("docs")
    (base / "shared").symlink_to(kitti_sample_root.parents[1])  # ../shared beside each document's folder
    bin_dir = base / "bin"
    bin_dir.mkdir()
    (bin_dir / "monojsg").write_text(WRAPPER)
    (bin_dir / "monojsg").chmod(0o755)
    env = dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
               PYTHONWARNINGS="ignore::DeprecationWarning", MPLBACKEND="Agg")  # fmt: skip
    folders: dict[Path, Path] = {}

    def folder(doc: Path) -> Path:
        if doc not in folders:
            d = base / doc.stem
            (d / "data").mkdir(parents=True)
            (d / "data" / "kitti").symlink_to(kitti_sample_root)
            (d / "data" / "waymo").symlink_to(waymo_sample_root)
            folders[doc] = d
        return folders[doc]

    return folder, env


@pytest.mark.parametrize("ex", ALL, ids=[ex.name for ex in ALL])
def test_docs_example_runs(ex: Example, sandbox):
    if ex.skip:
        pytest.skip(ex.skip)
    folder, env = sandbox
    cwd = folder(ex.doc)
    cmd = ["bash", "-euo", "pipefail", "-c", ex.code] if ex.lang == "bash" else [sys.executable, "-c", ex.code]
    res = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, f"{ex.name} failed (exit {res.returncode}):\n{ex.code}\n--- stderr ---\n{res.stderr[-4000:]}"
