"""scripts/device_check.sh runs on a CPU machine: the GPU parts skipped, and said so."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(torch.cuda.is_available(), reason="on a GPU machine the full check runs (minutes)")
def test_device_check_runs_on_a_cpu_and_says_what_it_skipped(tmp_path: Path) -> None:
    venv = Path(sys.executable).parent.parent
    env = {**os.environ, "OUT": str(tmp_path / "out"), "DEVICE_CHECK_QUICK": "1", "VENV": str(venv)}
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "device_check.sh")], capture_output=True, text=True,
                          env=env, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    report = (tmp_path / "out" / "report.md").read_text()
    assert "- GPU: none (CPU only)" in report
    assert "## 1. EGL rendering" in report and "GL vendor / renderer:" in report
    assert "4 labelled images" in report
    assert report.count("skipped: no CUDA device") == 2 and "- CUDA: skipped (no CUDA device)" in report
    assert "- CPU: " in report and "px from the true keypoints" in report
