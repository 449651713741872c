"""Results in the BOP19 format, which bop_toolkit scores (VSD, MSSD, MSPD, AR).

``pvbench evaluate`` writes, next to ``results.csv``, one CSV per method and
protocol into ``results/bop19/`` (:func:`pvbench.workspace.bop19_dir`), with
one line per estimate that has a pose::

    scene_id,im_id,obj_id,score,R,t,time
    9000,0,9,1,0.36 -0.93 0.01 ... (9 numbers),12.5 -40.1 702.3,0.081250

* ``R``: the estimated rotation (model to camera), 9 numbers, row-major,
  space-separated; ``t``: the translation, 3 numbers in millimetres.
* ``score``: 1 for every estimate (pvbench's methods give one estimate per
  target and no confidence).
* ``time``: the method's wall time on the image in seconds, the same for every
  estimate of one image; -1 when unknown. A network model predicts all its
  objects in one pass, so it counts once per image (the mean over the
  per-object evaluations that repeated it); the oracle runs once per target,
  so its times add up; a method made of several models adds their times.

The folder mirrors ``results.csv``: its ``pvbench-*`` files are written
again from every row after each evaluation, and removed when no row of theirs
has a pose any more. File names follow BOP: ``METHOD_DATASET-SPLIT.csv``.

* ``METHOD`` (no underscore): ``pvbench-<variant>``, e.g. ``pvbench-cos-pvnet``;
  ``pvbench-<model folder>`` when one variant has several models for one
  object of the protocol; :data:`ORACLE_METHOD` (``pvbench-oracle-gtfield``)
  for the ground-truth-field oracle, which sees the true mask and pose: an
  upper bound, not a method to compare with.
* ``DATASET`` (no ``-`` or ``_``): for real BOP data (``--bop-dir``) the BOP
  name of its reference dataset, ``lmo`` (LM-O) or ``lm`` (LINEMOD), or the
  folder's name without ``bop-``, ``-`` and ``_`` when it has none; for
  pvbench's own protocols ``pvbench`` + the protocol's name without ``-`` and
  ``_``, e.g. ``pvbenchlmo``, ``pvbenchrobotland``.
* ``SPLIT``: the split evaluated (``_`` written as ``-``), ``test`` for
  pvbench's protocols.

Scene ids: real BOP data keeps its own. Each object's test set of a pvbench
protocol is a dataset of its own (``protocols/<protocol>/<object>/``), so to
keep images of different objects apart the file's ``scene_id`` is
``1000 * obj_id + scene_id`` (:func:`bop_scene_id`), and ``im_id`` is the
image's id in that folder.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path

import pandas as pd

from pvbench.benchmark.results import parse_vector
from pvbench.dataset.atomic import atomic_write_text
from pvbench.workspace import bop19_dir

HEADER = "scene_id,im_id,obj_id,score,R,t,time"
ORACLE_METHOD = "pvbench-oracle-gtfield"
#: ``scene_id`` in a pvbench protocol's file: ``SCENE_STRIDE * obj_id + scene_id``.
SCENE_STRIDE = 1000

_BOP_NAMES = {"LM-O": "lmo", "LINEMOD": "lm"}


def method_name(variant: str, model: str | None = None) -> str:
    """``METHOD`` of a variant (or of one model folder of it): no underscore, no space."""
    if variant == "oracle":
        return ORACLE_METHOD
    name = (model if model is not None else variant).replace("/", ".")
    return "pvbench-" + re.sub(r"[^A-Za-z0-9+.-]", "-", name)


def is_pvbench_protocol(protocol: str) -> bool:
    """A protocol pvbench renders (registered), as opposed to real BOP data."""
    from pvbench.benchmark.protocols import PROTOCOLS

    return protocol in PROTOCOLS


def dataset_name(protocol: str, reference: str | None) -> str:
    """``DATASET`` of a protocol's file: no ``-``, no ``_`` (see the module docstring)."""
    if is_pvbench_protocol(protocol):
        return "pvbench" + re.sub(r"[-_\s]", "", protocol.lower())
    if reference in _BOP_NAMES:
        return _BOP_NAMES[reference]
    base = protocol.lower().removeprefix("bop-")
    return re.sub(r"[-_\s]", "", base) or "bop"


def bop_scene_id(protocol: str, obj_id: int, scene_id: int) -> int:
    """The file's ``scene_id`` of a target (see the module docstring)."""
    return SCENE_STRIDE * int(obj_id) + int(scene_id) if is_pvbench_protocol(protocol) else int(scene_id)


def _methods(sub: pd.DataFrame) -> pd.Series:
    """``METHOD`` of each row of one protocol: per method label (the variant, ``variant/filter``,
    ``variant+strategy``; the variant for older rows), with the model folder where one label has
    several models per object."""
    given = sub["method"].astype(str) if "method" in sub.columns else pd.Series("", index=sub.index)
    label = given.where((given != "") & (sub["variant"] != "oracle"), sub["variant"])
    several = sub.assign(_l=label).groupby(["_l", "object"])["model"].nunique().groupby(level="_l").max() > 1
    names = []
    for lab, v, m in zip(label, sub["variant"], sub["model"]):
        if v == "oracle":
            names.append(ORACLE_METHOD)
        elif several.get(lab, False):
            names.append(method_name(v, m if lab == v else f"{m}.{lab.removeprefix(v)}"))
        else:
            names.append(method_name(v, lab))
    return pd.Series(names, index=sub.index)


def _image_times(rows: pd.DataFrame, oracle: bool) -> pd.Series:
    """Seconds per image ``(scene, im_id)`` of one method; -1 where unknown."""
    per_call = rows.groupby(["bop_scene", "im_id", "model", "object"])["time_s"].agg(lambda x: x.mean(skipna=False))
    if oracle:
        per_image = per_call.groupby(level=["bop_scene", "im_id"]).agg(lambda x: x.sum(skipna=False))
    else:
        per_model = per_call.groupby(level=["bop_scene", "im_id", "model"]).agg(lambda x: x.mean(skipna=False))
        per_image = per_model.groupby(level=["bop_scene", "im_id"]).agg(lambda x: x.sum(skipna=False))
    return per_image.where(per_image.notna() & (per_image >= 0), -1.0)


def _line(row: pd.Series, time_s: float, where: str) -> str:
    R = parse_vector(row["R_est"], 9, f"{where}: R_est of {row['object']} in image {row['im_id']}")
    t_mm = 1000.0 * parse_vector(row["t_est_m"], 3, f"{where}: t_est_m of {row['object']} in image {row['im_id']}")
    time_text = "-1" if time_s < 0 else f"{time_s:.6f}"
    return (f"{int(row['bop_scene'])},{int(row['im_id'])},{int(row['obj_id'])},1,"
            f"{' '.join(f'{v:.12g}' for v in R)},{' '.join(f'{v:.12g}' for v in t_mm)},{time_text}")


def bop19_files(results: pd.DataFrame, splits: Mapping[str, str] | None = None,
                where: str | Path = "results") -> dict[str, str]:
    """``{file name: CSV text}``, one per method and protocol with at least one pose.

    Args:
        results: rows as :func:`pvbench.benchmark.results.read_results` returns them.
        splits: the split of each real BOP protocol (default ``test``).
        where: the results file, for messages.
    """
    from pvbench.benchmark.results import protocol_references

    refs = protocol_references(results, where)
    files: dict[str, str] = {}
    for protocol, sub in results.groupby("protocol", sort=True):
        sub = sub.assign(method=_methods(sub),
                         bop_scene=[bop_scene_id(protocol, o, s) for o, s in zip(sub["obj_id"], sub["scene_id"])])
        split = (splits or {}).get(protocol, "test").replace("_", "-")
        dataset = dataset_name(protocol, refs[protocol])
        for method, rows in sub.groupby("method", sort=True):
            times = _image_times(rows, oracle=method == ORACLE_METHOD)
            posed = rows[rows["pose_found"] & (rows["R_est"] != "")]
            if posed.empty:
                continue
            posed = posed.sort_values(["bop_scene", "im_id", "obj_id", "gt_id"], kind="stable")
            lines = [HEADER] + [_line(r, float(times[(r["bop_scene"], r["im_id"])]), f"{where}, {protocol}")
                                for _, r in posed.iterrows()]
            files[f"{method}_{dataset}-{split}.csv"] = "\n".join(lines) + "\n"
    return files


def write_bop19(results: pd.DataFrame, results_dir: Path, splits: Mapping[str, str] | None = None,
                where: str | Path = "results") -> list[Path]:
    """Write :func:`bop19_files` into :func:`pvbench.workspace.bop19_dir` of ``results_dir``; the paths written.

    The folder mirrors ``results``: a ``pvbench-*.csv`` file there that
    ``results`` no longer gives (its rows replaced by rows without a pose) is
    removed; other files are left alone.
    """
    out = bop19_dir(results_dir)
    files = bop19_files(results, splits, where)
    for stale in sorted(out.glob("pvbench-*_*.csv")) if out.is_dir() else []:
        if stale.name not in files:
            stale.unlink()
    written = []
    for name, text in files.items():
        atomic_write_text(out / name, text)
        written.append(out / name)
    return written

