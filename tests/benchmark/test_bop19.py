"""BOP19 results CSVs: names, fields, units and one time per image (see pvbench.benchmark.bop19)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
from helpers import BOP19_HEADER, parse_bop19
from test_tables import fake_results

from pvbench.benchmark.bop19 import (
    HEADER,
    ORACLE_METHOD,
    bop19_files,
    bop_scene_id,
    dataset_name,
    method_name,
    write_bop19,
)

#: BOP's file-name rule: METHOD (no underscore) _ DATASET (no - or _) - SPLIT [- SPLIT_TYPE] .csv
NAME = re.compile(r"^(?P<method>[^_\s]+)_(?P<dataset>[a-z0-9]+)-(?P<split>[a-z0-9]+)(-[a-z0-9]+)?\.csv$")


def _posed(seed: int = 0) -> pd.DataFrame:
    """fake_results with real rotations, translations in metres and a time per image."""
    from scipy.spatial.transform import Rotation

    df = fake_results(seed)
    rng = np.random.default_rng(seed)
    Rs = Rotation.random(len(df), random_state=seed).as_matrix()
    df["R_est"] = [" ".join(f"{v:.12g}" for v in R.ravel()) for R in Rs]
    df["t_est_m"] = [" ".join(f"{v:.12g}" for v in t) for t in rng.uniform([-0.1, -0.1, 0.5], [0.1, 0.1, 1.0], (len(df), 3))]
    df["pose_found"] = rng.random(len(df)) < 0.8
    df.loc[~df["pose_found"], ["R_est", "t_est_m"]] = ""
    df["time_s"] = 0.05
    return df


def test_files_follow_the_format(tmp_path: Path) -> None:
    assert HEADER == BOP19_HEADER
    df = _posed()
    written = write_bop19(df, tmp_path)
    names = sorted(p.name for p in written)
    assert names == sorted(f"{m}_{d}-test.csv" for m in ("pvbench-pvnet", "pvbench-pvnet-vc", "pvbench-cos-pvnet", ORACLE_METHOD)
                           for d in ("pvbenchlm", "pvbenchlmo"))
    assert all(p.parent == tmp_path / "bop19" for p in written)
    for path in written:
        m = NAME.match(path.name)
        assert m and "_" not in m["method"], path.name
        got = parse_bop19(path)
        variant = {"pvbench-pvnet": "pvnet", "pvbench-pvnet-vc": "pvnet-vc", "pvbench-cos-pvnet": "cos-pvnet",
                   ORACLE_METHOD: "oracle"}[m["method"]]
        protocol = m["dataset"].removeprefix("pvbench")
        rows = df[(df["variant"] == variant) & (df["protocol"] == protocol) & df["pose_found"]]
        assert len(got) == len(rows)
        want = rows.assign(scene_id=1000 * rows["obj_id"] + rows["scene_id"])
        merged = got.merge(want, on=["scene_id", "im_id", "obj_id"], validate="one_to_one")
        for t_mm, t_m in zip(merged["t_mm"], merged["t_est_m"]):
            np.testing.assert_allclose(t_mm, 1000 * np.array([float(v) for v in t_m.split()]), rtol=1e-9)
        assert (merged["time"] == 0.05).all() and (merged["score"] == 1).all()


def test_one_time_per_image_networks_once_per_model_oracle_per_target() -> None:
    base = _posed().query("protocol == 'lmo' and im_id < 2").copy()
    base["protocol"] = "bop-x"  # real BOP data: the images' own scene ids, duck and cat in the same images
    base["reference"] = "LM-O"
    base["pose_found"] = True
    base.loc[base["pose_found"], "R_est"] = "1 0 0 0 1 0 0 0 1"
    base.loc[base["pose_found"], "t_est_m"] = "0 0 0.7"
    # one multi-object pvnet model (evaluated once per object: the same pass twice) ...
    base.loc[base["variant"] == "pvnet", "model"] = "pvnet-duck+cat"
    base.loc[base["variant"] == "pvnet", "time_s"] = np.where(base.loc[base["variant"] == "pvnet", "object"] == "duck", 0.1, 0.3)
    # ... two single-object cos-pvnet models (their times add up) and the oracle (per target: adds up)
    base.loc[base["variant"] == "cos-pvnet", "time_s"] = np.where(base.loc[base["variant"] == "cos-pvnet", "object"] == "duck", 0.1, 0.2)
    base.loc[base["variant"] == "oracle", "time_s"] = 0.01
    base.loc[(base["variant"] == "pvnet-vc") & (base["im_id"] == 1), "time_s"] = np.nan
    files = bop19_files(base)
    assert set(files) == {f"{m}_lmo-test.csv" for m in ("pvbench-pvnet", "pvbench-pvnet-vc", "pvbench-cos-pvnet", ORACLE_METHOD)}

    def times(method: str) -> dict[int, float]:
        lines = [ln.split(",") for ln in files[f"{method}_lmo-test.csv"].splitlines()[1:]]
        assert {ln[0] for ln in lines} == {"0"}  # real data: its own scene id
        return {int(ln[1]): float(ln[6]) for ln in lines}

    assert times("pvbench-pvnet") == {0: 0.2, 1: 0.2}
    assert times("pvbench-cos-pvnet") == {0: 0.3, 1: 0.3}
    assert times(ORACLE_METHOD) == {0: 0.02, 1: 0.02}
    assert times("pvbench-pvnet-vc") == {0: 0.1, 1: -1.0}  # two single-object models: 0.05 + 0.05


def test_names() -> None:
    assert method_name("oracle") == ORACLE_METHOD == "pvbench-oracle-gtfield"
    assert method_name("pvnet", "my_model") == "pvbench-my-model"
    assert dataset_name("robot-land", None) == "pvbenchrobotland"
    assert dataset_name("occ-mixed", "LM-O") == "pvbenchoccmixed"
    assert dataset_name("bop-lm-o", "LINEMOD") == "lm"
    assert dataset_name("bop-x", "LM-O") == "lmo"
    assert dataset_name("bop-t_less", None) == "tless"
    assert bop_scene_id("lm", 9, 0) == 9000 and bop_scene_id("bop-lmo", 9, 2) == 2


def test_several_models_of_one_variant_per_object_get_a_file_each() -> None:
    df = _posed().query("protocol == 'lm'")
    twin = df[df["variant"] == "pvnet"].assign(model=lambda d: d["model"] + "-b")
    files = bop19_files(pd.concat([df, twin], ignore_index=True))
    assert "pvbench-pvnet-cat_pvbenchlm-test.csv" in files and "pvbench-pvnet-cat-b_pvbenchlm-test.csv" in files
    assert "pvbench-pvnet_pvbenchlm-test.csv" not in files and "pvbench-cos-pvnet_pvbenchlm-test.csv" in files


def test_the_folder_mirrors_the_results(tmp_path: Path) -> None:
    df = _posed()
    write_bop19(df, tmp_path)
    (tmp_path / "bop19" / "mine.csv").write_text("kept\n")
    lm_only = df[df["protocol"] == "lm"]
    written = write_bop19(lm_only, tmp_path)
    assert sorted(p.name for p in (tmp_path / "bop19").iterdir()) == sorted([p.name for p in written] + ["mine.csv"])
    assert all("pvbenchlm-" in p.name for p in written)
