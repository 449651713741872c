"""`pvbench render --executor ray`: the same bytes as local workers, Ray's retries, resume after SIGKILL, errors."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from pvbench.cli import main
from helpers import cli, tree_digest

pytest.importorskip("ray", reason="the ray extra (make test installs it)")

BASE = ["render", "--objects", "duck,cat", "--size", "320x240", "--distance", "0.35:0.6", "--split", "train",
        "--count", "6", "--seed", "5", "--no-check"]
RAY = ["--executor", "ray", "--workers", "2"]


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    out = tmp_path_factory.mktemp("ray-render") / "local"
    assert main([*BASE, "--out", str(out)]) == 0
    return out


@pytest.mark.slow
@pytest.mark.parametrize("files", ["driver", "shared"])
def test_ray_writes_the_bytes_local_workers_write(local, tmp_path, files):
    out = tmp_path / files
    assert main([*BASE, *RAY, "--ray-files", files, "--out", str(out)]) == 0
    assert tree_digest(out) == tree_digest(local)


@pytest.mark.slow
def test_a_dead_worker_is_retried_and_a_killed_run_resumes(local, tmp_path):
    marker = tmp_path / "crashed"
    env = {**os.environ, "PVBENCH_TEST_RAY_CRASH_ONCE": f"3:{marker}"}
    retried = tmp_path / "retried"
    proc = subprocess.run([sys.executable, "-m", "pvbench.cli", *BASE, *RAY, "--out", str(retried)],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    assert marker.exists(), "the task of image 3 never killed its worker"
    assert tree_digest(retried) == tree_digest(local)

    longer = [*BASE, "--count", "16"]  # the last --count wins: room to kill the run half-way
    reference = tmp_path / "reference"
    assert main([*longer, "--out", str(reference)]) == 0
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "pvbench.cli", *longer, *RAY, "--out", str(out)]
    run = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    rgb = out / "train" / "000000" / "rgb"
    deadline = time.time() + 180
    while time.time() < deadline and not (rgb.is_dir() and len(list(rgb.glob("*.png"))) >= 2):
        time.sleep(0.05)
    os.killpg(run.pid, signal.SIGKILL)  # the driver and the Ray instance it started
    run.wait()
    assert len(list(rgb.glob("*.png"))) < 16, "killed too late to test resuming"
    resumed = cli(*longer, *RAY, "--out", str(out))
    assert resumed.returncode == 0, resumed.stderr
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name]
    assert tree_digest(out) == tree_digest(reference)


def test_an_unreachable_address_is_a_clear_error_and_writes_nothing(tmp_path):
    out = tmp_path / "never"
    t0 = time.perf_counter()
    proc = cli(*BASE, "--executor", "ray", "--ray-address", "127.0.0.1:9", "--out", str(out))
    assert proc.returncode == 2
    assert "--ray-address 127.0.0.1:9: no Ray cluster answers there" in proc.stderr
    assert time.perf_counter() - t0 < 60
    assert not out.exists()
    bad = cli(*BASE, "--executor", "ray", "--ray-address", "head-without-port", "--out", str(out))
    assert bad.returncode == 2 and "expected HOST:PORT" in bad.stderr


def test_without_ray_the_error_names_the_extra(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    out = tmp_path / "never"
    assert main([*BASE, "--executor", "ray", "--out", str(out)]) == 2
    assert "pip install 'pvbench[ray]'" in capsys.readouterr().err
    assert not out.exists()


def test_ray_flags_need_the_ray_executor(tmp_path, capsys):
    assert main([*BASE, "--ray-address", "127.0.0.1:6379", "--out", str(tmp_path / "x")]) == 2
    assert "apply to --executor ray" in capsys.readouterr().err


def test_a_local_instance_listens_on_the_loopback_address_only():
    from pvbench.ray_support import session

    with session(None, 2) as ray:
        assert ray.cluster_resources().get("CPU") == 2
        assert {n["NodeManagerAddress"] for n in ray.nodes()} == {"127.0.0.1"}
    assert not ray.is_initialized()


@pytest.mark.slow
def test_bench_render_on_ray_reports_its_overhead(tmp_path):
    import json

    out = tmp_path / "bench.json"
    assert main(["bench", "render", "--executor", "ray", "--count", "4", "--workers", "1", "--repeats", "1",
                 "--skip-memory", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["ray"]
    assert [(r["executor"], r["files"]) for r in rows] == [("local", None), ("ray", "driver"), ("ray", "shared")]
    local = rows[0]["images_per_s"]
    for r in rows[1:]:
        assert r["images_per_s"] > 0 and r["ray_start_s"] > 0
        assert r["overhead"] == pytest.approx(1 - r["images_per_s"] / local, abs=2e-3)
    assert main(["bench", "render", "--executor", "ray", "--repeats", "0"]) == 2
