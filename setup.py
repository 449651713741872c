"""Package discovery for pvbench's layout.

The import root ``pvbench`` is assembled from top-level folders
(``[tool.setuptools.package-dir]`` in pyproject.toml: ``render/`` is
``pvbench.render`` and so on). setuptools' own discovery cannot follow such a
mapping, so this file lists every folder under each mapped root as a package
(data folders such as ``assets/models`` included): a new subpackage or data
folder is packaged without editing a list. Everything else is in pyproject.toml.
"""

from pathlib import Path

from setuptools import setup

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent
SKIP = {"__pycache__", "build", "dist"}


def discover_packages() -> list[str]:
    """Every folder under each mapped package root, as a dotted package name."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    mapping: dict[str, str] = config["tool"]["setuptools"]["package-dir"]
    packages = []
    for name, folder in mapping.items():
        base = ROOT / folder
        for path in [base, *sorted(base.rglob("*"))]:
            rel = path.relative_to(base).parts
            if not path.is_dir() or any(p in SKIP or p.startswith(".") or p.endswith(".egg-info") for p in rel):
                continue
            packages.append(".".join((name, *rel)))
    return sorted(set(packages))


setup(packages=discover_packages())
