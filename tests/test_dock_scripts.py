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


def _run(ws: Path) -> str:
    env = dict(os.environ, COUNT="6", NEAR_COUNT="3", PROFILE="tiny", STEPS="30", VC_STEPS="10", EPISODES="1", ENVS="land",
               NOISES="0.2", TIME_LIMIT="8", WORKERS="1", PVBENCH_WORKSPACE=str(ws), VENV=str(VENV))
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "dock_models.sh")], capture_output=True, text=True,
                          env=env, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout + proc.stderr


def _digests(models: Path) -> dict[str, str]:
    return {name: hashlib.sha256((models / name / "checkpoint.pt").read_bytes()).hexdigest() for name in MODELS}


def test_dock_models_script_trains_every_model_runs_every_estimator_and_resumes(tmp_path: Path) -> None:
    ws = tmp_path / "ws"
    _run(ws)
    for env in ("land", "surface", "underwater"):  # a far and a near training set per environment
        for part, n in (("dock-robot", 6), ("dock-near", 3)):
            assert len(list((ws / "datasets" / f"{part}-{env}" / "train").rglob("rgb/*.png"))) == n, (part, env)
    first = _digests(ws / "models")
    episodes = pd.read_csv(ws / "results" / "dock" / "episodes.csv")
    labels = {"truth", "truth+noise0.2", "oracle", "none", "pvnet:pvnet-dock-near-tiny",
              "pvnet-vc:pvnet-vc-dock-near-tiny", "cos-pvnet:cos-pvnet-dock-near-tiny"}
    assert set(episodes["estimator"]) == labels and set(episodes["env"]) == {"land"}
    assert (episodes.groupby("estimator").size() == 1).all()
    table = (ws / "results" / "dock" / "dock.md").read_text()
    assert "cos-pvnet:cos-pvnet-dock-near-tiny" in table and "| land | oracle |" in table

    # a second run: every dataset, model and episode is found done, nothing is redone
    out = _run(ws)
    assert _digests(ws / "models") == first
    # the script's first study has every estimator but cos-pvnet, its second every one
    assert out.count(": done") == 2 * len(labels) - 1
    again = pd.read_csv(ws / "results" / "dock" / "episodes.csv")
    assert len(again) == len(episodes)
