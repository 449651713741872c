"""``pvbench tables``: paper-style comparison tables from a results file.

For every protocol and metric (in the papers' order: 2D projection, then
ADD(-S), then 5 cm 5 deg): objects as rows plus a mean row, methods as columns
(the oracle first, then ``pvnet``, ``pvnet-vc``, ``cos-pvnet``), each measured
figure with a 95% bootstrap confidence interval (2,000 resamples of the
targets, percentile interval; the mean row resamples within each object). The
reported numbers of both papers (``assets/reported.json``) follow as reference
columns, marked as reported on the real LINEMOD / Occlusion-LINEMOD dataset
that the protocol mirrors; they are never averaged with measured figures.

Also: McNemar's exact test of each variant against ``pvnet`` on the same
targets; accuracy against occlusion (binned) as a table and a plot;
ADD(-S) accuracy-threshold curves and their AUC; a speed table in the form of
the second paper's Table 5 (accuracy and frames per second, with the device);
a grid of qualitative overlays when ``pvbench evaluate`` saved them.

Outputs Markdown, CSV and LaTeX plus PNG figures in one folder with an
``index.md``. The same results file always gives byte-identical files.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pvbench.benchmark.metrics import accuracy_curve
from pvbench.benchmark.seeds import PairedDifference, outcome_matrix, paired_difference, seed_bootstrap
from pvbench.dataset.atomic import atomic_write_text
from pvbench.errors import PvbenchError
from pvbench.objects import LINEMOD_IDS
from pvbench.benchmark.figures import methods_in_order, overlay_folders, overlay_grid, plot_curves, plot_occlusion

METRICS: list[tuple[str, str, str]] = [
    ("proj_pass", "2D projection (< 5 px)", "proj2d"),
    ("add_pass", "ADD(-S) (< 0.1 d)", "add"),
    ("cm5deg_pass", "5 cm 5 deg", "cm5deg"),
]
OCCLUSION_BINS = [0.0, 0.1, 0.3, 0.5, 0.7, 1.0001]
BOOTSTRAP = 2000


@dataclass
class Cell:
    value: float  # percent
    lo: float
    hi: float
    n: int

    def text(self) -> str:
        if self.n == 0:
            return "-"
        return f"{self.value:.1f} [{self.lo:.1f}, {self.hi:.1f}]"


def _seed(*parts) -> int:
    return zlib.crc32("|".join(map(str, parts)).encode())


def bootstrap_mean(groups: list[np.ndarray], seed: int, n_boot: int = BOOTSTRAP) -> Cell:
    """Mean of the per-group means of 0/1 arrays, with a percentile 95% CI (percent)."""
    groups = [np.asarray(g, dtype=np.float64) for g in groups if len(g)]
    if not groups:
        return Cell(float("nan"), float("nan"), float("nan"), 0)
    rng = np.random.default_rng(seed)
    value = np.mean([g.mean() for g in groups])
    boots = np.zeros(n_boot)
    for g in groups:
        idx = rng.integers(0, len(g), size=(n_boot, len(g)))
        boots += g[idx].mean(axis=1)
    boots /= len(groups)
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return Cell(100 * value, 100 * lo, 100 * hi, int(sum(len(g) for g in groups)))


def mcnemar(a: np.ndarray, b: np.ndarray) -> tuple[int, int, float]:
    """Exact McNemar test of paired 0/1 outcomes: (a only, b only, two-sided p)."""
    from scipy.stats import binom

    a, b = np.asarray(a, bool), np.asarray(b, bool)
    n10, n01 = int((a & ~b).sum()), int((~a & b).sum())
    n = n10 + n01
    p = 1.0 if n == 0 else float(min(1.0, 2 * binom.cdf(min(n10, n01), n, 0.5)))
    return n10, n01, p


def method_order() -> list[str]:
    """The oracle, then the registered variants in registration order."""
    from pvbench.pvnet.registry import VARIANTS

    return ["oracle", *VARIANTS.names()]


def _methods(df: pd.DataFrame) -> list[str]:
    return methods_in_order(df)


def _objects(df: pd.DataFrame) -> list[str]:
    return sorted(df["object"].unique(), key=lambda n: (LINEMOD_IDS.get(n, 10_000), n))


def _method_column(df: pd.DataFrame) -> pd.DataFrame:
    """``method``: the label evaluate wrote (the variant, ``variant/filter``,
    ``variant+strategy``), or for older rows the variant; the model folder
    joins it when one label has several models per object *and training
    seed* (models that differ only by seed pool under one label)."""
    df = df.copy()
    given = df["method"].astype(str) if "method" in df.columns else pd.Series("", index=df.index)
    label = given.where(given != "", df["variant"])
    seed = df["train_seed"].fillna(-1) if "train_seed" in df.columns else pd.Series(-1, index=df.index)
    several = df.assign(_label=label, _seed=seed).groupby(["_label", "object", "protocol", "_seed"])["model"].nunique().max() > 1
    if several:
        legacy = given == ""
        label = label.where(~legacy, df["model"])
        label = label.where(legacy, label + "@" + df["model"])
    df["method"] = label
    df.loc[df["variant"] == "oracle", "method"] = "oracle"
    return df


def load_reported(path: Path | None = None) -> dict:
    from pvbench.assets import ASSETS_DIR

    return json.loads((path or ASSETS_DIR / "reported.json").read_text())


def reference_columns(reported: dict, dataset: str | None, metric_key: str, objects: list[str]) -> list[tuple[str, dict]]:
    """``[(column title, {object: value})]`` of reported numbers for this dataset and metric."""
    if dataset is None:
        return []
    cols = []
    variant_of = reported.get("variant_of_method", {})
    for t in reported["tables"]:
        if t["dataset"] != dataset or t["metric"] != metric_key:
            continue
        for j, method in enumerate(t["methods"]):
            values = {o: t["rows"][o][j] for o in objects if o in t["rows"]}
            if not values:
                continue
            alias = f"={variant_of[method]}" if method in variant_of and variant_of[method] != method.lower() else ""
            paper = "robot" if t["paper"] == "robot" else "CoS"
            cols.append((f"{method}{alias} ({paper} T.{t['table']})", values))
    return cols


# --- building the tables ---------------------------------------------------------


@dataclass
class Table:
    key: str
    title: str
    header: list[str]
    rows: list[list[str]]
    notes: list[str]
    long: list[dict]

    def markdown(self) -> str:
        out = [f"### {self.title}", ""]
        out.append("| " + " | ".join(self.header) + " |")
        out.append("|" + "|".join("---" for _ in self.header) + "|")
        out += ["| " + " | ".join(r) + " |" for r in self.rows]
        out += [""] + [f"_{n}_" for n in self.notes] + [""]
        return "\n".join(out)

    def latex(self) -> str:
        esc = lambda s: s.replace("_", r"\_").replace("%", r"\%").replace("#", r"\#")
        cols = "l" + "c" * (len(self.header) - 1)
        lines = [r"\begin{table}[t]", r"\centering", f"\\caption{{{esc(self.title)}}}", f"\\begin{{tabular}}{{{cols}}}", r"\hline"]
        lines.append(" & ".join(esc(h) for h in self.header) + r" \\ \hline")
        lines += [" & ".join(esc(c) for c in r) + r" \\" for r in self.rows]
        lines += [r"\hline", r"\end{tabular}", r"\end{table}", ""]
        return "\n".join(lines)

    def csv(self) -> str:
        return pd.DataFrame(self.long).to_csv(index=False, float_format="%.4f")


def accuracy_table(df: pd.DataFrame, protocol: str, ref_dataset: str | None, metric: tuple[str, str, str], reported: dict) -> Table:
    col, label, key = metric
    sub = df[df["protocol"] == protocol]
    methods, objects = _methods(sub), _objects(sub)
    refs = reference_columns(reported, ref_dataset, key, objects)
    header = ["object"] + [f"{m} (measured)" for m in methods] + [f"reported: {t}" for t, _ in refs]
    rows, long = [], []
    for obj in objects + ["mean"]:
        row = [obj]
        for m in methods:
            s = sub[sub["method"] == m]
            cell, sd, k = _accuracy_cell(s, col, objects if obj == "mean" else [obj], _seed(protocol, key, m, obj))
            row.append(cell.text() + (f" sd {sd:.1f}" if k > 1 and np.isfinite(sd) else ""))
            long.append({"protocol": protocol, "metric": key, "object": obj, "method": m, "kind": "measured",
                         "value": cell.value, "ci_lo": cell.lo, "ci_hi": cell.hi, "n": cell.n, "source": "pvbench",
                         "seeds": k, "seed_sd": sd})
        for title, values in refs:
            v = values.get(obj) if obj != "mean" else None
            row.append("-" if v is None else f"{v:.2f}")
            if v is not None:
                long.append({"protocol": protocol, "metric": key, "object": obj, "method": title, "kind": "reported",
                             "value": v, "ci_lo": np.nan, "ci_hi": np.nan, "n": np.nan, "source": f"reported on real {ref_dataset}"})
        rows.append(row)
    notes = ["measured: % of targets passing, 95% bootstrap CI in brackets; 'mean' is the mean over objects."]
    if any(r.get("seeds", 1) > 1 for r in long if r["kind"] == "measured"):
        notes.append("a method trained with several seeds: the mean over seeds of the per-seed rate, a two-level "
                     "bootstrap CI (seeds, then the same targets for every seed) and 'sd', the standard deviation "
                     "of the per-seed rates.")
    if refs:
        notes.append(f"reported: the papers' own numbers on the real {ref_dataset} dataset, for reference only (not comparable data; no means are mixed).")
    notes += method_notes(sub, methods)
    return Table(f"{protocol}-{key}", f"{protocol}: {label}, % of targets", header, rows, notes, long)


#: The footnote of each refinement stage, by the prefix of its rows' ``refinement`` (``{kept}``: the share of
#: targets with a pose whose stage's fit was kept; ``{fallback}``: the joint fit's share left at the contour fit).
_REFINE_NOTES = (
    ("contour", "PnP's rotation, and the translation fitted to the outline of the predicted mask (the contour fit, "
                "kept for {kept:.0f}% of the targets with a pose; PnP's translation for the others)."),
    ("joint", "rotation and translation fitted to the voted keypoints and the outline of the predicted mask "
              "together (the joint fit, kept for {kept:.0f}% of the targets with a pose; the contour fit at PnP's "
              "rotation for {fallback:.0f}%, PnP's pose for the others)."),
    ("search", "the joint fit, then joint fits from other rotations, the pose kept whose silhouette agrees best "
               "with the predicted mask (a searched pose for {kept:.0f}% of the targets with a pose; the joint "
               "fit's own for the others)."),
)


def method_notes(sub: pd.DataFrame, methods: list[str]) -> list[str]:
    """One footnote per method whose models depart from their papers (the rows' ``model_notes``), and one per
    method whose poses were refined after PnP (the rows' ``refinement``), with how often the fit was kept."""
    out = []
    if "model_notes" in sub.columns:
        # a model's note once, for every label scoring it: "cos-pvnet, cos-pvnet/plain and their refined rows: ..."
        by_note: dict[str, list[str]] = {}
        for m in methods:
            rows = sub[sub["method"] == m]
            for t in sorted({t for v in rows["model_notes"].astype(str) for t in split_notes(v) if t}):
                by_note.setdefault(t, []).append(m)
        for t, labels in by_note.items():
            unrefined = list(dict.fromkeys(m.partition(":")[0] for m in labels))
            refined = any(":" in m for m in labels)
            names = ", ".join(unrefined[:-1]) + " and " + unrefined[-1] if len(unrefined) > 1 else unrefined[0]
            if refined:
                names += " (and their refined rows)" if len(unrefined) > 1 else " (and its refined rows)"
            out.append(f"{names}: {t}.")
    for m in methods:
        rows = sub[sub["method"] == m]
        if "refinement" in sub.columns:
            refined = rows["refinement"].astype(str)
            refined = refined[(refined != "") & (refined != "nan")]
            for stage, text in _REFINE_NOTES:
                rows_of = refined[refined.str.startswith(stage)]
                if len(rows_of):
                    kept = 100 * float((rows_of == stage).mean())
                    fallback = 100 * float(rows_of.str.startswith("joint: kept the contour fit").mean())
                    out.append(f"{m}: " + text.format(kept=kept, fallback=fallback))
    return out


def split_notes(text: str) -> list[str]:
    """The ``"; "``-separated notes of a ``model_notes`` cell; a ``"; "`` inside brackets stays in its note."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        depth += ch in "(["
        depth -= ch in ")]"
        if depth == 0 and text.startswith("; ", i):
            parts.append(text[start:i])
            start = i + 2
    parts.append(text[start:])
    return [p for p in parts if p and p != "nan"]


_TARGET_KEYS = ["object", "scene_id", "im_id", "gt_id"]


def _seeds_of(rows: pd.DataFrame) -> list:
    return sorted(rows["train_seed"].fillna(-1).unique()) if "train_seed" in rows.columns else [-1]


def _accuracy_cell(s: pd.DataFrame, col: str, objects: list[str], seed: int) -> tuple[Cell, float, int]:
    """``(cell, seed sd in percent, seeds)`` of one method over ``objects``: the plain target bootstrap
    with one seed, the two-level one with several."""
    k = max([len(_seeds_of(s[s["object"] == o])) for o in objects if (s["object"] == o).any()] or [0])
    if k <= 1:
        return bootstrap_mean([s[s["object"] == o][col].to_numpy() for o in objects], seed), float("nan"), k
    groups = [outcome_matrix(s[s["object"] == o], col)[0] for o in objects if (s["object"] == o).any()]
    v, lo, hi, sd, n = seed_bootstrap(groups, seed, BOOTSTRAP)
    return Cell(100 * v, 100 * lo, 100 * hi, n), 100 * sd, k


def _paired_with_pvnet(sub: pd.DataFrame, method: str, col: str) -> tuple[pd.Series, pd.Series]:
    """``col`` of ``method`` and of ``pvnet`` on the targets both were scored on, seed ``s`` against
    seed ``s`` (both indexed by target and training seed)."""
    keys = _TARGET_KEYS + ["_seed"]

    def indexed(m: str) -> pd.Series:
        rows = sub[sub["method"] == m]
        seed = rows["train_seed"].fillna(-1) if "train_seed" in rows.columns else -1
        return rows.assign(_seed=seed).set_index(keys)[col]

    base, other = indexed("pvnet"), indexed(method)
    common = base.index.intersection(other.index)
    return other.loc[common], base.loc[common]


#: method -> its control: the same network trained the same way except for the one change a paper claims
#: (``pvnet+vc-head`` is pvnet given pvnet-vc's extra last-layer steps, without the confidence filter)
CONTROLS = {"pvnet-vc": "pvnet+vc-head"}


def _comparisons(methods: list[str]) -> list[tuple[str, str]]:
    """``(method, baseline)`` pairs: every method against pvnet, and against its control where it has one, each
    within one refinement stage (``pvnet-vc:search`` against ``pvnet:search``: the same pose refinement after
    each network, so that a difference is the networks')."""
    present = set(methods)

    def staged(name: str, stage: str) -> str:
        return f"{name}:{stage}" if stage else name

    pairs, controls = [], []
    for m in methods:
        if m == "oracle":
            continue
        name, _, stage = m.partition(":")
        base = staged("pvnet", stage)
        if m != base and base in present:
            pairs.append((m, base))
        if name in CONTROLS and staged(CONTROLS[name], stage) in present:
            controls.append((m, staged(CONTROLS[name], stage)))
    return pairs + controls


def paired_table(df: pd.DataFrame, protocol: str, metric: tuple[str, str, str]) -> Table | None:
    col, label, key = metric
    sub = df[df["protocol"] == protocol]
    if "pvnet" not in set(sub["method"]):
        return None
    rows, long = [], []
    for m, base in _comparisons(_methods(sub)):
        mine, base_rows = sub[sub["method"] == m], sub[sub["method"] == base]
        for obj in _objects(sub):
            a_rows, b_rows = mine[mine["object"] == obj], base_rows[base_rows["object"] == obj]
            seeds = [x for x in _seeds_of(a_rows) if x in set(_seeds_of(b_rows))]
            if not seeds:
                continue
            a, _, ta = outcome_matrix(a_rows, col, seeds)
            b, _, tb = outcome_matrix(b_rows, col, seeds)
            common = sorted(set(ta) & set(tb))
            a = a[:, [ta.index(t) for t in common]]
            b = b[:, [tb.index(t) for t in common]]
            if not common:
                continue
            for i, sd in enumerate(seeds):
                ok = np.isfinite(a[i]) & np.isfinite(b[i])
                n10, n01, p = mcnemar(a[i][ok].astype(bool), b[i][ok].astype(bool))
                d = paired_difference(a[i:i + 1], b[i:i + 1], _seed(protocol, key, m, base, obj, i))
                rows.append([m, base, obj, _seed_text(sd), str(int(ok.sum())), str(n10), str(n01), _diff_text(d),
                             f"{p:.3g}", f"{100 * d.mdd:.1f}"])
                long.append({"protocol": protocol, "metric": key, "method": m, "baseline": base, "object": obj,
                             "seed": _seed_text(sd), "n": int(ok.sum()), "only_method": n10, "only_baseline": n01,
                             "diff": 100 * d.diff, "diff_lo": 100 * d.lo, "diff_hi": 100 * d.hi, "p": p,
                             "test": "mcnemar", "mdd": 100 * d.mdd})
            if len(seeds) > 1:
                d = paired_difference(a, b, _seed(protocol, key, m, base, obj, "pooled"))
                rows.append([m, base, obj, f"pooled ({len(seeds)})", str(d.n_targets), "-", "-", _diff_text(d),
                             f"{d.p:.3g}", f"{100 * d.mdd:.1f}"])
                long.append({"protocol": protocol, "metric": key, "method": m, "baseline": base, "object": obj,
                             "seed": "pooled", "n": d.n_targets, "only_method": np.nan, "only_baseline": np.nan,
                             "diff": 100 * d.diff, "diff_lo": 100 * d.lo, "diff_hi": 100 * d.hi, "p": d.p,
                             "test": "two-level bootstrap", "mdd": 100 * d.mdd})
    if not rows:
        return None
    if not any(r["seed"] == "pooled" for r in long):  # one seed per comparison: no seed column
        rows = [r[:3] + r[4:] for r in rows]
        long = [{k: v for k, v in r.items() if k != "seed"} for r in long]
    header = ["method", "against", "object"] + (["training seed"] if len(rows[0]) == 10 else []) + [
        "paired targets", "passes only with method", "passes only with the baseline",
        "difference, points [95% CI]", "p", "detectable difference (points)"]
    notes = ["seed by seed: exact two-sided McNemar test on the same targets (the method's seed s against the "
             "baseline's seed s); p < 0.05: the difference is unlikely to be chance.",
             "against: pvnet, and a method's control where the run has one "
             + ", ".join(f"({m} against {c}: the same extra last-layer training without the confidence filter)"
                         for m, c in CONTROLS.items()) + ".",
             "difference: the method's pass rate minus the baseline's, in percentage points, with a paired bootstrap "
             "CI over targets (pooled rows: over seeds, then targets, with a two-sided bootstrap p).",
             "detectable difference: 2.8 bootstrap standard errors of the difference, the true difference this design "
             "(these targets and seeds) detects at the 5% level with 80% power; smaller differences cannot be claimed either way."]
    return Table(f"{protocol}-{key}-mcnemar", f"{protocol}: {label}, paired tests against pvnet and the controls",
                 header, rows, notes, long)


def _seed_text(seed) -> str:
    return "-" if seed == -1 else str(int(seed))


def _diff_text(d: PairedDifference) -> str:
    if not np.isfinite(d.diff):
        return "-"
    return f"{100 * d.diff:+.1f} [{100 * d.lo:+.1f}, {100 * d.hi:+.1f}]"


def _bootstrap_stat(x: np.ndarray, stat, seed: int, n_boot: int = BOOTSTRAP) -> tuple[float, float, float]:
    """``stat(x)`` with a percentile 95% bootstrap CI (NaN for an empty ``x``)."""
    if len(x) == 0:
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(x), size=(n_boot, len(x)))
    boots = stat(x[idx], axis=1)
    lo, hi = np.percentile(boots, [2.5, 97.5], method="nearest")  # no interpolation: inf stays inf
    return float(stat(x)), float(lo), float(hi)


def diagnostics_table(df: pd.DataFrame, protocol: str) -> Table:
    """What the networks get right short of a pose: masks, keypoints, and a paired test on keypoints.

    Per method: targets, % with a pose, mean mask IoU and median keypoint
    error (px, voted keypoints vs the projected ground truth; a target without
    keypoints counts as infinitely far) with 95% bootstrap CIs, and a paired
    Wilcoxon signed-rank test of the keypoint error against ``pvnet`` on the
    same targets. These tell variants apart while pose accuracy is still near
    zero (short CPU training). For a two-stage model also the share of targets
    whose first crop (placed by the whole-image pass) is centred on them: within
    :data:`FIRST_CROP_ON_OFF` of the target's projected diameter of its true
    centre ("-" for whole-image models, the oracle and rows older than format
    6). Its size is not part of the test: the re-centred second crop takes its
    size from the first crop's pose.
    """
    from scipy.stats import wilcoxon

    sub = df[df["protocol"] == protocol]
    methods = _methods(sub)
    header = ["method", "targets", "pose found %", "mean mask IoU", "median keypoint error (px)",
              "median change vs pvnet (px)", "Wilcoxon p", "first crop centred %"]
    rows, long = [], []
    for m in methods:
        s = sub[sub["method"] == m]
        on = first_crop_on_target(s)
        iou = s["mask_iou"].fillna(0.0).to_numpy(np.float64)
        kp = s["kp_err_px"].fillna(np.inf).to_numpy(np.float64)
        i_v, i_lo, i_hi = _bootstrap_stat(iou, np.mean, _seed(protocol, "iou", m))
        k_v, k_lo, k_hi = _bootstrap_stat(kp, np.median, _seed(protocol, "kp", m))
        change, p = "-", "-"
        rec = {"protocol": protocol, "method": m, "targets": len(s), "pose_found": 100 * float(s["pose_found"].mean()),
               "mask_iou": i_v, "mask_iou_lo": i_lo, "mask_iou_hi": i_hi, "kp_median": k_v, "kp_lo": k_lo, "kp_hi": k_hi,
               "kp_change_vs_pvnet": np.nan, "wilcoxon_p": np.nan, "first_crop_on": on}
        if "pvnet" in methods and m not in ("pvnet", "oracle"):
            other, base = _paired_with_pvnet(sub, m, "kp_err_px")
            a = other.fillna(np.inf).to_numpy(np.float64)
            b = base.fillna(np.inf).to_numpy(np.float64)
            both = np.isfinite(a) & np.isfinite(b)
            d = a[both] - b[both]
            if len(d) and np.any(d != 0):
                rec["kp_change_vs_pvnet"] = float(np.median(d))
                rec["wilcoxon_p"] = float(wilcoxon(a[both], b[both]).pvalue)
                change, p = f"{rec['kp_change_vs_pvnet']:+.1f} (n={len(d)})", f"{rec['wilcoxon_p']:.3g}"
        fmt = lambda v, lo, hi, f: "-" if np.isnan(v) else f"{v:{f}} [{lo:{f}}, {hi:{f}}]"
        rows.append([m, str(len(s)), f"{rec['pose_found']:.0f}", fmt(i_v, i_lo, i_hi, ".2f"),
                     fmt(k_v, k_lo, k_hi, ".1f"), change, p, "-" if np.isnan(on) else f"{on:.0f}"])
        long.append(rec)
    return Table(f"{protocol}-diagnostics", f"{protocol}: masks and keypoints (short of a pose)", header, rows,
                 ["95% bootstrap CIs in brackets; a target without voted keypoints counts as infinitely far (so a median can be inf).",
                  "change vs pvnet: median of the paired differences over targets where both have keypoints (negative: closer); "
                  "Wilcoxon signed-rank test on those pairs.",
                  f"first crop centred: a two-stage model's first crop centred within {FIRST_CROP_ON_OFF:g} of the "
                  "target's projected diameter of its true centre (a target where the whole-image pass found nothing "
                  "counts as a miss; the results' first_crop_scale column has the crop's size)."], long)


#: a first crop is centred on its target when within this share of the target's projected diameter of its centre
FIRST_CROP_ON_OFF = 0.25


def first_crop_on_target(rows: pd.DataFrame) -> float:
    """% of ``rows`` whose first crop is centred on the target (NaN where no row is a two-stage model's)."""
    if "first_crop_off" not in rows.columns:
        return np.nan
    off = pd.to_numeric(rows["first_crop_off"], errors="coerce").to_numpy(np.float64)
    fmt = pd.to_numeric(rows["results_format"], errors="coerce").to_numpy(np.float64)
    known = fmt >= 6  # a method with no first crop at all (a whole-image model, the oracle) has none finite
    if not known.any() or not np.isfinite(off[known]).any():
        return np.nan
    with np.errstate(invalid="ignore"):
        on = off < FIRST_CROP_ON_OFF
    return 100 * float(np.mean(on[known]))


def errors_table(df: pd.DataFrame, protocol: str) -> Table:
    """Where ADD(-S) fails: the rotation or the translation, and the depth's share of it.

    Per method: the ADD(-S) pass rate; the same test of the estimated rotation
    at the true translation and of the estimated translation with the true
    rotation (a method that passes far more often with the true translation
    fails on where it puts the object, not on how it turns it); the median
    signed and absolute depth errors (% of the true distance) with 95%
    bootstrap CIs. A target without a pose fails every test and has no depth
    error. Rows of a results file older than format 4 show "-".
    """
    sub = df[df["protocol"] == protocol]
    header = ["method", "targets", "ADD(-S) %", "rotation alone (true t) %", "translation alone (true R) %",
              "median depth error %", "median absolute depth error %"]
    rows, long = [], []
    for m in _methods(sub):
        s = sub[sub["method"] == m]
        found = s["pose_found"].to_numpy(bool)
        limit = 0.1 * s["diameter_m"].to_numpy(np.float64)
        rec = {"protocol": protocol, "method": m, "targets": len(s), "add": 100 * float(s["add_pass"].mean())}
        known = bool((pd.to_numeric(s["results_format"], errors="coerce") >= 4).all())
        cells = [m, str(len(s)), f"{rec['add']:.1f}"]
        for col, key in (("addss_true_t_m", "rotation_alone"), ("addss_true_r_m", "translation_alone")):
            err = s[col].to_numpy(np.float64)
            rec[key] = 100 * float(np.mean(found & (err < limit))) if known and len(s) else np.nan
            cells.append("-" if np.isnan(rec[key]) else f"{rec[key]:.1f}")
        depth = 100 * s["depth_err_rel"].to_numpy(np.float64)
        depth = depth[np.isfinite(depth)]
        for key, name, x, f in (("depth", "signed", depth, "+.2f"), ("abs_depth", "abs", np.abs(depth), ".2f")):
            v, lo, hi = _bootstrap_stat(x, np.median, _seed(protocol, "depth", name, m))
            rec.update({key: v, f"{key}_lo": lo, f"{key}_hi": hi})
            cells.append("-" if np.isnan(v) else f"{v:{f}} [{lo:{f}}, {hi:{f}}]")
        rows.append(cells)
        long.append(rec)
    return Table(f"{protocol}-errors", f"{protocol}: where ADD(-S) fails (rotation or translation)", header, rows,
                 ["rotation alone: the estimated rotation at the true translation, scored as ADD(-S) (< 0.1 d); "
                  "translation alone: the estimated translation with the true rotation; a target without a pose fails both.",
                  "depth error: (estimated - true) distance along the optical axis, % of the true one, over the targets "
                  "with a pose; median with a 95% bootstrap CI; positive: placed too far."], long)


def occlusion_table(df: pd.DataFrame, protocol: str) -> tuple[Table, pd.DataFrame]:
    sub = df[df["protocol"] == protocol].copy()
    labels = [f"{lo:.1f}-{min(hi, 1.0):.1f}" for lo, hi in zip(OCCLUSION_BINS[:-1], OCCLUSION_BINS[1:])]
    sub["bin"] = pd.cut(sub["occlusion"].clip(0, 1), OCCLUSION_BINS, right=False, labels=labels)
    methods = _methods(sub)
    header = ["occlusion"] + methods + ["targets"]
    rows, long = [], []
    for b in labels:
        s = sub[sub["bin"] == b]
        if s.empty:
            continue
        row = [b]
        # the bin's test targets, each counted once whatever the number of methods and training seeds
        targets = len(s.drop_duplicates([c for c in ("object", "scene_id", "im_id", "gt_id") if c in s.columns]))
        for m in methods:
            x = s[s["method"] == m]["add_pass"].to_numpy()
            cell = bootstrap_mean([x], _seed(protocol, "occ", m, b))
            row.append(cell.text())
            long.append({"protocol": protocol, "bin": b, "method": m, "value": cell.value, "ci_lo": cell.lo,
                         "ci_hi": cell.hi, "n": cell.n, "targets": targets})
        row.append(str(targets))
        rows.append(row)
    t = Table(f"{protocol}-occlusion", f"{protocol}: ADD(-S) accuracy against measured occlusion, %", header, rows,
              ["targets binned by their measured occlusion (1 - visib_fract); 95% bootstrap CI."], long)
    return t, pd.DataFrame(long)


def auc_table(df: pd.DataFrame, protocol: str) -> tuple[Table, dict]:
    sub = df[df["protocol"] == protocol]
    methods, objects = _methods(sub), _objects(sub)
    header = ["object"] + methods
    rows, long, curves = [], [], {}
    for obj in objects + ["mean"]:
        row = [obj]
        for m in methods:
            s = sub[(sub["method"] == m) & ((sub["object"] == obj) if obj != "mean" else True)]
            err = s["addss_m"].where(s["pose_found"], np.inf).fillna(np.inf).to_numpy()
            fr, acc = accuracy_curve(err, s["diameter_m"].to_numpy(), max_fraction=0.1, steps=100)
            value = 100 * float(acc.mean()) if len(err) else float("nan")
            row.append(f"{value:.1f}")
            long.append({"protocol": protocol, "object": obj, "method": m, "auc": value})
            if obj == "mean":
                curves[m] = accuracy_curve(err, s["diameter_m"].to_numpy(), max_fraction=0.2, steps=100)
        rows.append(row)
    t = Table(f"{protocol}-auc", f"{protocol}: area under the ADD(-S) accuracy-threshold curve (0 to 0.1 d), %", header, rows,
              ["mean of the accuracy over 100 thresholds from 0.001 d to 0.1 d."], long)
    return t, curves


def speed_table(df: pd.DataFrame) -> Table:
    methods = [m for m in _methods(df) if m != "oracle"]
    header = ["method", "ADD(-S) %", "5cm5deg %", "FPS", "network ms", "voting ms", "PnP ms", "other ms", "outside the network", "device"]
    rows, long = [], []
    for m in methods:
        s = df[df["method"] == m]
        per_image = s.drop_duplicates(["protocol", "object", "scene_id", "im_id"])
        net, vote, pnp, other = (float(per_image[c].mean()) for c in ("net_ms", "vote_ms", "pnp_ms", "other_ms"))
        total = net + vote + pnp + other
        fps = 1000.0 / total if total > 0 else float("nan")
        device = ", ".join(sorted(set(s["device"].astype(str))))
        outside = (vote + pnp + other) / total if total > 0 else float("nan")
        row = [m, f"{100 * s['add_pass'].mean():.1f}", f"{100 * s['cm5deg_pass'].mean():.1f}", f"{fps:.1f}",
               f"{net:.1f}", f"{vote:.2f}", f"{pnp:.2f}", f"{other:.2f}", f"{100 * outside:.0f}%", device]
        rows.append(row)
        long.append({"method": m, "add": 100 * s["add_pass"].mean(), "cm5deg": 100 * s["cm5deg_pass"].mean(), "fps": fps,
                     "net_ms": net, "vote_ms": vote, "pnp_ms": pnp, "other_ms": other, "outside_share": outside, "device": device})
    return Table("speed", "Accuracy and speed (in the form of CoS-PVNet's Table 5)", header, rows,
                 ["all protocols together; FPS = 1000 / mean time per image (network + voting + PnP + the rest), one image at a time."], long)


# --- the whole output ------------------------------------------------------------


def build(results: pd.DataFrame, out: Path, protocol_refs: dict[str, str | None], results_dir: Path | None = None) -> list[Path]:
    """Write every table and figure for ``results`` into ``out``; returns the files written.

    Args:
        protocol_refs: ``{protocol: reference dataset or None}``, in the order
            the protocols are listed (others follow by name).
        results_dir: the folder whose ``overlays/`` hold ``pvbench evaluate``'s
            overlays (None: no overlay grid).
    """
    from pvbench import __version__

    out = Path(out)
    df = _method_column(results)
    reported = load_reported()
    protocols = [p for p in protocol_refs if p in set(df["protocol"])] + sorted(set(df["protocol"]) - set(protocol_refs))
    written: list[Path] = []
    index = ["# pvbench results", "", f"Written by pvbench {__version__} from {len(df)} result rows.", "",
             "Measured figures come from pvbench's rendered test sets; reported figures are the papers' own, on the real datasets, and are reference only.", ""]

    headline: list[dict] = []

    def emit(table: Table) -> None:
        for ext, text in (("md", table.markdown()), ("csv", table.csv()), ("tex", table.latex())):
            p = out / "tables" / f"{table.key}.{ext}"
            atomic_write_text(p, text)
            written.append(p)
        index.append(table.markdown())

    for protocol in protocols:
        index += [f"## Protocol `{protocol}`", ""]
        ref = protocol_refs.get(protocol)
        for metric in METRICS:
            table = accuracy_table(df, protocol, ref, metric, reported)
            emit(table)
            headline += [r for r in table.long if r["kind"] == "measured"]
            paired = paired_table(df, protocol, metric)
            if paired is not None:
                emit(paired)
        emit(diagnostics_table(df, protocol))
        emit(errors_table(df, protocol))
        occ, occ_data = occlusion_table(df, protocol)
        emit(occ)
        if not occ_data.empty:
            p = out / "figures" / f"{protocol}-occlusion.png"
            plot_occlusion(occ_data, protocol, p)
            written.append(p)
            index.append(f"![accuracy against occlusion, each network at its last refinement stage](figures/{p.name})\n")
        auc, curves = auc_table(df, protocol)
        emit(auc)
        p = out / "figures" / f"{protocol}-curves.png"
        plot_curves(curves, protocol, p)
        written.append(p)
        index.append(f"![accuracy-threshold curves, each network at its last refinement stage](figures/{p.name})\n")
        if results_dir is not None:
            p = out / "figures" / f"{protocol}-overlays.png"
            if overlay_grid(overlay_folders(results_dir, df[df["protocol"] == protocol], protocol), p):
                written.append(p)
                index.append(f"Qualitative results (ground truth green, prediction blue):\n\n![overlays](figures/{p.name})\n")
    index += ["## Speed", ""]
    emit(speed_table(df))
    p = out / HEADLINE_FILE
    atomic_write_text(p, headline_csv(df, headline))
    written.append(p)
    p = out / "index.md"
    atomic_write_text(p, "\n".join(index) + "\n")
    written.append(p)
    return written


#: The headline figures of every protocol, object, method and metric, one per row.
HEADLINE_FILE = "headline.csv"
HEADLINE_COLUMNS = ["protocol", "object", "method", "metric", "value", "ci_low", "ci_high", "targets", "seeds"]


def headline_csv(df: pd.DataFrame, measured: list[dict]) -> str:
    """``headline.csv``: each measured accuracy cell (% of targets, 95% bootstrap CI) with the number of
    targets and of training seeds behind it (0 for the oracle; the mean row: the objects' seeds)."""
    counts = df.groupby(["protocol", "method", "object"])["train_seed"].nunique().to_dict()
    most: dict[tuple[str, str], int] = {}
    for (protocol, method, _), n in counts.items():
        most[(protocol, method)] = max(most.get((protocol, method), 0), int(n))
    rows = []
    for r in measured:
        key = (r["protocol"], r["method"])
        n_seeds = most.get(key, 0) if r["object"] == "mean" else int(counts.get((*key, r["object"]), 0))
        rows.append({"protocol": r["protocol"], "object": r["object"], "method": r["method"], "metric": r["metric"],
                     "value": r["value"], "ci_low": r["ci_lo"], "ci_high": r["ci_hi"], "targets": r["n"],
                     "seeds": n_seeds})
    return pd.DataFrame(rows, columns=HEADLINE_COLUMNS).to_csv(index=False, float_format="%.4f")


@dataclass
class TablesSummary:
    """What :func:`write_tables` wrote: ``files`` in ``out``, and the protocols tabled, in order."""

    out: Path
    files: list[Path]
    protocols: list[str]

    def main_tables(self) -> str:
        """The accuracy tables (2D projection, ADD(-S)) of every protocol and the speed table, as Markdown."""
        parts = []
        for protocol in self.protocols:
            for key in ("proj2d", "add"):
                md = self.out / "tables" / f"{protocol}-{key}.md"
                if md.is_file():
                    parts.append(md.read_text())
        parts.append((self.out / "tables" / "speed.md").read_text())
        return "\n".join(parts)

    def report(self) -> str:
        figures = sum(1 for p in self.files if p.suffix == ".png")
        return f"{len(self.files)} files ({figures} figures) in {self.out}; start at {self.out / 'index.md'}"


def write_tables(results: Path | Sequence[Path] | None = None, out: Path | None = None) -> TablesSummary:
    """Every table and figure of a results file, into ``out`` (default: the results file's folder).

    Several files (the parts of a benchmark run apart, for example) are tabled as one
    (:func:`pvbench.benchmark.results.read_many`); ``out`` is then required.
    Each protocol's reference dataset comes from its rows
    (:func:`pvbench.benchmark.results.protocol_references`); overlays from
    ``overlays/`` next to the results file, when there (one file only).

    Args:
        results: the results CSV, or several (None: :func:`pvbench.workspace.results_file`).

    Raises:
        PvbenchError: several files and no ``out``, or what :func:`~pvbench.benchmark.results.read_many` raises.
    """
    from pvbench.benchmark.results import protocol_references, read_many
    from pvbench.workspace import results_file

    paths = [results_file()] if results is None else [Path(results)] if isinstance(results, (str, Path)) else [
        Path(p) for p in results]
    if len(paths) > 1 and out is None:
        raise PvbenchError(f"{len(paths)} results files: name the folder for their tables (--out)")
    df = read_many(paths)
    out = paths[0].parent if out is None else Path(out)
    where = paths[0] if len(paths) == 1 else ", ".join(map(str, paths))
    refs = protocol_references(df, where)
    has_overlays = len(paths) == 1 and (paths[0].parent / "overlays").is_dir()
    files = build(df, out, refs, paths[0].parent if has_overlays else None)
    return TablesSummary(out, files, list(refs))
