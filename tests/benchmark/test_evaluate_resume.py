"""`pvbench evaluate --resume`: an interrupted run continues with the units it had finished."""

from __future__ import annotations

import pytest

import pvbench.benchmark.run as run_mod
from pvbench.benchmark.results import read_results
from pvbench.cli import main

#: what differs between any two runs
TIMINGS = ["net_ms", "vote_ms", "pnp_ms", "other_ms", "time_s"]


class Interrupted(Exception):
    pass


def _counting(monkeypatch, fail_at: int | None = None) -> list:
    """Count the units the run scores; raise at the ``fail_at``-th (1-based), as a killed run stops."""
    calls: list = []
    original = run_mod._run_job

    def job(*args, **kwargs):
        calls.append((args[0].protocol, args[1][1] if args[1] else "oracle"))
        if fail_at is not None and len(calls) == fail_at:
            raise Interrupted
        return original(*args, **kwargs)

    monkeypatch.setattr(run_mod, "_run_job", job)
    return calls


@pytest.mark.slow
def test_an_interrupted_evaluation_resumes_with_its_finished_units(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PVBENCH_WORKSPACE", str(tmp_path))
    data = tmp_path / "datasets" / "duck-train"
    assert main(["render", "--objects", "duck", "--occlusion", "0", "--split", "train", "--count", "6",
                 "--out", str(data), "--no-check"]) == 0
    assert main(["train", "--variant", "pvnet", "--objects", "duck", "--profile", "tiny", "--steps", "2",
                 "--data", str(data), "--no-progress"]) == 0
    results, partial = tmp_path / "results" / "results.csv", tmp_path / "results" / "partial"
    common = ["evaluate", "--protocols", "lm,lmo", "--count", "2", "--overlays", "0"]

    calls = _counting(monkeypatch)
    assert main(common) == 0
    whole = read_results(results)
    units = [(p, u) for p in ("lm", "lmo") for u in ("pvnet-duck-tiny", "oracle")]
    assert calls == units  # per protocol: the model, then the oracle
    assert not partial.exists()  # nothing waits once the results file is written
    results.unlink()

    # killed while scoring its third unit: the first two wait in partial/, no results file is written
    calls = _counting(monkeypatch, fail_at=3)
    with pytest.raises(Interrupted):
        main(common)
    assert not results.exists()
    assert len(list(partial.glob("*.pkl"))) == 2

    # other settings are other units: a resume with another --count scores every unit itself
    calls = _counting(monkeypatch, fail_at=1)
    with pytest.raises(Interrupted):
        main([*common[:-4], "--count", "1", "--overlays", "0", "--resume"])
    assert calls == units[:1]

    # the same command with --resume scores only what is missing, and writes the same results
    calls = _counting(monkeypatch)
    assert main([*common, "--resume"]) == 0
    assert calls == units[2:]  # lmo's two units
    assert "resumed: 2 of 4 units" in capsys.readouterr().out
    resumed = read_results(results)
    assert resumed.drop(columns=TIMINGS).equals(whole.drop(columns=TIMINGS))
    assert not partial.exists()

    # a damaged unit file is scored again, with a note, never taken
    results.unlink()
    calls = _counting(monkeypatch, fail_at=2)
    with pytest.raises(Interrupted):
        main(common)
    (saved,) = partial.glob("*.pkl")
    saved.write_bytes(b"not rows")
    calls = _counting(monkeypatch)
    assert main([*common, "--resume"]) == 0
    assert calls == units
    out = capsys.readouterr().out
    assert "unreadable" in out and "scored again" in out
    assert read_results(results).drop(columns=TIMINGS).equals(whole.drop(columns=TIMINGS))
