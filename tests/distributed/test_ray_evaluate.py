"""`pvbench evaluate --executor ray`: models x protocols as Ray tasks, the same results file as a local run."""

from __future__ import annotations

import pytest

from pvbench.benchmark.results import read_results
from pvbench.cli import main

pytest.importorskip("ray", reason="the ray extra (make test installs it)")

#: what differs between any two runs, local or not
TIMINGS = ["net_ms", "vote_ms", "pnp_ms", "other_ms", "time_s"]


@pytest.mark.slow
def test_ray_evaluation_writes_the_local_results(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PVBENCH_WORKSPACE", str(tmp_path))
    data = tmp_path / "datasets" / "duck-train"
    assert main(["render", "--objects", "duck", "--occlusion", "0", "--split", "train", "--count", "8",
                 "--out", str(data), "--no-check"]) == 0
    for variant in ("pvnet", "pvnet-vc"):
        assert main(["train", "--variant", variant, "--objects", "duck", "--profile", "tiny", "--steps", "3",
                     "--data", str(data), "--no-progress"]) == 0
    common = ["evaluate", "--protocols", "lm,lmo", "--count", "2", "--overlays", "1"]
    assert main(common) == 0
    local = read_results(tmp_path / "results" / "results.csv")
    (tmp_path / "results" / "results.csv").unlink()
    assert main([*common, "--executor", "ray", "--workers", "2"]) == 0
    ray = read_results(tmp_path / "results" / "results.csv")
    assert len(local) == len(ray) > 0
    assert set(local["method"]) == {"oracle", "pvnet", "pvnet-vc+full", "pvnet-vc+full/plain"}
    assert local.drop(columns=TIMINGS).equals(ray.drop(columns=TIMINGS))
    overlays = sorted(p.relative_to(tmp_path) for p in (tmp_path / "results" / "overlays").rglob("*.png"))
    assert len(overlays) == 2 * 3  # one per protocol and model, the oracle included

    assert main(["evaluate", "--protocols", "lm", "--count", "1", "--ray-address", "127.0.0.1:6379"]) == 2
    assert "applies to --executor ray" in capsys.readouterr().err


def test_evaluate_on_ray_without_ray_or_its_cluster_says_so(tmp_path, monkeypatch, capsys):
    import sys

    monkeypatch.setenv("PVBENCH_WORKSPACE", str(tmp_path))
    assert main(["evaluate", "--executor", "ray", "--ray-address", "127.0.0.1:9"]) == 2
    assert "--ray-address 127.0.0.1:9: no Ray cluster answers there" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "ray", None)
    assert main(["evaluate", "--executor", "ray"]) == 2
    assert "pip install 'pvbench[ray]'" in capsys.readouterr().err
