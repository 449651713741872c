"""The per-target results file written by ``pvbench evaluate`` (CSV).

One row per (variant, object, protocol, image, target). Lengths in metres,
angles in degrees, times in milliseconds unless a column says otherwise. A
target without a pose has ``pose_found = False``, empty errors and every
``*_pass`` False (a miss). Every row carries ``results_format`` so a file from
another pvbench layout is recognised and refused with a clear error.

Format 2 added :data:`FORMAT_2_COLUMNS` (the protocol's reference dataset, the
estimated pose and the method's time per image). A format-1 file is still
read: its rows get the reference dataset of their protocol as registered
(none for a protocol that is not registered), no pose and no time.

Format 3 added :data:`FORMAT_3_COLUMNS`: every finite pose in front of the
camera is scored (``pose_found``), and whether it also passed the
reprojection bound is the diagnostic ``pose_accepted``; ``filter`` is the pixel
filter the votes used, ``method`` the row's label in the tables (the variant,
``variant/filter`` when voted with another variant's filter, ``variant+strategy``
when trained with another strategy than the variant's own) and ``train_seed``
the model's training seed, ``model_notes`` where its training departs from its
papers (a table footnote). Older rows read with ``pose_accepted = pose_found``
(their only poses were accepted ones), an empty ``filter`` and ``method`` (the
tables then label by variant, as before) and no seed.

Format 4 added :data:`FORMAT_4_COLUMNS`, which say where a pose's error lies:
the signed relative depth error, and the scored error of each half of the
estimate with the other half true (the estimated rotation at the true
translation, the estimated translation with the true rotation). Older rows
read with them empty; the tables show "-" for such rows.

Format 5 added :data:`FORMAT_5_COLUMNS`: the pose refinement after PnP
(``refinement``: empty for PnP's own pose; ``contour``, the translation fitted
to the mask's outline; ``contour: kept PnP (why)`` where the fit was refused;
``joint``, rotation and translation fitted to the keypoints and the outline,
or ``joint: kept the contour fit (why)`` / ``joint: kept PnP (why)``; ``search``,
a pose of the rotation search after the joint fit, or ``search: kept the joint fit (why)``).
Older rows read with it empty (their poses are PnP's).

Format 6 added :data:`FORMAT_6_COLUMNS`, which say whether a two-stage model's
first stage found the object: where its first crop was placed (by the
whole-image pass) against the target's true centre and size. Older rows and
whole-image models read with them empty.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from pvbench.dataset.atomic import atomic_write_bytes, atomic_write_text
from pvbench.errors import PvbenchError

RESULTS_FORMAT = 6
#: The formats :func:`read_results` reads.
READABLE_FORMATS = (1, 2, 3, 4, 5, 6)

#: Columns and their meaning.
COLUMNS: dict[str, str] = {
    "results_format": "layout version of this file",
    "pvbench_version": "pvbench version that wrote the row",
    "variant": "network variant, or 'oracle'",
    "model": "model folder name in the workspace",
    "object": "object name",
    "obj_id": "object id",
    "protocol": "protocol name",
    "scene_id": "BOP scene id",
    "im_id": "BOP image id",
    "gt_id": "index of the target in the image",
    "symmetric": "scored with ADD-S",
    "diameter_m": "model diameter (m)",
    "occlusion": "measured occlusion of the target (1 - visib_fract)",
    "pose_found": "a finite pose in front of the camera: scored",
    "reason": "why there is no pose, or why it was not accepted (empty when accepted)",
    "pose_accepted": "the pose also passed the reprojection bound (a diagnostic: every pose is scored)",
    "add_m": "ADD error (m)",
    "adds_m": "ADD-S error (m)",
    "addss_m": "the error the object is scored with: ADD-S if symmetric, else ADD (m)",
    "proj_px": "2D projection error (px)",
    "re_deg": "rotation error (deg)",
    "te_m": "translation error (m)",
    "kp_err_px": "mean keypoint error (px)",
    "mask_iou": "IoU of the predicted and true visible masks",
    "add_pass": "ADD(-S) < 0.1 diameter",
    "proj_pass": "2D projection < 5 px",
    "cm5deg_pass": "under 5 cm and 5 deg",
    "net_ms": "network time per image",
    "vote_ms": "voting time",
    "pnp_ms": "PnP time (and the pose refinement's, where there is one)",
    "other_ms": "everything else: preprocessing, I/O, metrics",
    "device": "where the network ran",
    "reference": "the real dataset whose reported numbers the protocol is tabled beside: LINEMOD, LM-O or empty",
    "R_est": "estimated rotation, model to camera: 9 numbers, row-major, space-separated (empty without a pose)",
    "t_est_m": "estimated translation, model to camera: 3 numbers in metres, space-separated (empty without a pose)",
    "time_s": "wall time of the method on the image (network or oracle, voting, PnP), s; empty when unknown",
    "filter": "the pixel filter the votes used (plain, pvnet-vc, cos-pvnet)",
    "method": "the label in the tables: variant, variant/filter (another filter), variant+strategy (another training)",
    "train_seed": "the model's training seed (empty for the oracle)",
    "model_notes": "where the model's training departs from its papers ('; '-separated), e.g. no ImageNet weights",
    "depth_err_rel": "(estimated - true) distance along the optical axis, over the true one (signed; empty without a pose)",
    "addss_true_t_m": "the scored error (ADD(-S), m) of the estimated rotation at the true translation",
    "addss_true_r_m": "the scored error (ADD(-S), m) of the estimated translation with the true rotation",
    "refinement": "the pose refinement after PnP: empty (none); 'contour', or 'contour: kept PnP (why)' where the fit was "
                  "refused; 'joint', or 'joint: kept the contour fit (why)' / 'joint: kept PnP (why)'; 'search', or "
                  "'search: kept the joint fit (why)'",
    "first_crop_off": "a two-stage model's first crop (placed by the whole-image pass, or by a pose prior): its centre's "
                      "distance from the target's true centre, in the target's projected diameters (empty for "
                      "whole-image models and the oracle)",
    "first_crop_scale": "that crop's projected diameter over the target's true one (1: the training scale)",
}

#: The columns format 1 lacks.
FORMAT_2_COLUMNS: tuple[str, ...] = ("reference", "R_est", "t_est_m", "time_s")
#: The columns formats 1 and 2 lack.
FORMAT_3_COLUMNS: tuple[str, ...] = ("pose_accepted", "filter", "method", "train_seed", "model_notes")
#: The columns formats 1 to 3 lack.
FORMAT_4_COLUMNS: tuple[str, ...] = ("depth_err_rel", "addss_true_t_m", "addss_true_r_m")
#: The columns formats 1 to 4 lack.
FORMAT_5_COLUMNS: tuple[str, ...] = ("refinement",)
#: The columns formats 1 to 5 lack.
FORMAT_6_COLUMNS: tuple[str, ...] = ("first_crop_off", "first_crop_scale")
#: Every column some older format lacks.
NEWER_COLUMNS: tuple[str, ...] = (FORMAT_2_COLUMNS + FORMAT_3_COLUMNS + FORMAT_4_COLUMNS + FORMAT_5_COLUMNS
                                   + FORMAT_6_COLUMNS)
_TEXT_COLUMNS = ("reason", "reference", "R_est", "t_est_m", "filter", "method", "model_notes", "refinement")


def format_vector(values: np.ndarray | None) -> str:
    """``(N,)`` or ``(3, 3)`` numbers -> ``"a b c ..."`` (row-major, 12 significant digits); None -> ``""``."""
    if values is None:
        return ""
    return " ".join(f"{float(v):.12g}" for v in np.asarray(values, dtype=np.float64).ravel())


def parse_vector(text: str, size: int, where: str) -> np.ndarray:
    """``"a b c ..."`` -> ``(size,)`` float64.

    Raises:
        PvbenchError: naming ``where`` when the text is not ``size`` numbers.
    """
    try:
        values = np.array([float(v) for v in str(text).split()], dtype=np.float64)
    except ValueError:
        values = np.zeros(0)
    if values.shape != (size,) or not np.isfinite(values).all():
        raise PvbenchError(f"{where}: '{text}' is not {size} space-separated finite numbers")
    return values


def write_results(path: str | Path, df: pd.DataFrame, compact: bool = False) -> None:
    """Write ``df`` (columns :data:`COLUMNS`) as CSV, atomically, sorted for stable output; gzip-compressed
    where ``path`` ends in ``.gz`` (the same bytes for the same rows: no time stamp in the header).

    ``compact``: a file small enough to keep in a repository (a benchmark part's rows, about a
    third of the compressed full file): numbers to 4 significant digits and the estimated poses
    left out (``R_est``, ``t_est_m`` empty); the pass verdicts are kept as they were decided, so every table's rates are
    the same as from the full file, and the error medians and curves the same to about 0.05%.
    """
    missing = [c for c in COLUMNS if c not in df.columns]
    if missing:
        raise PvbenchError(f"{path}: cannot write results without the columns {', '.join(missing)}")
    df = df[list(COLUMNS)].sort_values(["protocol", "variant", "model", "object", "scene_id", "im_id", "gt_id"], kind="stable")
    if compact:
        df = df.assign(R_est="", t_est_m="")
    text = df.to_csv(index=False, float_format="%.4g" if compact else "%.9g")
    if str(path).endswith(".gz"):
        import gzip

        atomic_write_bytes(path, gzip.compress(text.encode(), compresslevel=9, mtime=0))
    else:
        atomic_write_text(path, text)


#: What names one row: a method's result on one target.
ROW_KEY = ("protocol", "variant", "method", "model", "object", "scene_id", "im_id", "gt_id")
#: What a row measured: two files may both hold a row only where these agree (the oracle, scored in
#: every part of a benchmark run, for example); times and versions may differ.
_MEASURED = ("pose_found", "add_pass", "proj_pass", "cm5deg_pass", "addss_m", "proj_px", "re_deg", "te_m",
             "R_est", "t_est_m")


def read_many(paths: Sequence[str | Path]) -> pd.DataFrame:
    """The rows of several results files as one table, for example the parts of a benchmark that ran on
    other days or machines (each file read by :func:`read_results`).

    A row (:data:`ROW_KEY`) in several files is kept once, from the first, where they agree on what it
    measured (numbers to 0.1%, as a compact file keeps them; a pose left out of a compact file agrees
    with any).

    Raises:
        PvbenchError: no file, or a row two files hold with different results (naming both files, the row
            and the first column that differs).
    """
    paths = [Path(p) for p in paths]
    if not paths:
        raise PvbenchError("no results file given")
    frames = [read_results(p).assign(_file=i) for i, p in enumerate(paths)]
    if len(frames) == 1:
        return frames[0].drop(columns="_file")
    df = pd.concat(frames, ignore_index=True)
    key = list(ROW_KEY)
    dup = df.duplicated(key, keep=False)
    if dup.any():
        first = df[dup].groupby(key, sort=False, dropna=False).head(1).set_index(key)
        for _, row in df[dup & df.duplicated(key, keep="first")].iterrows():
            ref = first.loc[tuple(row[c] for c in key)]
            for c in _MEASURED:
                a, b = ref[c], row[c]
                if c in ("R_est", "t_est_m") and "" in (a, b):  # a compact file keeps no pose
                    continue
                if not (a == b or (pd.isna(a) and pd.isna(b)) or (isinstance(a, float) and np.isclose(a, b, rtol=1e-3))):
                    name = ", ".join(f"{k}={row[k]}" for k in ("protocol", "method", "model", "object", "im_id", "gt_id"))
                    raise PvbenchError(
                        f"{paths[int(ref['_file'])]} and {paths[int(row['_file'])]} both hold the row {name}, with "
                        f"different results ({c}: {a} against {b}); drop one of the files or re-run its evaluation")
        df = df[~df.duplicated(key, keep="first")]
    # the order of one file that holds them all (write_results'), so that the tables are the same
    df = df.sort_values(["protocol", "variant", "model", "object", "scene_id", "im_id", "gt_id"], kind="stable")
    return df.drop(columns="_file").reset_index(drop=True)


def read_results(path: str | Path) -> pd.DataFrame:
    """Read a results CSV, refusing another layout or missing columns."""
    path = Path(path)
    if not path.is_file():
        raise PvbenchError(f"{path}: results file not found (run `pvbench evaluate` first)")
    try:
        df = pd.read_csv(path, keep_default_na=True)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise PvbenchError(f"{path}: not a readable results CSV ({exc})") from None
    missing = [c for c in COLUMNS if c not in df.columns and c not in NEWER_COLUMNS]
    if missing:
        raise PvbenchError(f"{path}: missing columns {', '.join(missing)}; expected the columns pvbench evaluate writes")
    try:
        formats = sorted(set(df["results_format"].dropna().astype(int)))
    except (TypeError, ValueError):
        formats = sorted(set(df["results_format"].astype(str)))
    if not formats or not set(formats) <= set(READABLE_FORMATS):
        versions = ", ".join(sorted(set(df["pvbench_version"].astype(str))))
        raise PvbenchError(
            f"{path}: results format {formats} (pvbench {versions}) is not one this pvbench "
            f"reads ({', '.join(map(str, READABLE_FORMATS))}); re-run `pvbench evaluate`"
        )
    for version, added in ((2, FORMAT_2_COLUMNS), (3, FORMAT_3_COLUMNS), (4, FORMAT_4_COLUMNS), (5, FORMAT_5_COLUMNS),
                          (6, FORMAT_6_COLUMNS)):
        lacking = [c for c in added if c not in df.columns]
        if lacking and max(formats) >= version:
            raise PvbenchError(f"{path}: results format {max(formats)} without the columns {', '.join(lacking)}")
    newer = [c for c in NEWER_COLUMNS if c not in df.columns]
    for c in newer:
        df[c] = np.nan
    old = pd.to_numeric(df["results_format"], errors="coerce") == 1
    for c in _TEXT_COLUMNS:
        df[c] = df[c].astype(object).where(df[c].notna(), "").astype(str)
    df["time_s"] = pd.to_numeric(df["time_s"], errors="coerce")
    for c in ("train_seed", *FORMAT_4_COLUMNS, *FORMAT_6_COLUMNS):
        df[c] = pd.to_numeric(df[c], errors="coerce")
    unset = old & (df["reference"] == "")
    if unset.any():
        df.loc[unset, "reference"] = df.loc[unset, "protocol"].map(_registered_reference)
    if "pose_accepted" in newer:
        df["pose_accepted"] = df["pose_found"]
    for c in ("pose_found", "pose_accepted", "add_pass", "proj_pass", "cm5deg_pass", "symmetric"):
        df[c] = df[c].astype(str).str.lower().isin(["true", "1"])
    return df


def _registered_reference(protocol: str) -> str:
    from pvbench.benchmark.protocols import registered_reference

    return registered_reference(str(protocol)) or ""


def protocol_references(df: pd.DataFrame, where: str | Path = "results") -> dict[str, str | None]:
    """``{protocol: reference dataset or None}`` from the rows' ``reference`` column.

    Ordered as the tables list protocols: the registered ones in registration
    order, then the others by name.

    Raises:
        PvbenchError: naming ``where`` and the protocol when its rows disagree.
    """
    from pvbench.benchmark.protocols import PROTOCOLS

    refs: dict[str, str | None] = {}
    for protocol, group in df.groupby("protocol", sort=True):
        values = sorted(set(group["reference"].astype(str)))
        if len(values) > 1:
            shown = ", ".join(v or "(none)" for v in values)
            raise PvbenchError(f"{where}: protocol '{protocol}' has rows with different reference datasets ({shown}); "
                               "evaluate it again with one --bop-reference")
        refs[str(protocol)] = values[0] or None
    order: Sequence[str] = [p for p in PROTOCOLS.names() if p in refs] + sorted(p for p in refs if p not in PROTOCOLS)
    return {p: refs[p] for p in order}
