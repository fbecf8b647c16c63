"""Packaging (issue 16, point 8): the wheel holds every package of the source tree.

The package list is derived by ``setup.py`` (``find_packages`` per mapped folder). This test builds
the wheel from a copy of the tree, installs it into a fresh virtual environment that sees the
installed dependencies but not the editable install, and imports every module of the source tree
from it.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: Import name → folder (the mapping of setup.py, repeated here so the test checks it independently).
MAPPED = {"monojsg": "monojsg", "monojsg.preprocessing": "preprocessing", "monojsg.datasets": "datasets",
          "monojsg.train": "train"}


#: Subpackages the test adds to its copy of the tree: a new subpackage must be installed unlisted.
NEW_PACKAGES = ("monojsg/geometry/_new_subpackage", "preprocessing/_new_subpackage/inner")


def source_modules(tree: Path = REPO) -> list[str]:
    """Every module of the source tree under its import name (packages need an ``__init__.py``)."""
    out = []
    for name, folder in MAPPED.items():
        root = tree / folder
        for path in sorted(root.rglob("*.py")):
            rel = path.relative_to(root)
            if "__pycache__" in rel.parts or not all((root / Path(*rel.parts[:i]) / "__init__.py").is_file()
                                                       for i in range(len(rel.parts))):
                continue
            parts = [name, *rel.with_suffix("").parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out.append(".".join(parts))
    return sorted(set(out))


def _site_dirs() -> list[str]:
    """The site-packages directories of this interpreter (where the dependencies are)."""
    return [p for p in sys.path if p and Path(p).name in ("site-packages", "dist-packages") and Path(p).is_dir()]


@pytest.mark.slow
def test_wheel_installs_every_module(tmp_path):
    # 1. build the wheel from a clean copy of what the wheel is made of
    src = tmp_path / "src"
    for item in ("setup.py", "pyproject.toml", "README.md", *MAPPED.values()):
        p = REPO / item
        if p.is_dir():
            shutil.copytree(p, src / item, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        elif p.is_file():
            src.mkdir(exist_ok=True)
            shutil.copy2(p, src / item)
    for pkg in NEW_PACKAGES:  # e.g. what monojsg/schema/ was when it was split out of schema.py
        for d in (src / pkg, (src / pkg).parent):
            d.mkdir(parents=True, exist_ok=True)
            (d / "__init__.py").touch()
        (src / pkg / "probe.py").write_text("VALUE = 1\n")
    dist = tmp_path / "dist"
    has_bdist_wheel = (importlib.util.find_spec("wheel") is not None
                       or importlib.util.find_spec("setuptools.command.bdist_wheel") is not None)
    cmd = [sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-q", "-w", str(dist)]
    build = subprocess.run(cmd + (["--no-build-isolation"] if has_bdist_wheel else []), capture_output=True,
                           text=True, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    (wheel,) = dist.glob("monojsg-*.whl")

    # 2. a fresh virtual environment: no pip, no editable install; the dependencies through a .pth
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False, symlinks=os.name != "nt").create(env_dir)
    py = env_dir / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    (site / "zz_dependencies.pth").write_text("\n".join(_site_dirs()) + "\n")
    inst = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index",
                           "-q", str(wheel)], capture_output=True, text=True, timeout=300)
    assert inst.returncode == 0, inst.stdout + inst.stderr

    # 3. import every module of the source tree from the installed wheel (outside the source tree)
    modules = source_modules(src)
    assert {"monojsg.schema.codec", "monojsg.preprocessing.waymo.v2", "monojsg.datasets.loader",
            "monojsg.train.trainer", "monojsg.geometry._new_subpackage.probe",
            "monojsg.preprocessing._new_subpackage.inner.probe"} <= set(modules)
    assert set(source_modules()) <= set(modules)
    probe = (
        "import importlib, importlib.util, json, sys\n"
        "out = {}\n"
        f"for m in {modules!r}:\n"
        "    try:\n"  # a __main__ module runs its program on import: found, not run
        "        out[m] = importlib.util.find_spec(m).origin if m.endswith('.__main__') "
        "else importlib.import_module(m).__file__\n"
        "    except Exception as exc:\n"
        "        out[m] = 'ERROR ' + type(exc).__name__ + ': ' + str(exc)\n"
        "print(json.dumps(out))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    run = subprocess.run([str(py), "-c", probe], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
    assert run.returncode == 0, run.stderr
    files = json.loads(run.stdout.strip().splitlines()[-1])
    errors = {m: f for m, f in files.items() if f.startswith("ERROR")}
    assert not errors, errors
    outside = {m: f for m, f in files.items() if not Path(f).resolve().is_relative_to(site.resolve())}
    assert not outside, f"imported from outside the installed wheel: {outside}"
    # the package data travels too
    assert (site / "monojsg" / "configs" / "kitti.yaml").is_file()
