"""The code digest covers every module that shapes the shards: the converters' imports, walked with ast."""

from __future__ import annotations

import ast
import importlib.util

import pytest
from monojsg.preprocessing.engine import fingerprint

#: The converters' entry points: what ``preprocess kitti`` / ``preprocess waymo`` run.
CONVERTERS = ("monojsg.preprocessing.kitti.pipeline", "monojsg.preprocessing.waymo.job")


def _source(name: str) -> str | None:
    spec = importlib.util.find_spec(name)
    return spec.origin if spec is not None and spec.origin and spec.origin.endswith(".py") else None


def _is_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def _absolute(module: str, imported: str | None, level: int) -> str:
    if level == 0:
        return imported or ""
    is_pkg = (_source(module) or "").endswith("__init__.py")
    parts = module.split(".") if is_pkg else module.split(".")[:-1]
    parts = parts[: len(parts) - (level - 1)]
    return ".".join(parts + ([imported] if imported else []))


def _defined_in(package: str, attr: str) -> str:
    """The module that defines ``attr`` re-exported by ``package`` (following its ``__init__``'s imports)."""
    tree = ast.parse(open(_source(package)).read())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and any((a.asname or a.name) == attr for a in node.names):
            origin = _absolute(package, node.module, node.level)
            name = next(a.name for a in node.names if (a.asname or a.name) == attr)
            if _is_module(f"{origin}.{name}"):
                return f"{origin}.{name}"
            return _defined_in(origin, name) if (_source(origin) or "").endswith("__init__.py") else origin
    return package


def imported_modules(entries=CONVERTERS) -> set[str]:
    """Every ``monojsg`` module the entry modules import, directly or not; a name re-exported by a package
    counts as the module that defines it (a package's other re-exports are not followed)."""
    seen: set[str] = set()
    todo = list(entries)
    while todo:
        mod = todo.pop()
        if mod in seen or _source(mod) is None:
            continue
        seen.add(mod)
        for node in ast.walk(ast.parse(open(_source(mod)).read())):
            if isinstance(node, ast.Import):
                todo += [a.name for a in node.names if a.name.startswith("monojsg")]
            elif isinstance(node, ast.ImportFrom):
                origin = _absolute(mod, node.module, node.level)
                if not origin.startswith("monojsg"):
                    continue
                for a in node.names:
                    if _is_module(f"{origin}.{a.name}"):
                        todo.append(f"{origin}.{a.name}")
                    elif (_source(origin) or "").endswith("__init__.py"):
                        todo.append(_defined_in(origin, a.name))
                    else:
                        todo.append(origin)
    return seen


def unlisted(code_modules=fingerprint.CODE_MODULES) -> list[str]:
    return sorted(imported_modules() - set(code_modules) - set(fingerprint.MACHINERY_MODULES))


def test_every_module_the_converters_import_is_in_the_code_digest_or_machinery():
    assert unlisted() == []
    # the check catches a module missing from the list
    short = tuple(m for m in fingerprint.CODE_MODULES if m != "monojsg.preprocessing.noc")
    assert unlisted(short) == ["monojsg.preprocessing.noc"]


def test_code_digest_holds_no_bench_synthetic_or_evaluation_module():
    reached = imported_modules()
    for m in fingerprint.CODE_MODULES:
        assert m in reached, f"{m} is listed but no converter imports it"
        assert not any(w in m for w in ("bench", "synth", "testing", "evaluation", "iou")), m
    assert "monojsg.geometry.iou" not in fingerprint.CODE_MODULES


def test_library_versions_and_code_digest():
    v = fingerprint.library_versions()
    assert set(v) == {"numpy", "pyarrow", "opencv-python-headless"} and "absent" not in v.values()
    files = fingerprint.module_files()
    assert len(files) == len(fingerprint.CODE_MODULES) and fingerprint.code_digest(files) == fingerprint.code_digest()
    with pytest.raises(ImportError, match="no Python source"):
        fingerprint.module_files(("monojsg.no_such_module",))
