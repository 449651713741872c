"""`pvbench tables`: structure, determinism, bad input."""

from __future__ import annotations

import hashlib

import numpy as np
import pandas as pd
import pytest

from pvbench.benchmark.results import COLUMNS, read_results, write_results
from pvbench.benchmark.tables import bootstrap_mean, build, mcnemar
from pvbench.errors import PvbenchError

from helpers import fake_results


def test_tables_structure_and_byte_identical(tmp_path):
    path = tmp_path / "results.csv"
    write_results(path, fake_results())
    df = read_results(path)
    refs = {"lm": "LINEMOD", "lmo": "LM-O"}
    a = build(df, tmp_path / "a", refs, None)
    b = build(read_results(path), tmp_path / "b", refs, None)
    assert [p.relative_to(tmp_path / "a") for p in a] == [p.relative_to(tmp_path / "b") for p in b]
    for pa, pb in zip(a, b):
        assert hashlib.sha256(pa.read_bytes()).digest() == hashlib.sha256(pb.read_bytes()).digest(), pa
    md = (tmp_path / "a" / "tables" / "lmo-add.md").read_text()
    for token in ("oracle (measured)", "pvnet (measured)", "pvnet-vc (measured)", "cos-pvnet (measured)", "| cat |", "| duck |", "| mean |",
                  "reported: PVNet (robot T.IV)", "reported: OURS=pvnet-vc (robot T.IV)", "reported: CoS-PVNet (CoS T.4)", "real LM-O"):
        assert token in md, token
    assert "100.0 [100.0, 100.0]" in md  # the oracle
    lm2d = (tmp_path / "a" / "tables" / "lm-proj2d.md").read_text()
    assert "reported: BB8 (robot T.I)" in lm2d and "98.12" in lm2d  # duck, OURS, Table I
    for f in ("lm-add-mcnemar.md", "lmo-errors.md", "lmo-occlusion.md", "lmo-auc.md", "speed.md", "lmo-add.tex", "lmo-add.csv"):
        assert (tmp_path / "a" / "tables" / f).is_file(), f
    assert (tmp_path / "a" / "figures" / "lmo-occlusion.png").stat().st_size > 1000
    assert "## Protocol `lmo`" in (tmp_path / "a" / "index.md").read_text()


def test_bootstrap_and_mcnemar():
    c = bootstrap_mean([np.ones(10)], 0)
    assert (c.value, c.lo, c.hi) == (100.0, 100.0, 100.0)
    c = bootstrap_mean([np.r_[np.ones(50), np.zeros(50)]], 0)
    assert c.value == 50.0 and 38 < c.lo < 45 and 55 < c.hi < 62
    a = np.r_[np.ones(20, bool), np.zeros(5, bool)]
    b = np.zeros(25, bool)
    n10, n01, p = mcnemar(a, b)
    assert (n10, n01) == (20, 0) and p < 1e-5
    assert mcnemar(a, a)[2] == 1.0


def test_bad_results_files(tmp_path):
    with pytest.raises(PvbenchError, match="not found"):
        read_results(tmp_path / "none.csv")
    df = fake_results()
    p = tmp_path / "r.csv"
    df.drop(columns=["proj_px"]).to_csv(p, index=False)
    with pytest.raises(PvbenchError, match="missing columns proj_px"):
        read_results(p)
    df2 = df.copy()
    df2["results_format"] = 99
    df2["pvbench_version"] = "9.9"
    df2.to_csv(p, index=False)
    with pytest.raises(PvbenchError, match=r"results format \[99\] \(pvbench 9.9\)"):
        read_results(p)
    assert set(COLUMNS) <= set(df.columns)


def test_diagnostics_table_medians_and_paired_test():
    """Keypoint errors planted per method: medians, missing keypoints as inf, and the paired test's sign."""
    from pvbench.benchmark.tables import _method_column, diagnostics_table

    df = fake_results()
    lmo = df["protocol"] == "lmo"
    n = int((lmo & (df["variant"] == "pvnet")).sum())
    ramp = np.linspace(10.0, 30.0, n)  # pvnet: median 20 px
    df.loc[lmo & (df["variant"] == "pvnet"), "kp_err_px"] = ramp
    df.loc[lmo & (df["variant"] == "pvnet-vc"), "kp_err_px"] = ramp - 4.0  # 4 px closer on every target
    cos = lmo & (df["variant"] == "cos-pvnet")
    df.loc[cos, "kp_err_px"] = np.where(np.arange(n) % 4 == 0, np.nan, ramp)  # a quarter without keypoints
    df.loc[cos, "mask_iou"] = 0.25
    table = diagnostics_table(_method_column(df), "lmo")
    rows = {r[0]: r for r in table.rows}
    assert rows["pvnet"][4].startswith("20.0 [")
    assert rows["pvnet-vc"][4].startswith("16.0 [") and rows["pvnet-vc"][5] == f"-4.0 (n={n})"
    assert float(rows["pvnet-vc"][6]) < 1e-6  # every pair 4 px closer
    assert rows["cos-pvnet"][3].startswith("0.25 [0.25, 0.25]")
    rec = {r["method"]: r for r in table.long}
    assert rec["cos-pvnet"]["kp_median"] > 20.0  # the missing quarter counts as infinitely far
    assert rec["cos-pvnet"]["kp_change_vs_pvnet"] == 0.0 or np.isnan(rec["cos-pvnet"]["kp_change_vs_pvnet"])
    assert rows["oracle"][5] == "-" and rows["pvnet"][6] == "-"
    # the first crop: centred on the target for a quarter of pvnet's, off it (or not found) elsewhere; its size
    # is not part of the test
    mine = lmo & (df["variant"] == "pvnet")
    df.loc[mine, "first_crop_off"] = np.where(np.arange(n) % 4 == 0, 0.1, 0.6)
    df.loc[lmo & (df["variant"] == "pvnet-vc"), "first_crop_scale"] = np.where(np.arange(n) % 2 == 0, 1.1, 6.0)
    df.loc[lmo & (df["variant"] == "pvnet-vc"), "first_crop_off"] = np.where(np.arange(n) % 2 == 0, 0.1, 0.3)
    df.loc[cos, "first_crop_off"] = np.where(np.arange(n) % 4 == 0, np.nan, 0.1)  # no first crop: a miss
    rows = {r[0]: r for r in diagnostics_table(_method_column(df), "lmo").rows}
    assert rows["pvnet"][7] == f"{100 * np.mean(np.arange(n) % 4 == 0):.0f}"
    assert rows["pvnet-vc"][7] == "50" and rows["cos-pvnet"][7] == f"{100 * np.mean(np.arange(n) % 4 != 0):.0f}"
    assert rows["oracle"][7] == "-"
    old = df.assign(results_format=5)  # older rows: not known
    assert {r[0]: r for r in diagnostics_table(_method_column(old), "lmo").rows}["pvnet"][7] == "-"


def test_errors_table_splits_add_into_rotation_and_translation():
    """Planted errors: a method that fails only on depth passes with the true translation, not with the true rotation."""
    from pvbench.benchmark.tables import _method_column, errors_table

    df = fake_results()
    lm = df["protocol"] == "lm"
    n = int((lm & (df["variant"] == "pvnet")).sum())
    pv = lm & (df["variant"] == "pvnet")
    # pvnet: every rotation good (1 mm alone), every depth 5% too far (3.5 cm at 0.7 m, over 0.1 d = 1 cm)
    df.loc[pv, ["addss_true_t_m", "addss_true_r_m", "depth_err_rel", "add_pass"]] = [0.001, 0.035, 0.05, False]
    vc = lm & (df["variant"] == "pvnet-vc")
    # pvnet-vc: half without a pose, the others with depth errors -1% .. +1% and a good pose
    df.loc[vc, "pose_found"] = np.arange(n) % 2 == 0
    df.loc[vc, ["addss_true_t_m", "addss_true_r_m", "add_pass"]] = [0.001, 0.002, True]
    df.loc[vc, "add_pass"] = df.loc[vc, "pose_found"]
    df.loc[vc, "depth_err_rel"] = np.where(np.arange(n) % 2 == 0, np.linspace(-0.01, 0.01, n), np.nan)
    table = errors_table(_method_column(df), "lm")
    rows = {r[0]: r for r in table.rows}
    assert rows["pvnet"][2:5] == ["0.0", "100.0", "0.0"]
    assert rows["pvnet"][5] == "+5.00 [+5.00, +5.00]" and rows["pvnet"][6] == "5.00 [5.00, 5.00]"
    assert rows["pvnet-vc"][2:5] == ["50.0", "50.0", "50.0"]  # a target without a pose fails every test
    rec = {r["method"]: r for r in table.long}
    assert abs(rec["pvnet-vc"]["depth"]) < 0.05 and 0.4 < rec["pvnet-vc"]["abs_depth"] < 0.6
    # an older results file has no such columns: "-", not zeros
    old = fake_results().assign(results_format=3)
    old[["depth_err_rel", "addss_true_t_m", "addss_true_r_m"]] = np.nan
    rows = {r[0]: r for r in errors_table(_method_column(old), "lm").rows}
    assert rows["pvnet"][3:] == ["-", "-", "-", "-"]


def test_a_model_departing_from_its_papers_gets_a_footnote(tmp_path):
    df = fake_results()
    note = "paper profile without ImageNet weights: the encoder starts from scratch"
    df.loc[df["variant"] == "pvnet", "model_notes"] = note
    write_results(tmp_path / "results.csv", df)
    build(read_results(tmp_path / "results.csv"), tmp_path / "out", {"lm": "LINEMOD", "lmo": "LM-O"}, None)
    for key in ("proj2d", "add", "cm5deg"):
        md = (tmp_path / "out" / "tables" / f"lm-{key}.md").read_text()
        assert f"_pvnet: {note}._" in md
        assert "cos-pvnet: paper" not in md


def test_a_refined_method_gets_a_footnote_with_how_often_the_fit_was_kept(tmp_path):
    df = fake_results()
    refined = df[df["variant"] == "pvnet"].assign(method="pvnet:contour", refinement="contour")
    refined.loc[refined.index[::4], "refinement"] = "contour: kept PnP (only 10% of the outline fits the mask)"
    write_results(tmp_path / "results.csv", pd.concat([df, refined], ignore_index=True))
    build(read_results(tmp_path / "results.csv"), tmp_path / "out", {"lm": "LINEMOD", "lmo": "LM-O"}, None)
    md = (tmp_path / "out" / "tables" / "lm-add.md").read_text()
    assert "pvnet:contour (measured)" in md
    assert "_pvnet:contour: PnP's rotation, and the translation fitted to the outline of the predicted mask " \
           "(the contour fit, kept for 75% of the targets with a pose" in md
    assert "_pvnet: PnP's rotation" not in md and "_cos-pvnet: PnP's" not in md


def test_a_joint_fit_footnote_says_how_often_each_pose_was_used(tmp_path):
    df = fake_results()
    joint = df[df["variant"] == "pvnet"].assign(method="pvnet:joint", refinement="joint")
    joint.loc[joint.index[::4], "refinement"] = "joint: kept the contour fit (the rotation moved 12.0 deg from PnP's)"
    joint.loc[joint.index[1::4], "refinement"] = "joint: kept PnP (the contour fit at PnP's rotation was refused (x))"
    write_results(tmp_path / "results.csv", pd.concat([df, joint], ignore_index=True))
    build(read_results(tmp_path / "results.csv"), tmp_path / "out", {"lm": "LINEMOD", "lmo": "LM-O"}, None)
    md = (tmp_path / "out" / "tables" / "lm-add.md").read_text()
    assert "_pvnet:joint: rotation and translation fitted to the voted keypoints and the outline of the predicted " \
           "mask together (the joint fit, kept for 50% of the targets with a pose; the contour fit at PnP's rotation " \
           "for 25%, PnP's pose for the others)" in md
    assert "the contour fit, kept for" not in md


def test_headline_csv_has_every_measured_cell_with_its_interval_and_seeds(tmp_path):
    df = fake_results()
    write_results(tmp_path / "results.csv", df)
    build(read_results(tmp_path / "results.csv"), tmp_path / "out", {"lm": "LINEMOD", "lmo": "LM-O"}, None)
    head = pd.read_csv(tmp_path / "out" / "headline.csv")
    assert list(head.columns) == ["protocol", "object", "method", "metric", "value", "ci_low", "ci_high", "targets", "seeds"]
    # 2 protocols x 3 objects (cat, duck, mean) x 4 methods x 3 metrics
    assert len(head) == 2 * 3 * 4 * 3
    assert set(head["metric"]) == {"proj2d", "add", "cm5deg"} and "reported" not in " ".join(head["method"])
    assert (head["ci_low"] <= head["value"]).all() and (head["value"] <= head["ci_high"]).all()
    oracle = head[head["method"] == "oracle"]
    assert (oracle["value"] == 100.0).all() and (oracle["seeds"] == 0).all()
    assert (head.loc[head["method"] == "pvnet", "seeds"] == 1).all()
    cat_add = head[(head["protocol"] == "lmo") & (head["object"] == "cat") & (head["method"] == "pvnet-vc")
                   & (head["metric"] == "add")]
    md = (tmp_path / "out" / "tables" / "lmo-add.md").read_text()
    assert f"{cat_add['value'].item():.1f} [{cat_add['ci_low'].item():.1f}, {cat_add['ci_high'].item():.1f}]" in md


def test_model_notes_split_at_semicolons_outside_brackets():
    from pvbench.benchmark.tables import split_notes

    assert split_notes("cpu profile: 6,000 steps (the same budget; fewer steps per second); no ImageNet weights") == [
        "cpu profile: 6,000 steps (the same budget; fewer steps per second)", "no ImageNet weights"]
    assert split_notes("") == [] and split_notes("nan") == []


def test_paired_tests_compare_networks_within_one_refinement_stage():
    # PnP rows and ':search' rows of pvnet, pvnet-vc and its control: each network is compared with pvnet (and
    # pvnet-vc with its control) under the same pose refinement, never a searched pose with PnP's
    from pvbench.benchmark.tables import paired_table

    base = fake_results()
    base = base[base["variant"].isin(["pvnet", "pvnet-vc"])]
    control = base[base["variant"] == "pvnet"].assign(method="pvnet+vc-head", model=lambda d: d["model"] + "+h")
    df = pd.concat([base, control])
    df = pd.concat([df, df.assign(method=df["method"] + ":search", refinement="search")], ignore_index=True)
    table = paired_table(df, "lm", ("add_pass", "ADD(-S)", "add"))
    pairs = sorted({(r["method"], r["baseline"]) for r in table.long})
    assert pairs == sorted([
        ("pvnet-vc", "pvnet"), ("pvnet+vc-head", "pvnet"), ("pvnet-vc", "pvnet+vc-head"),
        ("pvnet-vc:search", "pvnet:search"), ("pvnet+vc-head:search", "pvnet:search"),
        ("pvnet-vc:search", "pvnet+vc-head:search")])
    # the control is pvnet's own rows under another label: no target differs
    same = [r for r in table.long if r["method"].startswith("pvnet+vc-head")]
    assert same and all(r["only_method"] == 0 == r["only_baseline"] for r in same)


def test_refined_rows_follow_their_network_and_a_model_note_is_said_once(tmp_path):
    df = fake_results()
    note = "cpu profile: 2,400 steps, where its other variants train 3,000"
    df.loc[df["variant"] == "cos-pvnet", "model_notes"] = note
    staged = [df]
    for stage in ("search", "joint"):  # written out of order: the tables order the stages
        for v in ("pvnet", "cos-pvnet"):
            staged.append(df[df["variant"] == v].assign(method=f"{v}:{stage}", refinement=stage))
    plain = df[df["variant"] == "cos-pvnet"].assign(method="cos-pvnet/plain")
    write_results(tmp_path / "results.csv", pd.concat([*staged, plain], ignore_index=True))
    build(read_results(tmp_path / "results.csv"), tmp_path / "out", {"lm": "LINEMOD", "lmo": "LM-O"}, None)
    md = (tmp_path / "out" / "tables" / "lm-add.md").read_text()
    header = md.splitlines()[2]
    columns = [c.strip().removesuffix(" (measured)") for c in header.split("|")[2:] if "(measured)" in c]
    assert columns == ["oracle", "pvnet", "pvnet:joint", "pvnet:search", "pvnet-vc", "cos-pvnet", "cos-pvnet:joint",
                       "cos-pvnet:search", "cos-pvnet/plain"]
    assert md.count(note) == 1
    assert f"_cos-pvnet and cos-pvnet/plain (and their refined rows): {note}._" in md


def test_figures_show_each_network_at_its_last_stage_and_bins_count_targets_once(tmp_path):
    from pvbench.benchmark.figures import final_stages
    from pvbench.benchmark.tables import occlusion_table

    labels = ["oracle", "pvnet", "pvnet:contour", "pvnet:joint", "pvnet:search", "pvnet-vc/plain", "pvnet-vc/plain:joint",
              "cos-pvnet", "pvnet:search@other-folder", "pvnet:full", "pvnet:full:contour", "pvnet:first-verified:joint"]
    assert final_stages(labels) == ["oracle", "pvnet:search", "pvnet-vc/plain:joint", "cos-pvnet",
                                    "pvnet:search@other-folder", "pvnet:full:contour", "pvnet:first-verified:joint"]
    # three training seeds of each method on the same targets, the oracle once: each target counted once
    df = fake_results()
    # a target's occlusion is the scene's, the same for every method (the fake draws it per row)
    key = ["protocol", "object", "scene_id", "im_id", "gt_id"]
    occ = df[df["method"] == "oracle"].set_index(key)["occlusion"]
    df["occlusion"] = occ.reindex(pd.MultiIndex.from_frame(df[key])).to_numpy()
    seeded = pd.concat([df[df["method"] != "oracle"].assign(train_seed=s) for s in (0, 1, 2)] + [df[df["method"] == "oracle"]],
                       ignore_index=True)
    table, data = occlusion_table(seeded, "lmo")
    sub = df[(df["protocol"] == "lmo") & (df["method"] == "oracle")]
    assert sum(int(r[-1]) for r in table.rows) == len(sub)
    assert set(data["targets"]) <= {int(r[-1]) for r in table.rows}
    write_results(tmp_path / "results.csv", seeded)
    build(read_results(tmp_path / "results.csv"), tmp_path / "out", {"lm": "LINEMOD", "lmo": "LM-O"}, None)
    assert (tmp_path / "out" / "figures" / "lmo-occlusion.png").stat().st_size > 1000
