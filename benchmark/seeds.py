"""Statistics over training seeds and test targets, for the tables.

A claim such as "CoS-PVNet beats PVNet on LM-O" rests on two sources of
chance: which test targets were drawn, and which training run (seed) produced
each network. With one seed per method only the first is visible. When the
results hold several seeds of a method (``train_seed``), pvbench

* reports each accuracy as the mean over seeds of the per-seed pass rate, with
  a 95% interval from a *two-level* bootstrap (seeds resampled with
  replacement, then targets, the same targets for every seed so that the
  pairing survives) and the standard deviation of the per-seed rates;
* tests a method against ``pvnet`` seed by seed (McNemar, on seed ``s`` of
  both) and pooled: the mean paired difference over seeds and targets with a
  two-level paired bootstrap interval and a two-sided bootstrap p-value;
* gives, for every comparison, the *minimal detectable difference* of the
  design: ``(z_0.975 + z_0.8) * SE`` = 2.8 bootstrap standard errors of the
  difference, the true difference this number of targets and seeds would
  detect at the 5% level four times out of five.

Matrices are ``(seeds, targets)`` of 0/1 outcomes, NaN where a seed lacks a
target (then targets are resampled per seed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

__all__ = ["MDD_FACTOR", "PairedDifference", "outcome_matrix", "paired_difference", "seed_bootstrap"]

#: z_{0.975} + z_{0.80}: the difference detected at alpha 0.05 with power 0.8, in standard errors.
MDD_FACTOR = 1.959964 + 0.841621
TARGET_KEYS = ["object", "scene_id", "im_id", "gt_id"]


def outcome_matrix(rows: pd.DataFrame, col: str, seeds: list | None = None) -> tuple[np.ndarray, list, list]:
    """``(matrix (seeds, targets), seeds, targets)`` of ``col`` (0/1) from result rows.

    ``seeds`` fixes the seed order (and which seeds); targets are sorted. A
    seed without a row for a target gets NaN.
    """
    r = rows.copy()
    r["_seed"] = r["train_seed"].fillna(-1) if "train_seed" in r.columns else -1
    wide = r.pivot_table(index="_seed", columns=TARGET_KEYS, values=col, aggfunc="first")
    if seeds is not None:
        wide = wide.reindex(seeds)
    wide = wide.sort_index(axis=1)
    return wide.to_numpy(np.float64), list(wide.index), list(wide.columns)


def _resampled_mean(m: np.ndarray, rng: np.random.Generator, n_boot: int) -> np.ndarray:
    """``n_boot`` two-level bootstrap replicates of the mean over seeds of the per-seed mean."""
    k, n = m.shape
    si = rng.integers(0, k, size=(n_boot, k))
    if not np.isnan(m).any():
        ti = rng.integers(0, n, size=(n_boot, n))
        # per replicate: rows si, columns ti
        per_seed = m[si[:, :, None], ti[:, None, :]].mean(axis=2)
        return per_seed.mean(axis=1)
    out = np.zeros(n_boot)
    for b in range(n_boot):
        vals = []
        for s in si[b]:
            row = m[s][np.isfinite(m[s])]
            if len(row):
                vals.append(row[rng.integers(0, len(row), size=len(row))].mean())
        out[b] = np.mean(vals) if vals else np.nan
    return out


def seed_bootstrap(groups: list[np.ndarray], seed: int, n_boot: int = 2000) -> tuple[float, float, float, float, int]:
    """Mean over groups (objects) of the mean over seeds of the per-seed pass rate.

    Returns ``(value, ci_low, ci_high, seed_sd, n)`` as fractions (``seed_sd``:
    standard deviation of the per-seed rates, averaged over groups; NaN with
    one seed), ``n`` the outcomes counted.
    """
    groups = [g for g in groups if g.size and np.isfinite(g).any()]
    if not groups:
        return float("nan"), float("nan"), float("nan"), float("nan"), 0
    rng = np.random.default_rng(seed)
    value = float(np.mean([np.nanmean(np.nanmean(g, axis=1)) for g in groups]))
    boots = np.mean([_resampled_mean(g, rng, n_boot) for g in groups], axis=0)
    lo, hi = np.nanpercentile(boots, [2.5, 97.5])
    sds = [np.nanstd(np.nanmean(g, axis=1), ddof=1) for g in groups if g.shape[0] > 1]
    sd = float(np.mean(sds)) if sds else float("nan")
    return value, float(lo), float(hi), sd, int(sum(np.isfinite(g).sum() for g in groups))


@dataclass(frozen=True)
class PairedDifference:
    """A method's pass rate minus pvnet's on the same targets and seeds (fractions)."""

    diff: float
    lo: float
    hi: float
    p: float
    se: float
    n_targets: int
    n_seeds: int

    @property
    def mdd(self) -> float:
        """The minimal detectable difference of this design (:data:`MDD_FACTOR` standard errors)."""
        return MDD_FACTOR * self.se


def paired_difference(a: np.ndarray, b: np.ndarray, seed: int, n_boot: int = 2000) -> PairedDifference:
    """Two-level paired bootstrap of ``mean(a) - mean(b)``: ``a``, ``b`` ``(seeds, targets)``, aligned.

    Seeds are resampled (the same seed index for both, so seed ``s`` of the
    method meets seed ``s`` of pvnet), then targets (the same for both); only
    targets every seed of both has are used. The p-value is two-sided:
    twice the share of replicates on the far side of zero (at least
    ``1 / n_boot``).
    """
    keep = np.isfinite(a).all(axis=0) & np.isfinite(b).all(axis=0)
    a, b = a[:, keep], b[:, keep]
    k, n = a.shape
    if n == 0 or k == 0:
        return PairedDifference(float("nan"), float("nan"), float("nan"), float("nan"), float("nan"), 0, k)
    d = a - b
    rng = np.random.default_rng(seed)
    si = rng.integers(0, k, size=(n_boot, k))
    ti = rng.integers(0, n, size=(n_boot, n))
    boots = d[si[:, :, None], ti[:, None, :]].mean(axis=(1, 2))
    diff = float(d.mean())
    lo, hi = np.percentile(boots, [2.5, 97.5])
    if diff == 0 and not boots.any():
        p = 1.0
    else:
        far = np.mean(boots <= 0) if diff > 0 else np.mean(boots >= 0)
        p = float(min(1.0, max(2 * far, 1.0 / n_boot)))
    return PairedDifference(diff, float(lo), float(hi), p, float(boots.std(ddof=1)), n, k)
