"""scripts/dock_models.sh (and the scripts/dock_benchmark.sh it runs) end to end at the `tiny` profile:
the module's training sets, the three models, every estimator's episodes, the tables; and resumable.

The real study (`cpu` profile, 30 episodes of 60 s) takes hours; this runs the same scripts on a few
images, one short episode per estimator on land.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
VENV = Path(sys.executable).parents[1]  # the environment the tests run in
MODELS = ("pvnet-dock-near-tiny", "pvnet-vc-dock-near-tiny", "cos-pvnet-dock-near-tiny")


def _run(ws: Path, script: str = "dock_models.sh", **extra: str) -> str:
    env = dict(os.environ, COUNT="4", NEAR_COUNT="2", PROFILE="tiny", STEPS="30", VC_STEPS="10", EPISODES="1",
               ENVS="land", NOISES="0.2", TIME_LIMIT="8", WORKERS="1", PVBENCH_WORKSPACE=str(ws), VENV=str(VENV),
               **extra)
    proc = subprocess.run(["bash", str(ROOT / "scripts" / script)], capture_output=True, text=True,
                          env=env, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout + proc.stderr


def _digests(models: Path) -> dict[str, str]:
    return {name: hashlib.sha256((models / name / "checkpoint.pt").read_bytes()).hexdigest() for name in MODELS}


def test_dock_models_script_trains_every_model_runs_every_estimator_and_resumes(tmp_path: Path) -> None:
    ws = tmp_path / "ws"
    _run(ws)
    for env in ("land", "surface", "underwater"):  # a far and a near training set per environment
        for part, n in (("dock-robot", 4), ("dock-near", 2)):
            assert len(list((ws / "datasets" / f"{part}-{env}" / "train").rglob("rgb/*.png"))) == n, (part, env)
    first = _digests(ws / "models")
    episodes = pd.read_csv(ws / "results" / "dock" / "episodes.csv")
    labels = {"truth", "truth+noise0.2", "oracle", "none", "pvnet:pvnet-dock-near-tiny",
              "pvnet-vc:pvnet-vc-dock-near-tiny", "cos-pvnet:cos-pvnet-dock-near-tiny"}
    assert set(episodes["estimator"]) == labels and set(episodes["env"]) == {"land"}
    assert (episodes.groupby("estimator").size() == 1).all()
    table = (ws / "results" / "dock" / "dock.md").read_text()
    assert "cos-pvnet:cos-pvnet-dock-near-tiny" in table and "| land | oracle |" in table

    # the study again: every estimator's episodes are found done, none is run again
    models = ",".join(str(ws / "models" / m) for m in MODELS)
    out = _run(ws, "dock_benchmark.sh", MODELS=models)
    runs = [line for line in out.splitlines() if line.startswith("== ")]
    assert len(runs) == len(labels) and all(line.endswith(": done") for line in runs), runs
    assert _digests(ws / "models") == first
    again = pd.read_csv(ws / "results" / "dock" / "episodes.csv")
    assert again.equals(episodes)
