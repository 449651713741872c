"""Shared fixtures."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

# PyOpenGL reads its platform once, at first import: EGL for in-process renders.
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

sys.path.insert(0, str(Path(__file__).resolve().parent))

# Under pytest-xdist (`make test` runs `-n auto`) the workers share the cores:
# each one's torch (and the pvbench processes its tests start, which inherit
# the variable) gets its share of them. Two torch jobs that each spin a thread
# per core on the same cores slow each other several-fold.
_workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _workers > 1:
    _cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, _cores // _workers)))


@pytest.fixture(scope="session")
def models():
    from pvbench.dataset.models import open_models

    return open_models()


@pytest.fixture(scope="module")
def duck(models):
    """The duck's mesh as ``(vertices (N, 3) float64, faces (F, 3), diameter)``, metres."""
    import numpy as np

    obj_id = models.id_of("duck")
    mesh = models.mesh(obj_id)
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces), models.info(obj_id).diameter


@pytest.fixture(scope="module")
def duck_keypoints(models):
    """The duck's 9 keypoints (8 FPS points and the centre), ``(9, 3)`` metres."""
    return models.keypoints(models.id_of("duck"), 8)


#: The longest test files (their set-ups and tests together, measured on 2 cores), run first: under
#: pytest-xdist (`--dist loadfile`) a file runs on one worker, and a long file left for last keeps one
#: worker busy while the other has nothing to do. A scheduling hint only: the order changes no result.
LONGEST_FIRST = ("test_end_to_end.py", "pvnet/test_export.py", "test_dock_scripts.py", "tasks/test_dock.py",
                 "test_benchmark_script.py", "pvnet/test_train.py", "distributed/test_ray_render.py")


def _file_rank(item) -> int:
    path = item.nodeid.split("::", 1)[0]
    return next((i for i, name in enumerate(LONGEST_FIRST) if path == f"tests/{name}"), len(LONGEST_FIRST))


def pytest_collection_modifyitems(config, items):
    items.sort(key=_file_rank)  # stable: the order within each file, and of the other files, is kept
    try:
        import torch

        has_cuda = torch.cuda.is_available()
    except Exception:  # pragma: no cover
        has_cuda = False
    if has_cuda:
        return
    skip = pytest.mark.skip(reason="needs a CUDA GPU")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)
