"""The workspace: every default path pvbench reads or writes, in one place.

The root is ``$PVBENCH_WORKSPACE`` (``~`` expanded; unset or empty means
``./workspace``), made absolute once. Under it::

    datasets/<name>/                          rendered training data
    models/<variant>-<obj1+obj2>-<profile>/   trained models (checkpoint.pt, model.json, train_log.jsonl)
    protocols/<protocol>/<object>/            the protocols' test sets
    results/                                  results.csv, tables, figures
    results/bop19/                            BOP19 CSVs (METHOD_DATASET-SPLIT.csv)
    results/overlays/<protocol>/<variant>/<model>/

Every function takes an optional ``root`` so that a caller with a workspace of
its own (a test, a second workspace) passes it instead of the environment.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

__all__ = [
    "ENV",
    "bop19_dir",
    "dataset_dir",
    "datasets_dir",
    "model_dir",
    "models_dir",
    "overlays_dir",
    "protocol_dir",
    "results_dir",
    "results_file",
    "root",
]

#: The environment variable naming the workspace folder.
ENV = "PVBENCH_WORKSPACE"


def root() -> Path:
    """``$PVBENCH_WORKSPACE`` (``~`` expanded) or ``./workspace`` when unset or empty, absolute."""
    value = os.environ.get(ENV, "").strip()
    return Path(value or "workspace").expanduser().resolve()


def _base(base: Path | None) -> Path:
    return Path(base) if base is not None else root()


def datasets_dir(base: Path | None = None) -> Path:
    return _base(base) / "datasets"


def dataset_dir(name: str, base: Path | None = None) -> Path:
    """``<workspace>/datasets/<name>``."""
    return datasets_dir(base) / name


def models_dir(base: Path | None = None) -> Path:
    return _base(base) / "models"


def model_dir(variant: str, object_names: Sequence[str], profile: str, base: Path | None = None) -> Path:
    """``<workspace>/models/<variant>-<obj1+obj2>-<profile>``."""
    return models_dir(base) / f"{variant}-{'+'.join(object_names)}-{profile}"


def protocol_dir(protocol: str, obj_name: str, base: Path | None = None) -> Path:
    """``<workspace>/protocols/<protocol>/<object>``: a rendered protocol test set."""
    return _base(base) / "protocols" / protocol / obj_name


def results_dir(base: Path | None = None) -> Path:
    return _base(base) / "results"


def results_file(base: Path | None = None) -> Path:
    """``<workspace>/results/results.csv``."""
    return results_dir(base) / "results.csv"


def overlays_dir(results: Path, protocol: str, variant: str, model: str) -> Path:
    """``<results>/overlays/<protocol>/<variant>/<model>``: one model's saved overlays."""
    return Path(results) / "overlays" / protocol / variant / model


def bop19_dir(results: Path) -> Path:
    """``<results>/bop19``: the BOP19-format results CSVs of ``pvbench evaluate``."""
    return Path(results) / "bop19"
