"""The house: which room may import which, read from the table in ``docs/architecture.md``.

Every module of the installed tree (``monojsg/``, ``preprocessing/``, ``datasets/``, ``train/``) is
parsed with :mod:`ast` (nothing is executed). Every import counts, at module level or inside a
function (a lazy import is an arrow all the same). A module's *room* is the first name under
``monojsg`` (``monojsg.models.refine`` → ``models``, ``monojsg.storage`` → ``storage``,
``monojsg.__main__`` → ``cli``; the root ``monojsg/__init__.py`` is the room ``monojsg``).

The test fails when
- a module's room is not in the table, or a room imports a room the table does not allow;
- the table itself lets a product room import a bench, diagnostic, fixture or CLI room;
- a project module imports anything under ``tests/``;
- the room graph or the module graph has a cycle (the room graph is what the table governs; the
  module graph catches a circle inside one room, e.g. two modules of ``train`` importing each other).
"""

from __future__ import annotations

import ast
import re
from collections import defaultdict
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ARCHITECTURE = REPO / "docs" / "architecture.md"
#: Source folder → import name (setup.py's PACKAGE_DIR).
FOLDERS = {"monojsg": "monojsg", "preprocessing": "monojsg.preprocessing", "datasets": "monojsg.datasets",
           "train": "monojsg.train"}  # fmt: skip
#: Kinds of room the table names; only ``product`` rooms are the product.
KINDS = ("product", "bench", "diagnostics", "testing", "cli")


def read_table(text: str) -> tuple[dict[str, str], dict[str, set[str]]]:
    """``(kind of each room, rooms each room may import)`` from the table between the house markers."""
    m = re.search(r"<!-- house-table:begin -->(.*?)<!-- house-table:end -->", text, re.S)
    assert m, f"{ARCHITECTURE.relative_to(REPO)}: no <!-- house-table:begin --> … <!-- house-table:end --> block"
    kinds: dict[str, str] = {}
    allowed: dict[str, set[str]] = {}
    for line in m.group(1).splitlines():
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip().strip("|"))]  # "\|" is a pipe inside a cell
        if len(cells) < 4 or not cells[0].startswith("`"):
            continue  # header, separator
        room, kind, may = cells[0].strip("`"), cells[1], cells[3]
        assert kind in KINDS, f"room {room!r}: kind {kind!r} is not one of {KINDS}"
        kinds[room] = kind
        allowed[room] = set(re.findall(r"`([\w.]+)`", may))
    for room, targets in allowed.items():
        unknown = targets - set(kinds)
        assert not unknown, f"room {room!r} may import {sorted(unknown)}, which are not rooms of the table"
    return kinds, allowed


def module_name(path: Path) -> tuple[str, bool]:
    """``(import name, is a package __init__)`` of a source file."""
    rel = path.relative_to(REPO).with_suffix("")
    parts = list(rel.parts)
    is_pkg = parts[-1] == "__init__"
    if is_pkg:
        parts = parts[:-1]
    return ".".join(FOLDERS[parts[0]].split(".") + parts[1:]), is_pkg


def source_files() -> list[Path]:
    files = []
    for folder in FOLDERS:
        files += [p for p in (REPO / folder).rglob("*.py") if "__pycache__" not in p.parts]
    return sorted(files)


def all_modules() -> set[str]:
    return {module_name(p)[0] for p in source_files()}


def imports_of(path: Path, modules: set[str]) -> list[tuple[str, int]]:
    """``(imported name, line)`` of every import statement of a file (relative imports resolved).

    ``from pkg import name`` names ``pkg.name`` when that is a module of the tree, else ``pkg``.
    """
    name, is_pkg = module_name(path)
    package = name if is_pkg else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            subs = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in modules]
            out += [(s, node.lineno) for s in subs] or [(target, node.lineno)]
    return out


def room_of(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1:
        return "monojsg"
    return "cli" if parts[1] == "__main__" else parts[1]


def resolve(name: str, modules: set[str]) -> str | None:
    """The tree module an imported name refers to (its longest prefix that is a module), or None."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        cand = ".".join(parts[:i])
        if cand in modules:
            return cand
    return None


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of a directed graph as a path ``[a, b, …, a]``, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


@pytest.fixture(scope="module")
def table() -> tuple[dict[str, str], dict[str, set[str]]]:
    return read_table(ARCHITECTURE.read_text())


@pytest.fixture(scope="module")
def graph() -> tuple[dict[str, set[str]], list[tuple[str, str, str, int]]]:
    """``(module graph, [(importer room, imported room, file, line)])`` over the whole tree."""
    modules = all_modules()
    mod_graph: dict[str, set[str]] = defaultdict(set)
    arrows = []
    for path in source_files():
        name, _ = module_name(path)
        mod_graph[name]
        for imported, line in imports_of(path, modules):
            target = resolve(imported, modules) if imported.split(".")[0] == "monojsg" else None
            if target is None or target == name:
                continue
            mod_graph[name].add(target)
            arrows.append((room_of(name), room_of(target), str(path.relative_to(REPO)), line))
    return mod_graph, arrows


def test_the_table_keeps_instruments_out_of_the_product(table):
    kinds, allowed = table
    for room, kind in kinds.items():
        if kind == "product":
            bad = {t for t in allowed[room] if kinds[t] != "product"}
            assert not bad, f"docs/architecture.md lets the product room {room!r} import {sorted(bad)}"
    assert find_cycle(allowed) is None, f"the table's arrows run in a circle: {find_cycle(allowed)}"


def test_every_room_is_in_the_table(table):
    kinds, _ = table
    rooms = {room_of(m) for m in all_modules()}
    assert rooms - set(kinds) == set(), f"rooms missing from docs/architecture.md: {sorted(rooms - set(kinds))}"


def test_every_import_is_an_allowed_arrow(table, graph):
    _, allowed = table
    _, arrows = graph
    bad = [f"{f}:{line}: {a} imports {b}" for a, b, f, line in arrows if a != b and b not in allowed.get(a, set())]
    assert not bad, "imports the table in docs/architecture.md does not allow:\n" + "\n".join(bad)


def test_nothing_imports_the_tests():
    test_modules = {p.stem for p in (REPO / "tests").glob("*.py")} | {"tests"}
    bad = []
    for path in source_files():
        for imported, line in imports_of(path, set()):
            if imported.split(".")[0] in test_modules:
                bad.append(f"{path.relative_to(REPO)}:{line}: imports {imported}")
    assert not bad, "project modules import tests/:\n" + "\n".join(bad)


def test_no_cycle_between_rooms(graph):
    _, arrows = graph
    rooms: dict[str, set[str]] = defaultdict(set)
    for a, b, _, _ in arrows:
        if a != b:
            rooms[a].add(b)
    assert find_cycle(rooms) is None, f"rooms import each other in a circle: {' → '.join(find_cycle(rooms))}"


def test_no_cycle_between_modules(graph):
    mod_graph, _ = graph
    cycle = find_cycle(mod_graph)
    assert cycle is None, f"modules import each other in a circle: {' → '.join(cycle)}"


def test_the_checks_catch_a_bad_import(tmp_path):
    """The parser and the cycle finder on a planted case (so that a silent parser cannot pass)."""
    f = REPO / "monojsg" / "models" / "refine.py"
    names = [n for n, _ in imports_of(f, all_modules())]
    assert "monojsg.geometry" in names or any(n.startswith("monojsg.models.") for n in names)
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
    kinds, allowed = read_table(
        "<!-- house-table:begin -->\n| room | kind | holds | may import |\n|---|---|---|---|\n"
        "| `models` | product | x | `geometry` |\n| `geometry` | product | y | — |\n<!-- house-table:end -->"
    )
    assert kinds == {"models": "product", "geometry": "product"} and allowed == {"models": {"geometry"}, "geometry": set()}
