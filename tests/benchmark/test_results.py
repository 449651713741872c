"""results.csv: format 4 (where a pose's error lies), formats 1 to 3 still read, user-facing errors."""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd
import pytest
from test_tables import fake_results

from pvbench.benchmark.results import (
    FORMAT_2_COLUMNS,
    FORMAT_3_COLUMNS,
    FORMAT_4_COLUMNS,
    FORMAT_5_COLUMNS,
    FORMAT_6_COLUMNS,
    RESULTS_FORMAT,
    parse_vector,
    protocol_references,
    read_results,
    write_results,
)
from pvbench.benchmark.tables import build, write_tables
from pvbench.errors import PvbenchError


def test_write_results_without_a_column_is_a_user_facing_error(tmp_path: Path) -> None:
    with pytest.raises(PvbenchError, match=r"r\.csv: cannot write results without the columns proj_px, reference"):
        write_results(tmp_path / "r.csv", fake_results().drop(columns=["proj_px", "reference"]))


def test_a_format_1_file_reads_with_the_registered_reference_and_tables_the_same(tmp_path: Path) -> None:
    new = fake_results()
    write_results(tmp_path / "new" / "results.csv", new)
    old = new.drop(columns=list(FORMAT_2_COLUMNS + FORMAT_3_COLUMNS + FORMAT_4_COLUMNS + FORMAT_5_COLUMNS
                                + FORMAT_6_COLUMNS)).assign(results_format=1)
    (tmp_path / "old").mkdir()
    old.to_csv(tmp_path / "old" / "results.csv", index=False)
    df = read_results(tmp_path / "old" / "results.csv")
    assert dict(zip(df["protocol"], df["reference"])) == {"lm": "LINEMOD", "lmo": "LM-O"}
    assert (df["R_est"] == "").all() and df["time_s"].isna().all()
    assert (df["pose_accepted"] == df["pose_found"]).all() and (df["method"] == "").all()
    a = write_tables(tmp_path / "old" / "results.csv")
    b = write_tables(tmp_path / "new" / "results.csv")
    assert [p.relative_to(a.out) for p in a.files] == [p.relative_to(b.out) for p in b.files]
    for pa, pb in zip(a.files, b.files):
        if pa.name == "headline.csv":  # a format-1 file knows no training seeds: 0 there, 1 in the new one
            assert pd.read_csv(pa)["seeds"].max() == 0 and pd.read_csv(pb)["seeds"].max() == 1
            continue
        # nor where a pose's error lies, nor where the first crop went: "-" there
        if "-errors." in pa.name or "-diagnostics." in pa.name or pa.name == "index.md":
            assert pa.read_bytes() != pb.read_bytes(), pa
            if pa.suffix == ".md":
                assert pa.read_text().count("| - |") > pb.read_text().count("| - |"), pa
            continue
        assert pa.read_bytes() == pb.read_bytes(), pa


def test_tables_take_the_reference_from_the_rows_not_the_protocol_name(tmp_path: Path) -> None:
    df = fake_results()
    df["protocol"] = df["protocol"].map({"lm": "bop-lm-o", "lmo": "bop-lm"})  # names that mislead
    df["reference"] = df["protocol"].map({"bop-lm-o": "LINEMOD", "bop-lm": ""})
    write_results(tmp_path / "results.csv", df)
    rows = read_results(tmp_path / "results.csv")
    assert protocol_references(rows) == {"bop-lm": None, "bop-lm-o": "LINEMOD"}
    build(rows, tmp_path / "out", protocol_references(rows))
    lmo_named = (tmp_path / "out" / "tables" / "bop-lm-o-proj2d.md").read_text()
    assert "reported: BB8 (robot T.I)" in lmo_named and "real LINEMOD" in lmo_named and "LM-O" not in lmo_named
    assert "reported:" not in (tmp_path / "out" / "tables" / "bop-lm-add.md").read_text()


def test_rows_of_one_protocol_with_two_references_are_refused(tmp_path: Path) -> None:
    df = fake_results()
    df.loc[df.index[:5], "reference"] = "LM-O"
    write_results(tmp_path / "results.csv", df)
    with pytest.raises(PvbenchError, match=r"protocol 'lm' has rows with different reference datasets \(LINEMOD, LM-O\)"):
        write_tables(tmp_path / "results.csv")


def test_protocol_order_is_the_registry_then_by_name() -> None:
    df = pd.DataFrame({"protocol": ["zz", "lmo", "aa", "lm"], "reference": ["", "LM-O", "LINEMOD", "LINEMOD"]})
    assert list(protocol_references(df)) == ["lm", "lmo", "aa", "zz"]


def test_a_format_without_its_columns_and_unknown_formats_are_refused(tmp_path: Path) -> None:
    p = tmp_path / "r.csv"
    assert RESULTS_FORMAT == 6
    fake_results().drop(columns=["time_s"]).to_csv(p, index=False)
    with pytest.raises(PvbenchError, match="results format 6 without the columns time_s"):
        read_results(p)
    fake_results().drop(columns=["pose_accepted"]).to_csv(p, index=False)
    with pytest.raises(PvbenchError, match="results format 6 without the columns pose_accepted"):
        read_results(p)
    fake_results().drop(columns=["depth_err_rel"]).to_csv(p, index=False)
    with pytest.raises(PvbenchError, match="results format 6 without the columns depth_err_rel"):
        read_results(p)
    fake_results().drop(columns=["refinement"]).to_csv(p, index=False)
    with pytest.raises(PvbenchError, match="results format 6 without the columns refinement"):
        read_results(p)
    fake_results().drop(columns=list(FORMAT_5_COLUMNS)).assign(results_format=4).to_csv(p, index=False)
    assert (read_results(p)["refinement"] == "").all()
    fake_results().drop(columns=list(FORMAT_6_COLUMNS)).assign(results_format=5).to_csv(p, index=False)
    assert read_results(p)[list(FORMAT_6_COLUMNS)].isna().all().all()  # older rows: the first crop unknown
    fake_results().drop(columns=["first_crop_scale"]).to_csv(p, index=False)
    with pytest.raises(PvbenchError, match="results format 6 without the columns first_crop_scale"):
        read_results(p)
    fake_results().drop(columns=list(FORMAT_3_COLUMNS + FORMAT_4_COLUMNS + FORMAT_5_COLUMNS)).assign(results_format=2).to_csv(p, index=False)
    assert (read_results(p)["pose_accepted"]).all()
    fake_results().drop(columns=list(FORMAT_4_COLUMNS + FORMAT_5_COLUMNS)).assign(results_format=3).to_csv(p, index=False)
    assert read_results(p)["depth_err_rel"].isna().all()
    fake_results().assign(results_format="x").to_csv(p, index=False)
    with pytest.raises(PvbenchError, match=r"results format \['x'\]"):
        read_results(p)


def test_parse_vector() -> None:
    assert parse_vector("1 2 3", 3, "here").tolist() == [1.0, 2.0, 3.0]
    for bad in ("1 2", "1 2 x", "1 nan 3"):
        with pytest.raises(PvbenchError, match=f"here: '{bad}' is not 3 space-separated finite numbers"):
            parse_vector(bad, 3, "here")


def test_cli_main_leaves_sys_argv_alone(tmp_path: Path, capsys) -> None:
    from pvbench.cli import main

    write_results(tmp_path / "results.csv", fake_results())
    before = list(sys.argv)
    assert main(["tables", "--results", str(tmp_path / "results.csv"), "--quiet"]) == 0
    assert sys.argv == before
    assert "start at" in capsys.readouterr().out
    assert main(["tables", "--results", str(tmp_path / "none.csv")]) == 2
    assert "pvbench tables: error: " in capsys.readouterr().err


def test_several_results_files_table_as_the_one_file_that_holds_them_all(tmp_path: Path) -> None:
    df = fake_results()
    write_results(tmp_path / "all" / "results.csv", df)
    # two parts, as two benchmark parts would keep them: each with the oracle's rows, one compressed
    for name, variants in (("a.csv", ["oracle", "pvnet"]), ("b.csv.gz", ["oracle", "pvnet-vc", "cos-pvnet"])):
        write_results(tmp_path / "parts" / name, df[df["variant"].isin(variants)])
    parts = [tmp_path / "parts" / "a.csv", tmp_path / "parts" / "b.csv.gz"]
    whole = write_tables(tmp_path / "all" / "results.csv", tmp_path / "whole")
    merged = write_tables(parts, tmp_path / "merged")
    assert [p.relative_to(whole.out) for p in whole.files] == [p.relative_to(merged.out) for p in merged.files]
    for a, b in zip(whole.files, merged.files):
        assert a.read_bytes() == b.read_bytes(), a.name


def test_a_compressed_results_file_is_the_same_bytes_for_the_same_rows(tmp_path: Path) -> None:
    import gzip

    df = fake_results()
    write_results(tmp_path / "a.csv.gz", df)
    write_results(tmp_path / "b.csv.gz", df.sample(frac=1.0, random_state=1))  # another row order
    assert (tmp_path / "a.csv.gz").read_bytes() == (tmp_path / "b.csv.gz").read_bytes()
    write_results(tmp_path / "c.csv", df)
    assert gzip.decompress((tmp_path / "a.csv.gz").read_bytes()) == (tmp_path / "c.csv").read_bytes()
    assert read_results(tmp_path / "a.csv.gz").equals(read_results(tmp_path / "c.csv"))


def test_a_row_two_files_measured_differently_is_refused_and_several_files_need_an_out_folder(
        tmp_path: Path) -> None:
    from pvbench.benchmark.results import read_many

    df = fake_results()
    oracle = df[df["variant"] == "oracle"]
    write_results(tmp_path / "a.csv", df)
    later = oracle.copy()
    later["time_s"] = 0.9  # the same targets scored again: another time, the same results
    write_results(tmp_path / "b.csv", later)
    assert len(read_many([tmp_path / "a.csv", tmp_path / "b.csv"])) == len(df)
    changed = oracle.copy()
    changed.loc[changed.index[3], "proj_px"] = 7.5
    write_results(tmp_path / "c.csv", changed)
    row = changed.loc[changed.index[3]]
    with pytest.raises(PvbenchError, match=rf"a\.csv and .*c\.csv both hold the row protocol={row['protocol']}, "
                                           rf"method=oracle, model=oracle-{row['object']}, object={row['object']}, "
                                           rf"im_id={row['im_id']}, gt_id=0, with different results \(proj_px: "):
        read_many([tmp_path / "a.csv", tmp_path / "c.csv"])
    with pytest.raises(PvbenchError, match=r"2 results files: name the folder for their tables \(--out\)"):
        write_tables([tmp_path / "a.csv", tmp_path / "b.csv"])
    with pytest.raises(PvbenchError, match=r"nothing\.csv: results file not found"):
        read_many([tmp_path / "a.csv", tmp_path / "nothing.csv"])


def test_a_compact_file_gives_the_same_headline_figures_in_a_fraction_of_the_bytes(tmp_path: Path) -> None:
    import numpy as np

    df = fake_results()
    rng = np.random.default_rng(3)
    for c in ("add_m", "adds_m", "addss_m", "proj_px", "re_deg", "te_m", "kp_err_px", "time_s", "net_ms"):
        df[c] = df[c] * rng.uniform(0.5, 1.5, len(df))  # numbers with every digit in use
    write_results(tmp_path / "full" / "results.csv.gz", df)
    write_results(tmp_path / "compact" / "results.csv.gz", df, compact=True)
    small = read_results(tmp_path / "compact" / "results.csv.gz")
    assert (small["R_est"] == "").all() and (small["t_est_m"] == "").all()
    assert np.allclose(small["proj_px"], read_results(tmp_path / "full" / "results.csv.gz")["proj_px"], rtol=1e-3)
    assert (tmp_path / "compact" / "results.csv.gz").stat().st_size < 0.6 * (tmp_path / "full" / "results.csv.gz").stat().st_size
    a = write_tables(tmp_path / "full" / "results.csv.gz")
    b = write_tables(tmp_path / "compact" / "results.csv.gz")
    assert (a.out / "headline.csv").read_bytes() == (b.out / "headline.csv").read_bytes()
    # and the two read together: the same rows, kept once
    from pvbench.benchmark.results import read_many

    assert len(read_many([tmp_path / "full" / "results.csv.gz", tmp_path / "compact" / "results.csv.gz"])) == len(df)
