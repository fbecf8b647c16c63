"""The package list of monojsg, derived from the source tree (everything else is in ``pyproject.toml``).

Three top-level folders are installed under the ``monojsg`` namespace (``PACKAGE_DIR``), so that
nothing shadows Hugging Face's ``datasets`` or a generic ``train`` module. setuptools' automatic
discovery cannot follow such a mapping, so each mapped folder is searched with ``find_packages``
and its packages are prefixed with the folder's import name: a new subpackage (a folder with an
``__init__.py``) is installed without being listed anywhere. ``tests/test_packaging.py`` builds the
wheel and imports every module of the source tree from a fresh virtual environment.
"""

from setuptools import find_packages, setup

#: Import name → folder (relative to this file).
PACKAGE_DIR = {
    "monojsg": "monojsg",
    "monojsg.preprocessing": "preprocessing",
    "monojsg.datasets": "datasets",
    "monojsg.train": "train",
}


def discover_packages(package_dir: dict[str, str] = PACKAGE_DIR) -> list[str]:
    """Every package under each mapped folder, under its import name (sorted)."""
    names = set()
    for name, folder in package_dir.items():
        names.add(name)
        names.update(f"{name}.{sub}" for sub in find_packages(folder))
    return sorted(names)


if __name__ == "__main__":
    setup(package_dir=PACKAGE_DIR, packages=discover_packages())
