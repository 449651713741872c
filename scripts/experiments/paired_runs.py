"""Compare recipe ablations scored on the same targets: each run's figures, then each against the first.

usage: .venv/bin/python scripts/experiments/paired_runs.py BASE_RESULTS.csv OTHER_RESULTS.csv [...] [--protocols lm,lmo]

Each file is a `pvbench evaluate` results.csv of one model (the rows of its
first model are used) on the same protocols and test sets. Per run and
protocol it prints the 2D-projection and ADD(-S) pass rates, the median
keypoint error and the median (signed and absolute) depth error; per other
run and protocol, the paired differences against the first: McNemar's exact
test on each pass rate (targets only this run passes / only the base run
passes) and Wilcoxon's signed-rank test on the keypoint errors.
"""
import argparse

import pandas as pd
from scipy.stats import wilcoxon

from pvbench.benchmark.tables import mcnemar

KEY = ["scene_id", "im_id", "gt_id"]


def rows(path: str, protocol: str) -> pd.DataFrame:
    d = pd.read_csv(path)
    d = d[(d.model == d.model.iloc[0]) & (d.protocol == protocol)]
    return d.set_index(KEY).sort_index()


def summary(d: pd.DataFrame) -> str:
    de = d["depth_err_rel"].dropna()
    return (f"n={len(d)} 2D {100 * d.proj_pass.mean():5.1f} ADD(-S) {100 * d.add_pass.mean():5.1f} "
            f"keypoints {d.kp_err_px.median():5.2f} px depth {100 * de.median():+6.2f}% |depth| {100 * de.abs().median():5.2f}%")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("base")
    ap.add_argument("others", nargs="+")
    ap.add_argument("--protocols", default="lm,lmo")
    a = ap.parse_args()
    protocols = a.protocols.split(",")
    for path in [a.base, *a.others]:
        for p in protocols:
            d = rows(path, p)
            print(f"{d.model.iloc[0]:28s} {p:12s} {summary(d)}")
    for path in a.others:
        for p in protocols:
            base, other = rows(a.base, p), rows(path, p)
            if not base.index.equals(other.index):
                raise SystemExit(f"{path}: protocol {p} holds other targets than {a.base}")
            name = f"{other.model.iloc[0]} - {base.model.iloc[0]} {p}"
            for metric in ("proj_pass", "add_pass"):
                x, y = base[metric].astype(bool).values, other[metric].astype(bool).values
                gained, lost, pv = mcnemar(y, x)
                print(f"{name} {metric}: {100 * (y.mean() - x.mean()):+.1f} points "
                      f"({gained} gained / {lost} lost), McNemar p = {pv:.3f}")
            diff = (other.kp_err_px - base.kp_err_px).dropna()
            print(f"{name} keypoint error: median paired difference {diff.median():+.2f} px, "
                  f"Wilcoxon p = {wilcoxon(diff).pvalue:.3f}")


if __name__ == "__main__":
    main()
