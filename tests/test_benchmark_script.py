"""scripts/benchmark_cpu.sh end to end at the `tiny` profile: every model, every protocol, and resumable.

The real run (`cpu` profile) takes hours; this runs the same script on a few
images so that what it writes (models, rows per method and protocol, the
headline CSV) and its resume behaviour are tested.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd

from pvbench.benchmark.results import read_results

ROOT = Path(__file__).resolve().parents[1]
VENV = Path(sys.executable).parents[1]  # the environment the tests run in
METHODS = {"oracle", "pvnet", "pvnet-vc", "pvnet-vc/plain", "pvnet+vc-head", "cos-pvnet", "cos-pvnet/plain"}


def _run(ws: Path, rc: int = 0, **extra: str) -> str:
    env = dict(os.environ, PROFILE="tiny", TRAIN_COUNT="16", TEST_COUNT="2", VC_STEPS="10", STEPS="40", PARTS="duck:0",
               PVBENCH_WORKSPACE=str(ws), VENV=str(VENV), **extra)
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "benchmark_cpu.sh")], capture_output=True, text=True,
                          env=env, timeout=1200)
    assert proc.returncode == rc, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout + proc.stderr


def _digests(folder: Path) -> dict[str, str]:
    return {p.parent.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.glob("*/checkpoint.pt"))}


def test_benchmark_script_runs_every_model_and_protocol_and_resumes(tmp_path: Path) -> None:
    ws = tmp_path / "ws"
    _run(ws)
    models = ws / "models"
    first = _digests(models)
    assert set(first) == {"pvnet-duck-tiny", "pvnet-vc-duck-tiny", "pvnet+vc-head-duck-tiny", "cos-pvnet-duck-tiny"}
    steps = {m: json.loads((models / m / "model.json").read_text())["total_steps"] for m in first}
    assert steps["pvnet-duck-tiny"] == 40 and steps["cos-pvnet-duck-tiny"] == 32  # 0.8 x STEPS: the same time
    df = pd.read_csv(ws / "results" / "results.csv")
    protocols = set(df["protocol"])
    assert {"lm", "lmo", "occ-mixed"} <= protocols
    for protocol in protocols:
        assert set(df.loc[df["protocol"] == protocol, "method"]) == METHODS, protocol
    headline = pd.read_csv(ws / "results" / "headline-copy.csv")
    assert {"protocol", "object", "method", "metric", "value", "ci_low", "ci_high", "seeds"} <= set(headline.columns)
    assert set(headline["method"]) >= {"pvnet", "pvnet-vc", "cos-pvnet"}
    # the part's rows are kept apart, and the headline tabled from the part files is the workspace's own
    part = read_results(ws / "results" / "parts" / "duck-seed0.csv.gz")
    assert len(part) == len(df) and set(part["method"]) == METHODS
    assert (ws / "results" / "headline-copy.csv").read_bytes() == (ws / "results" / "headline.csv").read_bytes()

    # a second run with VARIANTS: the finished pvnet is kept as it is (its training resumes to nothing) and
    # re-scored the same, the missing cos-pvnet is retrained and re-scored, every other model and row (the
    # oracle's too) is kept
    import shutil

    shutil.rmtree(models / "cos-pvnet-duck-tiny")
    out = _run(ws, VARIANTS="pvnet,cos-pvnet")
    assert "duck:0 done" in out and "pvnet-vc" not in out.split("evaluate")[0]
    redone = _digests(models)
    assert set(redone) == set(first)
    assert {k: v for k, v in redone.items() if k != "cos-pvnet-duck-tiny"} == {
        k: v for k, v in first.items() if k != "cos-pvnet-duck-tiny"}
    again = pd.read_csv(ws / "results" / "results.csv")
    assert len(again) == len(df) and set(again["method"]) == METHODS
    cols = ["protocol", "method", "im_id", "add_pass", "proj_pass"]

    def rows(frame: pd.DataFrame) -> pd.DataFrame:
        kept = frame.loc[~frame["method"].str.startswith("cos-pvnet"), cols]
        return kept.sort_values(cols).reset_index(drop=True)

    assert rows(again).equals(rows(df))
    # the part file after a partial re-score: still every model's rows
    assert len(read_results(ws / "results" / "parts" / "duck-seed0.csv.gz")) == len(df)
    assert "VARIANTS: unknown model 'pvnet-x'" in _run(ws, rc=2, VARIANTS="pvnet-x")


def _plan(tmp_path: Path, **extra: str) -> str:
    unset = ("PROFILE", "STEPS", "COS_STEPS", "PARTS_DIR", "HEADLINE")  # nothing of the caller's shell
    env = {k: v for k, v in os.environ.items() if k not in unset}
    env.update(DRY_RUN="1", PVBENCH_WORKSPACE=str(tmp_path / "ws"), VENV=str(VENV), **extra)
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "benchmark_cpu.sh")], capture_output=True, text=True,
                          env=env, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_only_the_profile_own_lengths_write_the_committed_parts(tmp_path: Path) -> None:
    # the cpu profile at its own steps writes the committed part files and headline
    own = _plan(tmp_path, PROFILE="cpu")
    assert "part rows -> docs/runs/cpu; headline -> docs/results.csv" in own
    assert "pvnet steps profile default; cos-pvnet steps profile default" in own
    # at other lengths its rows stay in the workspace: they never replace the committed parts
    longer = _plan(tmp_path, PROFILE="cpu", STEPS="3000")
    assert "pvnet steps 3000; cos-pvnet steps 2400" in longer
    assert f"part rows -> {tmp_path / 'ws'}/results/parts; headline -> {tmp_path / 'ws'}/results/headline-copy.csv" in longer
    assert "docs/" not in _plan(tmp_path, PROFILE="cpu", COS_STEPS="2000")
    # where the caller says, there
    assert "part rows -> /x/parts; headline -> /x/h.csv" in _plan(tmp_path, PROFILE="cpu", STEPS="3000",
                                                                   PARTS_DIR="/x/parts", HEADLINE="/x/h.csv")
    # nothing was made
    assert not (tmp_path / "ws").exists()
