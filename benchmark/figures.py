"""The figures of ``pvbench tables``: accuracy against occlusion, accuracy-threshold curves, overlay grids.

The two plots show each network at its last refinement stage (``pvnet:search``, not also ``pvnet``,
``pvnet:contour``, ``pvnet:joint``); the tables hold every stage.

PNG files written atomically; the same inputs give byte-identical files
(matplotlib's Agg backend without metadata).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from pvbench.dataset.atomic import atomic_write_bytes
from pvbench.workspace import overlays_dir

__all__ = ["final_stages", "methods_in_order", "overlay_folders", "overlay_grid", "plot_curves", "plot_occlusion"]


def _split_stage(label: str) -> tuple[str, str]:
    """A method label without its refinement stage, and the stage (``""`` for PnP's poses):
    ``"pvnet/plain:search@folder"`` -> (``"pvnet/plain@folder"``, ``"search"``), ``"pvnet:full:joint"`` ->
    (``"pvnet:full"``, ``"joint"``); other suffixes (``:full``, ``:first-verified``, ``:onnx``) stay."""
    from pvbench.pvnet.contour import REFINEMENTS

    base, at, folder = label.partition("@")  # "pvnet:search@folder": the folder belongs to the whole label
    parts = base.split(":")
    stages = [p for p in parts[1:] if p in REFINEMENTS and p != "none"]
    kept = [parts[0]] + [p for p in parts[1:] if p not in stages]
    return ":".join(kept) + at + folder, stages[0] if stages else ""


def _stage_rank(stage: str) -> int:
    """The order of a refinement stage (``""``: PnP's poses, first)."""
    from pvbench.pvnet.contour import REFINEMENTS

    return REFINEMENTS.index(stage) if stage in REFINEMENTS else (0 if not stage else len(REFINEMENTS))


def final_stages(labels) -> list[str]:
    """Of ``labels`` (in their order), each network's last refinement stage only: ``pvnet``,
    ``pvnet:contour``, ``pvnet:joint``, ``pvnet:search`` -> ``pvnet:search``. The figures compare
    networks at the pose they end with; every stage stays in the tables."""
    best: dict[str, tuple[int, str]] = {}
    for label in labels:
        unrefined, stage = _split_stage(label)
        if unrefined not in best or _stage_rank(stage) > best[unrefined][0]:
            best[unrefined] = (_stage_rank(stage), label)
    keep = {label for _, label in best.values()}
    return [m for m in labels if m in keep]


def methods_in_order(df: pd.DataFrame) -> list[str]:
    """The ``method`` labels of ``df``: the oracle, then each registered variant followed by its
    controls and filter swaps (``pvnet+vc-head``, ``pvnet-vc/plain``), then the rest by name; each label's
    refined rows follow it in the order of the refinement's stages (``pvnet``, ``pvnet:contour``,
    ``pvnet:joint``, ``pvnet:search``, then ``pvnet+vc-head``...)."""
    import re

    from pvbench.benchmark.tables import method_order

    order = method_order()

    def key(label: str) -> tuple[int, int, str, int, str]:
        unrefined, stage = _split_stage(label)
        base = re.split(r"[/+@]", unrefined, maxsplit=1)[0]
        rank = order.index(base) if base in order else len(order)
        return (rank, 0 if unrefined == base else 1, unrefined, _stage_rank(stage), stage)

    return sorted(df["method"].unique(), key=key)


def _legend(ax, count: int) -> None:
    """The legend beside the axes when it would cover the lines (more than 6 entries), else inside."""
    if count > 6:
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize="small", borderaxespad=0.0)
    elif count:
        ax.legend(fontsize="small")


def _savefig(fig, path: Path) -> None:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata={"Software": None}, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


def plot_occlusion(data: pd.DataFrame, protocol: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = final_stages(methods_in_order(data))
    fig, ax = plt.subplots(figsize=(6, 4))
    for m in methods:
        d = data[data["method"] == m]
        ax.errorbar(d["bin"], d["value"], yerr=[d["value"] - d["ci_lo"], d["ci_hi"] - d["value"]], marker="o", capsize=3, label=m)
    if "targets" in data.columns:  # each bin's size under its label: a bin of 3 targets says little
        bins = data.drop_duplicates("bin")
        ax.set_xticks(range(len(bins)), [f"{b}\n({n} target{'s' if n != 1 else ''})" for b, n in zip(bins["bin"], bins["targets"])])
    ax.set_xlabel("measured occlusion")
    ax.set_ylabel("ADD(-S) accuracy, %")
    ax.set_ylim(-2, 102)
    ax.set_title(f"{protocol}: accuracy against occlusion")
    _legend(ax, len(methods))
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)


def plot_curves(curves: dict, protocol: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = final_stages(list(curves))
    fig, ax = plt.subplots(figsize=(6, 4))
    for m in methods:
        fr, acc = curves[m]
        ax.plot(fr, 100 * acc, label=m)
    ax.axvline(0.1, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("threshold, fraction of the diameter")
    ax.set_ylabel("ADD(-S) accuracy, %")
    ax.set_ylim(-2, 102)
    ax.set_title(f"{protocol}: accuracy-threshold curves")
    _legend(ax, len(methods))
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)


def overlay_folders(results_dir: Path, sub: pd.DataFrame, protocol: str) -> dict[str, list[Path]]:
    """``{method: its models' overlay folders}`` for one protocol's rows, in the tables' method order."""
    folders = {}
    for m in methods_in_order(sub):
        pairs = sub[sub["method"] == m][["variant", "model"]].drop_duplicates().sort_values(["variant", "model"])
        folders[m] = [overlays_dir(results_dir, protocol, v, model) for v, model in pairs.itertuples(index=False)]
    return folders


def overlay_grid(folders: dict[str, list[Path]], path: Path, max_rows: int = 4) -> bool:
    """Compose saved overlays into one grid: a column per method, a row per image name.

    Args:
        folders: ``{method: folders}``; a method's overlay of an image is the
            first of its folders holding that file name (each model saves its
            own objects', under :func:`pvbench.workspace.overlays_dir`).
    """
    import cv2

    names = sorted({p.name for fs in folders.values() for f in fs for p in f.glob("*.png")})[:max_rows]
    if not names:
        return False
    tiles = []
    for name in names:
        row = []
        for fs in folders.values():
            found = next((f / name for f in fs if (f / name).is_file()), None)
            row.append(cv2.imread(str(found)) if found is not None else None)
        shape = next((t.shape for t in row if t is not None), None)
        if shape is None:
            continue
        row = [t if t is not None else np.zeros(shape, np.uint8) for t in row]
        for t, m in zip(row, folders):
            cv2.putText(t, m, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
        tiles.append(np.concatenate(row, axis=1))
    if not tiles:
        return False
    ok, buf = cv2.imencode(".png", np.concatenate(tiles, axis=0))
    atomic_write_bytes(path, buf.tobytes())
    return True
