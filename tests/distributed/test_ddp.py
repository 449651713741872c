"""`pvbench train --ddp 2`: two gloo processes on the CPU reach the weights of one process with the same global batch."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from pvbench.cli import main
from pvbench.pvnet.checkpoint import load_checkpoint
from helpers import cli

TRAIN = ["train", "--variant", "pvnet", "--objects", "duck", "--profile", "tiny", "--steps", "3", "--batch-size", "4",
         "--deterministic", "--no-progress", "--workers", "0", "--amp", "none"]


def _losses(model_dir):
    return [json.loads(line)["total"] for line in (model_dir / "train_log.jsonl").read_text().splitlines()
            if '"step"' in line]


def _largest_difference(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    for k in a:
        if not a[k].is_floating_point():
            assert torch.equal(a[k], b[k]), k  # the step counters of BatchNorm
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a if a[k].is_floating_point())


@pytest.mark.slow
def test_two_processes_train_the_weights_of_one(tmp_path):
    """Float tolerance, measured: one process run on one thread instead of two differs from itself by float
    rounding (amplified by Adam, whose first steps move each weight by about the learning rate whatever the
    gradient's size); two processes must be as close to one as that."""
    data = tmp_path / "duck"
    assert main(["render", "--objects", "duck", "--occlusion", "0:0.4", "--split", "train", "--count", "8",
                 "--size", "320x240", "--out", str(data), "--no-check"]) == 0
    one, one_thread, two, other = (tmp_path / n for n in ("one", "one-thread", "two", "other"))
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # the reference runs on two threads (under pytest-xdist a worker has one)
    try:
        assert main([*TRAIN, "--data", str(data), "--out", str(one)]) == 0
    finally:
        torch.set_num_threads(threads)
    proc = cli(*TRAIN, "--data", str(data), "--out", str(two), "--ddp", "2")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("trained pvnet") == 1  # rank 0 reports
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    single = subprocess.run([sys.executable, "-m", "pvbench.cli", *TRAIN, "--data", str(data), "--out", str(one_thread)],
                            capture_output=True, text=True, timeout=300, env=env)
    assert single.returncode == 0, single.stderr[-3000:]
    assert main([*TRAIN, "--data", str(data), "--out", str(other), "--seed", "1"]) == 0

    a, a1, b, c = (load_checkpoint(d / "checkpoint.pt").model_state for d in (one, one_thread, two, other))
    rounding = _largest_difference(a, a1)
    ddp = _largest_difference(a, b)
    assert ddp <= 2 * rounding + 1e-6, f"2 processes differ by {ddp:.2e}, one process from itself by {rounding:.2e}"
    assert _largest_difference(a, c) > 10 * ddp  # another seed: the comparison can fail
    # the logged losses are the whole batch's, written once
    assert len(_losses(two)) == 3
    assert _losses(two) == pytest.approx(_losses(one), rel=1e-4)


def test_ddp_refuses_a_batch_it_cannot_split(tmp_path):
    data = tmp_path / "duck"
    assert main(["render", "--objects", "duck", "--occlusion", "0", "--split", "train", "--count", "4",
                 "--size", "320x240", "--out", str(data), "--no-check"]) == 0
    proc = cli("train", "--variant", "pvnet", "--objects", "duck", "--profile", "tiny", "--steps", "1",
               "--batch-size", "3", "--data", str(data), "--out", str(tmp_path / "m"), "--ddp", "2", "--no-progress")
    assert proc.returncode != 0
    assert "does not split over 2 processes" in proc.stderr
    assert main(["train", "--data", str(data), "--ddp", "0", "--profile", "tiny"]) == 2
