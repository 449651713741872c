"""`pvbench bench train --quick`: the speed benchmark runs end to end and reports what it says."""

from __future__ import annotations

import json

from helpers import cli


def test_bench_train_quick_writes_every_measurement(tmp_path):
    out = tmp_path / "bench.json"
    proc = cli("bench", "train", "--quick", "--variants", "pvnet,cos-pvnet", "--strategies", "full,frozen-encoder",
               "--json", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(out.read_text())
    train = {(r["profile"], r["variant"], r["strategy"]): r for r in res["train"]}
    assert set(train) == {("tiny", v, s) for v in ("pvnet", "cos-pvnet") for s in ("full", "frozen-encoder")}
    for r in train.values():
        assert r["images_per_s"] > 0 and r["precision"] in ("fp32", "bf16")
    fwd = {(r["variant"], r["dtype"]) for r in res["forward"]}
    assert {("pvnet", "fp32"), ("pvnet", "bf16"), ("cos-pvnet", "fp32"), ("cos-pvnet", "bf16")} <= fwd
    assert all(r["ms"] > 0 for r in res["forward"])
    assert "| tiny | cos-pvnet | full |" in proc.stdout and "| tiny | cos-pvnet | frozen-encoder |" in proc.stdout
