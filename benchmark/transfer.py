"""The transfer study's table (``scripts/transfer_study.sh``): does training on randomised images carry
over to the robot protocols?

Each training arm (the plain object scene, every randomisation, every randomisation but one) trains one
model of the same variant on the same number of images for the same steps, and is scored on the same
test images of every protocol. The robot protocols are rendered by another engine (MuJoCo) in other
scenes: the stand-in for the real-world gap. Per arm and protocol the table gives the 2D-projection rate
(percent of targets, bootstrap 95% interval), the robot protocols' rates relative to the arm's own `lm`
rate, and the arm's `lm` rate against the baseline arm's on the same targets (McNemar's exact test);
an arm meets the goal when every robot protocol is within 20% (relative) of its `lm` rate and its `lm`
rate is no lower than the baseline's.

    python -m pvbench.benchmark.transfer ROOT plain randomised no-shadows ...   # Markdown to stdout
    python -m pvbench.benchmark.transfer ROOT ARMS... --csv FILE                # and the cells as CSV
    python -m pvbench.benchmark.transfer ROOT randomised no-shadows ... --ablation randomised

``--ablation REFERENCE`` adds the leave-one-out table: for every other arm and protocol, its rate minus
REFERENCE's on the targets both scored (points), the targets it gained and lost, and McNemar's exact p.
An arm that leaves one randomisation out of REFERENCE's set thus shows what that randomisation is worth
(a negative difference: leaving it out costs that many points).

``ROOT/ARM/results/results.csv`` is each arm's ``pvbench evaluate`` output. An arm given as
``NAME=FILE`` reads FILE instead (a results CSV, plain or gzipped, for example the compact rows the
script keeps with ``KEEP=DIR``, or a benchmark part's file), so arms scored in other workspaces or on
other days table together:

    python -m pvbench.benchmark.transfer ROOT plain=docs/runs/cpu-3000/duck-seed0.csv.gz \
        randomised=docs/runs/transfer/randomised-duck.csv.gz --method pvnet:search
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from pvbench.benchmark.results import read_results
from pvbench.benchmark.tables import _seed, bootstrap_mean, mcnemar
from pvbench.errors import PvbenchError

ROBOT = ("robot-land", "robot-surface", "robot-underwater")
ORDER = ("lm", "lmo", "occ-mixed", *ROBOT)
#: a robot protocol meets the goal at this share of the arm's own `lm` rate
WITHIN = 0.8


def load_arms(root: Path, arms: list[str]) -> dict[str, pd.DataFrame]:
    """Each arm's results: ``root/arm/results/results.csv``, or FILE for an arm given as ``NAME=FILE``;
    a missing file, one that is not `pvbench evaluate`'s results (columns, format), an empty name or a
    name given twice is an error naming it."""
    out = {}
    for arm in arms:
        name, sep, file = arm.partition("=")
        if sep and (not name or not file):
            raise PvbenchError(f"arm '{arm}': expected NAME or NAME=FILE")
        if name in out:
            raise PvbenchError(f"arm '{name}' is given twice")
        path = Path(file) if sep else Path(root) / name / "results" / "results.csv"
        if not path.is_file():
            raise PvbenchError(f"{path}: no results for arm '{name}' (run scripts/transfer_study.sh for it first)")
        try:
            df = read_results(path)
        except PvbenchError as exc:
            raise PvbenchError(f"arm '{name}': {exc}") from None
        out[name] = df
    return out


def _passes(df: pd.DataFrame, method: str, protocol: str) -> pd.Series:
    sub = df[(df["method"] == method) & (df["protocol"] == protocol)]
    return sub.set_index(["scene_id", "im_id", "gt_id"])["proj_pass"].astype(bool)


def _protocols(frames) -> list[str]:
    """The protocols of ``frames``: :data:`ORDER`'s first, then any other in name order."""
    found = {p for f in frames for p in f["protocol"].unique()}
    return [p for p in ORDER if p in found] + sorted(found - set(ORDER))


def _paired(df: pd.DataFrame, ref: pd.DataFrame, method: str, protocol: str):
    """``df``'s rate minus ``ref``'s on the targets both scored: (points, passed by ``df`` only, by ``ref``
    only, McNemar's exact p, targets compared), or None where they share no target."""
    a, b = _passes(df, method, protocol), _passes(ref, method, protocol)
    common = a.index.intersection(b.index)
    if not len(common):
        return None
    gained, lost, p = mcnemar(a[common].to_numpy(), b[common].to_numpy())
    return float(100 * (a[common].mean() - b[common].mean())), gained, lost, p, len(common)


def transfer_rows(frames: dict[str, pd.DataFrame], method: str = "pvnet", baseline: str = "plain") -> list[dict]:
    """One row per arm: per protocol the 2D-projection cell, the robot rates relative to `lm`, the `lm`
    difference to ``baseline`` (points, McNemar p on the targets both scored) and the goal's verdict."""
    protocols = _protocols(frames.values())
    base = frames.get(baseline)
    rows = []
    for arm, df in frames.items():
        if not (df["method"] == method).any():
            raise PvbenchError(f"arm '{arm}': no rows of method '{method}' in its results")
        row: dict = {"arm": arm, "cells": {}}
        for protocol in protocols:
            p = _passes(df, method, protocol)
            row["cells"][protocol] = bootstrap_mean([p.to_numpy(float)], seed=_seed("transfer", protocol, method))
        lm = row["cells"].get("lm")
        ratios = {}
        for protocol in ROBOT:
            cell = row["cells"].get(protocol)
            if lm is not None and cell is not None and cell.n and lm.n:
                ratios[protocol] = cell.value / lm.value if lm.value > 0 else float("nan")
        row["ratios"] = ratios
        row["lm_vs_base"] = None
        if base is not None and arm != baseline and lm is not None:
            paired = _paired(df, base, method, "lm")
            if paired is not None:
                row["lm_vs_base"] = (paired[0], paired[3], paired[4])
        robot_ok = bool(ratios) and len(ratios) == len([r for r in ROBOT if r in row["cells"]]) and all(
            r >= WITHIN for r in ratios.values())
        lm_ok = row["lm_vs_base"] is None or bool(row["lm_vs_base"][0] >= 0)
        row["goal"] = bool(robot_ok and lm_ok) if arm != baseline else None
        rows.append(row)
    return rows


def ablation_rows(frames: dict[str, pd.DataFrame], reference: str, method: str = "pvnet") -> list[dict]:
    """Per arm other than ``reference``, per protocol both scored: (the arm's rate minus the reference's in
    points, targets passed by the arm only, by the reference only, McNemar's p, targets compared), paired on
    the targets both arms scored. An unknown ``reference`` is an error naming the arms there are."""
    if reference not in frames:
        raise PvbenchError(f"--ablation '{reference}': not one of the arms given ({', '.join(frames)})")
    ref = frames[reference]
    if not (ref["method"] == method).any():
        raise PvbenchError(f"arm '{reference}': no rows of method '{method}' in its results")
    rows = []
    for arm, df in frames.items():
        if arm == reference:
            continue
        cells = {}
        for protocol in _protocols([ref]):
            paired = _paired(df, ref, method, protocol)
            if paired is not None:
                cells[protocol] = paired
        rows.append({"arm": arm, "reference": reference, "cells": cells})
    return rows


def ablation_markdown(rows: list[dict], reference: str, method: str = "pvnet") -> str:
    protocols = list(dict.fromkeys(p for row in rows for p in row["cells"]))
    head = ["arm", *(f"{p}: points (+gained/-lost, p)" for p in protocols)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        cells = []
        for p in protocols:
            c = row["cells"].get(p)
            cells.append("-" if c is None else f"{c[0]:+.1f} (+{c[1]}/-{c[2]}, p {c[3]:.2g})")
        lines.append("| " + " | ".join([row["arm"], *cells]) + " |")
    lines.append("")
    lines.append(f"Each arm's 2D-projection rate minus the `{reference}` arm's, in points, on the targets both scored "
                 f"(McNemar's exact test); an arm that leaves one randomisation out shows what it is worth: a "
                 f"negative difference is what leaving it out costs. Poses: the `{method}` rows.")
    return "\n".join(lines) + "\n"


def markdown(rows: list[dict], baseline: str = "plain", method: str = "pvnet") -> str:
    protocols = list(rows[0]["cells"]) if rows else []
    head = ["arm", *(f"{p} 2D proj. %" for p in protocols), "robot / lm", f"lm vs {baseline} (points, p)", "goal"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        ratios = " / ".join(f"{row['ratios'][p]:.2f}" if p in row["ratios"] and np.isfinite(row["ratios"][p])
                            else "-" for p in ROBOT if p in row["cells"])
        d = row["lm_vs_base"]
        vs = "-" if d is None else f"{d[0]:+.1f} (p {d[1]:.2g}, {d[2]} targets)"
        goal = "-" if row["goal"] is None else ("met" if row["goal"] else "not met")
        lines.append("| " + " | ".join([row["arm"], *(row["cells"][p].text() for p in protocols), ratios or "-", vs,
                                         goal]) + " |")
    lines.append("")
    lines.append(f"2D projection: reprojection error of the model's points under 5 px; robot / lm: each robot "
                 f"protocol's rate over the arm's own `lm` rate (goal: at least {WITHIN:.1f} on every one, and "
                 f"`lm` no lower than the {baseline} arm's on the same targets); poses: the `{method}` rows of each "
                 f"arm's results.")
    return "\n".join(lines) + "\n"


def to_csv(rows: list[dict], path: Path) -> None:
    out = []
    for row in rows:
        for protocol, cell in row["cells"].items():
            out.append({"arm": row["arm"], "protocol": protocol, "metric": "proj_pass", "value": cell.value,
                        "ci_low": cell.lo, "ci_high": cell.hi, "n": cell.n,
                        "relative_to_lm": row["ratios"].get(protocol, np.nan)})
    pd.DataFrame(out).to_csv(path, index=False, float_format="%.4g")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m pvbench.benchmark.transfer", description=__doc__.split("\n\n")[0])
    p.add_argument("root", type=Path, help="the study's folder (scripts/transfer_study.sh's ROOT)")
    p.add_argument("arms", nargs="+", help="arm names, sub-folders of ROOT, or NAME=FILE (that arm's results CSV)")
    p.add_argument("--method", default="pvnet",
                   help="the results' method whose poses are scored (pvnet: PnP's, the default; pvnet:search: "
                        "the rotation search's)")
    p.add_argument("--baseline", default="plain",
                   help="the arm whose `lm` rate the others must not fall below (plain)")
    p.add_argument("--ablation", metavar="REFERENCE",
                   help="also the leave-one-out table: every other arm against this one, per protocol")
    p.add_argument("--csv", type=Path, help="also write the cells as CSV")
    args = p.parse_args(argv)
    try:
        frames = load_arms(args.root, args.arms)
        rows = transfer_rows(frames, args.method, args.baseline)
        ablation = ablation_rows(frames, args.ablation, args.method) if args.ablation else None
    except PvbenchError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    sys.stdout.write(markdown(rows, args.baseline, args.method))
    if ablation is not None:
        sys.stdout.write("\n" + ablation_markdown(ablation, args.ablation, args.method))
    if args.csv:
        to_csv(rows, args.csv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
