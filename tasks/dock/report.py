"""Outcomes of docking runs: success rates with Wilson intervals, tables and the success-against-ADD plot.

Per environment and estimator: episodes, successes, the success rate with its
95% Wilson score interval (exact enough at 20 episodes, never outside
[0, 1], unlike the normal approximation), the median time to dock (of the
successful episodes), the median final position and heading errors, the
median fraction of camera ticks with an estimate, and the estimator's median
ADD error (of the ticks with an estimate, as a fraction of the target's
diameter): the bridge between the benchmark's ADD tables and the robot.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from pvbench.benchmark.tables import Table
from pvbench.dataset.atomic import atomic_write_bytes, atomic_write_text

#: columns of the per-episode results file (CSV / JSON lines)
EPISODE_COLUMNS = ["env", "estimator", "seed", "episode", "success", "time_to_dock", "path_length",
                   "final_position_error", "final_heading_error_deg", "estimate_fraction", "ticks", "add_error",
                   "start_range", "outcome", "sim_s"]


def wilson(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion (``(0, 1)`` for ``n = 0``)."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


def summarise(rows: pd.DataFrame) -> pd.DataFrame:
    """One row per (env, estimator), in the order they first appear."""
    out = []
    for (env, est), g in rows.groupby(["env", "estimator"], sort=False):
        k, n = int(g["success"].sum()), len(g)
        lo, hi = wilson(k, n)
        ok = g[g["success"]]
        adds = g["add_error"].dropna()
        out.append({
            "env": env, "estimator": est, "episodes": n, "successes": k, "success_rate": k / n,
            "ci_low": lo, "ci_high": hi,
            "median_time_s": float(ok["time_to_dock"].median()) if len(ok) else float("nan"),
            "median_final_error_m": float(g["final_position_error"].median()),
            "median_final_heading_deg": float(g["final_heading_error_deg"].median()),
            "median_estimate_fraction": float(g["estimate_fraction"].median()),
            "median_add_error": float(adds.median()) if len(adds) else float("nan"),
        })
    return pd.DataFrame(out)


def _pct(v: float) -> str:
    return "-" if not np.isfinite(v) else f"{100 * v:.0f}"


def success_table(summary: pd.DataFrame) -> Table:
    """The Markdown / LaTeX / CSV table of :func:`summarise`'s rows."""
    header = ["environment", "estimator", "episodes", "success % [95% CI]", "median time s", "final error cm",
              "final heading deg", "ticks with estimate %", "median ADD / diameter"]
    rows = []
    for r in summary.itertuples():
        rows.append([
            r.env, r.estimator, str(r.episodes), f"{_pct(r.success_rate)} [{_pct(r.ci_low)}, {_pct(r.ci_high)}]",
            "-" if not np.isfinite(r.median_time_s) else f"{r.median_time_s:.1f}",
            f"{100 * r.median_final_error_m:.1f}", f"{r.median_final_heading_deg:.1f}",
            _pct(r.median_estimate_fraction),
            "-" if not np.isfinite(r.median_add_error) else f"{r.median_add_error:.3f}",
        ])
    notes = ["success: the cabin camera within 5 cm of the point 0.25 m in front of the module's face and within "
             "10 degrees of facing it, held for 1 s, within 60 s; CI: Wilson score interval",
             "truth: the simulator's pose whenever the module's centre is in view; oracle: voting and PnP on the "
             "rendered frame's true mask and field; none: no estimate ever"]
    return Table("dock", "Docking success per environment and estimator", header, rows, notes,
                 summary.to_dict("records"))


def _short_name(estimator: str) -> str:
    """A plot label: a model's variant (``pvnet-vc:pvnet-vc-dock-cpu`` -> ``pvnet-vc``), else the label."""
    return estimator.split(":", 1)[0] if ":" in estimator else estimator


def plot_success_against_add(summary: pd.DataFrame, path: Path) -> None:
    """Success rate (with its interval) against the estimator's median ADD error, a panel per environment.

    ``truth`` and its ``truth+noise`` levels are drawn as one line (how much error docking tolerates); every
    other estimator as a labelled point. The ADD axis is linear up to 0.05 diameters and logarithmic beyond,
    so that an estimator whose median error is many diameters does not squeeze the others against zero."""
    import matplotlib

    matplotlib.use("Agg")
    import io

    import matplotlib.pyplot as plt
    from matplotlib.ticker import FixedLocator, FuncFormatter

    envs = [env for env, g in summary.groupby("env", sort=False) if np.isfinite(g["median_add_error"]).any()]
    fig, axes = plt.subplots(1, max(len(envs), 1), figsize=(3.4 * max(len(envs), 1), 3.6), sharey=True,
                             squeeze=False)
    axes = axes[0]
    finite = summary["median_add_error"][np.isfinite(summary["median_add_error"])]
    top = max(float(finite.max()) if len(finite) else 0.5, 0.5)
    ticks = [t for t in (0, 0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 1000, 10000) if t <= top * 1.5]
    for ax, env in zip(axes, envs):
        g = summary[(summary["env"] == env) & np.isfinite(summary["median_add_error"])]
        y = g["success_rate"].to_numpy()
        # clipped: at 0 or n successes the Wilson bound equals the rate up to rounding
        err = np.clip(np.vstack([y - g["ci_low"].to_numpy(), g["ci_high"].to_numpy() - y]), 0.0, None)
        noise = g["estimator"].str.match(r"^truth(\+noise.*)?$").to_numpy()
        order = np.argsort(g["median_add_error"].to_numpy()[noise], kind="stable")
        if noise.any():
            ax.errorbar(g["median_add_error"].to_numpy()[noise][order], 100 * y[noise][order],
                        yerr=100 * err[:, noise][:, order], marker="o", ms=4, capsize=3, color="grey",
                        label="truth + pose noise")
        others = np.flatnonzero(~noise)
        for j, i in enumerate(others):
            x, yy, name = g["median_add_error"].iloc[i], y[i], _short_name(str(g["estimator"].iloc[i]))
            ax.errorbar([x], [100 * yy], yerr=100 * err[:, i:i + 1], marker="s", ms=5, capsize=3, ls="none")
            ax.annotate(name, (x, 100 * yy), textcoords="offset points", xytext=(5, 2 + 9 * (j % 3)), fontsize=7)
        ax.axvline(0.1, color="grey", lw=0.8, ls="--")
        ax.set_xscale("symlog", linthresh=0.05, linscale=1.0)
        ax.set_xlim(-0.005, top * 1.5)
        ax.xaxis.set_major_locator(FixedLocator(ticks))
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_locator(FixedLocator([]))
        ax.tick_params(axis="x", labelsize=7)
        ax.set_title(env, fontsize=9)
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("docking success %")
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=7, loc="upper right")
    fig.supxlabel("estimator's median ADD error / diameter (dashed: 0.1, the ADD(-S) threshold)", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata={"Software": None})
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())


def write_outputs(rows: pd.DataFrame, out_dir: Path) -> dict[str, Path]:
    """``episodes.csv``, ``dock.md`` / ``.csv`` / ``.tex`` and ``dock-success-vs-add.png`` in ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarise(rows)
    table = success_table(summary)
    paths = {"episodes": out_dir / "episodes.csv", "markdown": out_dir / "dock.md", "csv": out_dir / "dock.csv",
             "latex": out_dir / "dock.tex", "plot": out_dir / "dock-success-vs-add.png"}
    atomic_write_text(paths["episodes"], rows[EPISODE_COLUMNS].to_csv(index=False, float_format="%.6g"))
    atomic_write_text(paths["markdown"], table.markdown())
    atomic_write_text(paths["csv"], table.csv())
    atomic_write_text(paths["latex"], table.latex())
    plot_success_against_add(summary, paths["plot"])
    return paths


def read_episodes(path: Path) -> pd.DataFrame:
    """A results file written by :func:`write_outputs` (or ``--json``: JSON lines of the same columns)."""
    from pvbench.errors import PvbenchError

    path = Path(path)
    try:
        if path.suffix == ".jsonl":
            df = pd.DataFrame([json.loads(line) for line in path.read_text().splitlines() if line.strip()])
        else:
            df = pd.read_csv(path)
    except (OSError, ValueError) as exc:
        raise PvbenchError(f"{path}: cannot read docking episodes ({exc})") from None
    missing = [c for c in EPISODE_COLUMNS if c not in df.columns]
    if missing:
        raise PvbenchError(f"{path}: missing columns {', '.join(missing)}")
    return df


def merge_rows(old: pd.DataFrame | None, new: Sequence[dict]) -> pd.DataFrame:
    """``new`` episodes plus the ``old`` ones of other (env, estimator, seed, episode) keys."""
    fresh = pd.DataFrame(list(new), columns=EPISODE_COLUMNS)
    if old is None or old.empty:
        return fresh
    key = ["env", "estimator", "seed", "episode"]
    done = set(map(tuple, fresh[key].to_numpy().tolist()))
    keep = [tuple(r) not in done for r in old[key].to_numpy().tolist()]
    return pd.concat([old[keep][EPISODE_COLUMNS], fresh], ignore_index=True)
