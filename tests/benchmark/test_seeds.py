"""Tables over several training seeds: pooled labels, two-level intervals, per-seed and pooled paired tests."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pvbench.benchmark.results import read_results, write_results
from pvbench.benchmark.seeds import MDD_FACTOR, outcome_matrix, paired_difference, seed_bootstrap
from pvbench.benchmark.tables import bootstrap_mean, build

from helpers import fake_results


def seeded_results(n_seeds: int = 3) -> pd.DataFrame:
    """pvnet, an equal pvnet-vc and a much better cos-pvnet, each trained with ``n_seeds`` seeds."""
    base = fake_results()
    rng = np.random.default_rng(7)
    parts = [base[base["variant"] == "oracle"]]
    for variant, skill in (("pvnet", 0.4), ("pvnet-vc", 0.4), ("cos-pvnet", 0.8)):
        for seed in range(n_seeds):
            rows = base[base["variant"] == variant].copy()
            ok = rng.random(len(rows)) < skill
            rows["proj_pass"] = rows["add_pass"] = rows["cm5deg_pass"] = ok
            rows["model"] = f"{variant}-{rows['object'].iloc[0]}-s{seed}"
            rows["model"] = [f"{variant}-{o}-s{seed}" for o in rows["object"]]
            rows["train_seed"] = seed
            parts.append(rows)
    return pd.concat(parts, ignore_index=True)


def test_seed_bootstrap_and_paired_difference() -> None:
    rng = np.random.default_rng(0)
    one = (rng.random((1, 200)) < 0.3).astype(float)
    v, lo, hi, sd, n = seed_bootstrap([one], seed=1)
    cell = bootstrap_mean([one[0]], seed=1)
    assert v == pytest.approx(cell.value / 100) and n == 200 and np.isnan(sd)
    assert lo == pytest.approx(cell.lo / 100, abs=0.03) and hi == pytest.approx(cell.hi / 100, abs=0.03)
    three = (rng.random((3, 200)) < np.array([[0.2], [0.3], [0.4]])).astype(float)
    v3, lo3, hi3, sd3, _ = seed_bootstrap([three], seed=1)
    assert v3 == pytest.approx(three.mean()) and sd3 == pytest.approx(np.std(three.mean(axis=1), ddof=1))
    assert lo3 < v3 < hi3
    # a method against itself: no difference, p = 1
    same = paired_difference(three, three, seed=2)
    assert same.diff == 0 and same.p == 1.0 and same.n_seeds == 3
    better = paired_difference(np.minimum(1, three + (rng.random(three.shape) < 0.3)), three, seed=2)
    assert better.diff > 0.15 and better.p < 0.01 and better.lo > 0
    assert better.mdd == pytest.approx(MDD_FACTOR * better.se)
    # more targets: a smaller detectable difference
    half = paired_difference(np.minimum(1, three[:, :50] + 1 * (rng.random((3, 50)) < 0.3)), three[:, :50], seed=2)
    assert half.mdd > better.mdd


def test_outcome_matrix_aligns_targets_and_seeds() -> None:
    rows = pd.DataFrame({"object": ["duck"] * 4, "scene_id": 0, "im_id": [0, 1, 0, 1], "gt_id": 0,
                         "train_seed": [0, 0, 1, 1], "proj_pass": [True, False, True, True]})
    m, seeds, targets = outcome_matrix(rows.iloc[[3, 0, 2, 1]], "proj_pass")
    assert seeds == [0, 1] and len(targets) == 2 and m.tolist() == [[1.0, 0.0], [1.0, 1.0]]
    m2, _, _ = outcome_matrix(rows[rows["train_seed"] == 0], "proj_pass", seeds=[0, 1])
    assert np.isnan(m2[1]).all()


def test_tables_pool_seeds_under_one_label(tmp_path) -> None:
    write_results(tmp_path / "results.csv", seeded_results())
    build(read_results(tmp_path / "results.csv"), tmp_path / "out", {"lm": "LINEMOD", "lmo": "LM-O"}, None)
    head = pd.read_csv(tmp_path / "out" / "headline.csv")
    assert set(head["method"]) == {"oracle", "pvnet", "pvnet-vc", "cos-pvnet"}  # no label@model
    assert (head.loc[head["method"] == "cos-pvnet", "seeds"] == 3).all()
    md = (tmp_path / "out" / "tables" / "lm-proj2d.md").read_text()
    assert " sd " in md and "two-level bootstrap" in md
    paired = pd.read_csv(tmp_path / "out" / "tables" / "lm-proj2d-mcnemar.csv")
    duck = paired[(paired["object"] == "duck")]
    assert sorted(duck[duck["method"] == "cos-pvnet"]["seed"].astype(str)) == ["0", "1", "2", "pooled"]
    pooled = duck.set_index(["method", "seed"]).xs("pooled", level="seed")
    assert pooled.loc["cos-pvnet", "p"] < 0.01 and pooled.loc["cos-pvnet", "diff_lo"] > 0
    assert pooled.loc["pvnet-vc", "diff_lo"] < 0 < pooled.loc["pvnet-vc", "diff_hi"]
    per_seed = duck[(duck["method"] == "pvnet-vc") & (duck["seed"].astype(str) != "pooled")]
    assert (per_seed["mdd"] > pooled.loc["pvnet-vc", "mdd"]).all()  # three seeds detect smaller differences
    assert "detectable difference" in (tmp_path / "out" / "tables" / "lm-proj2d-mcnemar.md").read_text()


def test_two_models_with_the_same_seed_keep_their_model_names(tmp_path) -> None:
    df = seeded_results(1)
    twin = df[df["variant"] == "pvnet"].copy()
    twin["model"] = twin["model"] + "-again"
    write_results(tmp_path / "results.csv", pd.concat([df, twin], ignore_index=True))
    build(read_results(tmp_path / "results.csv"), tmp_path / "out", {"lm": "LINEMOD", "lmo": "LM-O"}, None)
    head = pd.read_csv(tmp_path / "out" / "headline.csv")
    assert any(m.startswith("pvnet@") for m in head["method"])


def test_tables_command_writes_the_headline_file(tmp_path, capsys) -> None:
    from pvbench.cli import main

    write_results(tmp_path / "results.csv", seeded_results(2))
    target = tmp_path / "docs" / "results.csv"
    assert main(["tables", "--results", str(tmp_path / "results.csv"), "--quiet", "--headline", str(target)]) == 0
    assert target.read_bytes() == (tmp_path / "headline.csv").read_bytes()
    assert "headline figures ->" in capsys.readouterr().out


def test_a_method_is_also_paired_with_its_control(tmp_path) -> None:
    df = seeded_results(1)
    control = df[df["variant"] == "pvnet"].copy()
    control["method"] = "pvnet+vc-head"
    control["model"] = [f"pvnet+vc-head-{o}-s0" for o in control["object"]]
    control["proj_pass"] = True  # far better than pvnet-vc's 40%
    df = pd.concat([df.assign(method=df["variant"]), control], ignore_index=True)
    write_results(tmp_path / "results.csv", df)
    build(read_results(tmp_path / "results.csv"), tmp_path / "out", {"lm": "LINEMOD", "lmo": "LM-O"}, None)
    paired = pd.read_csv(tmp_path / "out" / "tables" / "lm-proj2d-mcnemar.csv")
    duck = paired[paired["object"] == "duck"].set_index(["method", "baseline"])
    assert {("pvnet-vc", "pvnet"), ("pvnet-vc", "pvnet+vc-head"), ("pvnet+vc-head", "pvnet")} <= set(duck.index)
    vs_control = duck.loc[("pvnet-vc", "pvnet+vc-head")]
    assert vs_control["diff"] < -30 and vs_control["p"] < 0.01 and vs_control["only_method"] == 0
    md = (tmp_path / "out" / "tables" / "lm-proj2d-mcnemar.md").read_text()
    assert "| pvnet-vc | pvnet+vc-head | duck |" in md
