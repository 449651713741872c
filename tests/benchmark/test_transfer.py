"""The transfer study's table (benchmark/transfer.py) and its script's arms."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pvbench.benchmark import transfer
from pvbench.errors import PvbenchError

from helpers import fake_results

ROOT = Path(__file__).resolve().parents[2]


def _frame(rates: dict[str, list[int]]) -> pd.DataFrame:
    """Full results rows (the columns and format `pvbench evaluate` writes), one per target."""
    template = fake_results().query("variant == 'pvnet'").iloc[0]
    rows = []
    for protocol, passes in rates.items():
        for i, ok in enumerate(passes):
            rows.append({**template.to_dict(), "method": "pvnet", "protocol": protocol, "scene_id": 0, "im_id": i,
                         "gt_id": 0, "proj_pass": bool(ok)})
    return pd.DataFrame(rows)


def _arm(lm: int, robot: int, n: int = 20) -> pd.DataFrame:
    """``lm`` and each robot protocol passing for the first ``lm`` / ``robot`` of ``n`` targets."""
    ones = lambda k: [1] * k + [0] * (n - k)  # noqa: E731
    return _frame({"lm": ones(lm), "lmo": ones(lm // 2), **{p: ones(robot) for p in transfer.ROBOT}})


def test_rates_ratios_paired_test_and_the_goal():
    frames = {"plain": _arm(10, 2), "good": _arm(12, 11), "worse-lm": _arm(6, 6), "far": _arm(12, 6)}
    rows = {r["arm"]: r for r in transfer.transfer_rows(frames)}
    assert rows["plain"]["cells"]["lm"].value == pytest.approx(50.0)
    assert rows["plain"]["cells"]["lm"].n == 20
    assert list(rows["plain"]["cells"]) == ["lm", "lmo", *transfer.ROBOT]  # the protocols in their order
    assert rows["good"]["ratios"]["robot-land"] == pytest.approx(11 / 12)
    assert rows["plain"]["goal"] is None  # the baseline is not judged against itself
    assert rows["good"]["goal"] is True
    assert rows["far"]["goal"] is False  # robot at 0.5 of lm
    assert rows["worse-lm"]["goal"] is False  # robot = lm, but lm below the plain arm's
    d, p, n = rows["worse-lm"]["lm_vs_base"]
    assert d == pytest.approx(-20.0) and n == 20 and 0 < p <= 1
    # paired on the same targets: 4 targets pass on plain only
    from pvbench.benchmark.tables import mcnemar
    assert p == pytest.approx(mcnemar(np.r_[np.ones(6), np.zeros(14)], np.r_[np.ones(10), np.zeros(10)])[2])
    text = transfer.markdown(list(rows.values()))
    assert "| good | 60.0 [" in text and "| met |" in text and "not met" in text
    assert "-20.0 (p " in text


def test_missing_results_and_method_are_clear_errors(tmp_path, capsys):
    with pytest.raises(PvbenchError, match="no results for arm 'absent'"):
        transfer.load_arms(tmp_path, ["absent"])
    with pytest.raises(PvbenchError, match="no rows of method 'cos-pvnet'"):
        transfer.transfer_rows({"plain": _arm(5, 5)}, method="cos-pvnet")
    (tmp_path / "plain" / "results").mkdir(parents=True)
    _arm(5, 4).to_csv(tmp_path / "plain" / "results" / "results.csv", index=False)
    assert transfer.main([str(tmp_path), "plain", "--csv", str(tmp_path / "t.csv")]) == 0
    assert "| plain | 25.0 [" in capsys.readouterr().out
    cells = pd.read_csv(tmp_path / "t.csv")
    assert set(cells["protocol"]) == {"lm", "lmo", *transfer.ROBOT}
    assert cells.loc[cells["protocol"] == "robot-land", "relative_to_lm"].item() == pytest.approx(0.8)
    assert transfer.main([str(tmp_path), "plain", "nothing"]) == 2
    assert "nothing" in capsys.readouterr().err


def test_an_arm_can_be_read_from_a_kept_file(tmp_path, capsys):
    kept = tmp_path / "kept"
    kept.mkdir()
    _arm(12, 11).to_csv(kept / "good-duck.csv.gz", index=False)  # compressed, as the script keeps them
    (tmp_path / "plain" / "results").mkdir(parents=True)
    _arm(10, 2).to_csv(tmp_path / "plain" / "results" / "results.csv", index=False)
    assert transfer.main([str(tmp_path), "plain", f"good={kept / 'good-duck.csv.gz'}"]) == 0
    out = capsys.readouterr().out
    assert "| good | 60.0 [" in out and "| met |" in out
    with pytest.raises(PvbenchError, match="no results for arm 'gone'"):
        transfer.load_arms(tmp_path, [f"gone={kept / 'gone.csv.gz'}"])
    with pytest.raises(PvbenchError, match="expected NAME or NAME=FILE"):
        transfer.load_arms(tmp_path, ["=x.csv"])
    pd.DataFrame({"x": [1]}).to_csv(kept / "other.csv", index=False)
    with pytest.raises(PvbenchError, match="arm 'odd': .*other.csv: missing columns results_format"):
        transfer.load_arms(tmp_path, [f"odd={kept / 'other.csv'}"])
    future = _arm(5, 5).assign(results_format=99)
    future.to_csv(kept / "future.csv", index=False)
    with pytest.raises(PvbenchError, match=r"arm 'new': .*future.csv: results format \[99\]"):
        transfer.load_arms(tmp_path, [f"new={kept / 'future.csv'}"])
    with pytest.raises(PvbenchError, match="'plain' is given twice"):
        transfer.load_arms(tmp_path, ["plain", f"plain={kept / 'good-duck.csv.gz'}"])


def test_the_study_script_refuses_an_unknown_arm_before_any_work(tmp_path):
    env = dict(os.environ, ARMS="plain,no-glitter", ROOT=str(tmp_path / "t"))
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "transfer_study.sh")], capture_output=True, text=True,
                          env=env, timeout=60)
    assert proc.returncode == 2
    assert "ARMS: unknown arm 'no-glitter'" in proc.stderr
    assert not (tmp_path / "t").exists()
    env["ARMS"] = "plain,randomised+glitter"
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "transfer_study.sh")], capture_output=True, text=True,
                          env=env, timeout=60)
    assert proc.returncode == 2
    assert "ARMS: unknown training '+glitter' of arm 'randomised+glitter'; expected +negatives, +colour or both" in proc.stderr
    assert not (tmp_path / "t").exists()


def test_the_study_script_gives_each_arm_its_render_and_training_flags(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("STEPS", "NEGATIVES", "COLOUR", "PROFILE")}
    env.update(DRY_RUN="1", ROOT=str(tmp_path / "t"),
               ARMS="plain,plain+colour,randomised+negatives,no-effects+negatives+colour")
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "transfer_study.sh")], capture_output=True, text=True,
                          env=env, timeout=60)
    assert proc.returncode == 0, proc.stderr
    lines = [line.split() for line in proc.stdout.splitlines()]
    assert lines == [
        ["plain:", "render", "duck;", "train", "pvnet", "--steps", "3000"],
        ["plain+colour:", "render", "duck;", "train", "pvnet", "--steps", "3000", "--colour-aug", "0.8"],
        ["randomised+negatives:", "render", "duck", "--randomise;", "train", "pvnet", "--steps", "3000",
         "--background-crops", "0.2"],
        ["no-effects+negatives+colour:", "render", "duck", "--randomise", "--effects", "none;", "train", "pvnet",
         "--steps", "3000", "--background-crops", "0.2", "--colour-aug", "0.8"],
    ]
    env.update(ARMS="plain+colour", COLOUR="0.5", STEPS="7000")
    out = subprocess.run(["bash", str(ROOT / "scripts" / "transfer_study.sh")], capture_output=True, text=True,
                         env=env, timeout=60).stdout
    assert out.split() == ["plain+colour:", "render", "duck;", "train", "pvnet", "--steps", "7000", "--colour-aug", "0.5"]
    assert not (tmp_path / "t").exists()


def test_the_ablation_table_pairs_each_arm_with_the_reference(tmp_path, capsys):
    n = 20
    ones = lambda k, start=0: [0] * start + [1] * k + [0] * (n - k - start)  # noqa: E731
    ref = _frame({"lm": ones(12), "robot-land": ones(10)})
    # leaving something out: lm passes the same count but on other targets (4 gained, 4 lost); robot-land
    # loses 6 of the reference's targets
    out = _frame({"lm": ones(12, start=4), "robot-land": ones(4)})
    rows = transfer.ablation_rows({"randomised": ref, "no-x": out, "same": ref}, "randomised")
    assert [r["arm"] for r in rows] == ["no-x", "same"]
    diff, gained, lost, p, common = rows[0]["cells"]["lm"]
    assert (diff, gained, lost, common) == (0.0, 4, 4, 20) and p == pytest.approx(1.0)
    diff, gained, lost, p, common = rows[0]["cells"]["robot-land"]
    assert diff == pytest.approx(-30.0) and (gained, lost) == (0, 6)
    from pvbench.benchmark.tables import mcnemar
    assert p == pytest.approx(mcnemar(np.array(ones(4), bool), np.array(ones(10), bool))[2]) and p < 0.05
    assert rows[1]["cells"]["robot-land"][:3] == (0.0, 0, 0)
    text = transfer.ablation_markdown(rows, "randomised")
    assert "| no-x | +0.0 (+4/-4, p 1) | -30.0 (+0/-6, p 0.031) |" in text
    with pytest.raises(PvbenchError, match="--ablation 'gone': not one of the arms given \\(randomised, no-x\\)"):
        transfer.ablation_rows({"randomised": ref, "no-x": out}, "gone")
    # through the command line, after the transfer table
    for arm, df in (("randomised", ref), ("no-x", out)):
        (tmp_path / arm / "results").mkdir(parents=True)
        df.to_csv(tmp_path / arm / "results" / "results.csv", index=False)
    assert transfer.main([str(tmp_path), "randomised", "no-x", "--ablation", "randomised"]) == 0
    text = capsys.readouterr().out
    assert text.index("robot / lm") < text.index("| no-x | +0.0 (+4/-4, p 1) | -30.0 (+0/-6, p 0.031) |")
    assert transfer.main([str(tmp_path), "randomised", "no-x", "--ablation", "plain"]) == 2
    assert "--ablation 'plain'" in capsys.readouterr().err


def test_the_mixed_arm_renders_half_plain_half_randomised_and_trains_on_both(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("STEPS", "NEGATIVES", "COLOUR", "PROFILE", "COUNT")}
    env.update(DRY_RUN="1", ROOT=str(tmp_path / "t"), ARMS="mixed+negatives", COUNT="1600")
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "transfer_study.sh")], capture_output=True, text=True,
                          env=env, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["mixed+negatives:", "render", "duck", "--seed", "1", "--count", "800,", "duck",
                                   "--randomise", "--count", "800;", "train", "pvnet", "on", "both", "--steps", "3000",
                                   "--background-crops", "0.2"]
    assert not (tmp_path / "t").exists()
