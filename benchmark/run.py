"""``pvbench evaluate``'s whole run: models x protocols -> results.csv and BOP19 CSVs.

:func:`evaluate_protocols` scores every trained model under
``<workspace>/models/`` on every protocol that contains its object, plus the
oracle. Missing test sets are rendered first (:func:`pvbench.workspace.protocol_dir`,
the same images every time). Rows go to ``<results>/results.csv`` (rows of
models, objects and protocols evaluated again are replaced, others kept),
and every method's estimates to ``<results>/bop19/`` (:mod:`pvbench.benchmark.bop19`).

With ``bop_dir`` (a real LINEMOD / LM-O dataset in BOP format) only that set
is evaluated, unless ``protocols`` names more.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from pvbench import workspace
from pvbench.benchmark.protocols import AUTO, Protocol, bop_protocol, parse_protocols, parse_reference
from pvbench.errors import PvbenchError

__all__ = ["EvaluationSummary", "evaluate_protocols", "parse_reference"]


@dataclass
class EvaluationSummary:
    """What :func:`evaluate_protocols` did.

    Attributes:
        rows: the rows of this run (columns :data:`~pvbench.benchmark.results.COLUMNS`).
        results_file: the results CSV written (this run's rows and the kept older ones).
        bop19_files: the BOP19 CSVs written.
        skipped: ``protocol/object (why)`` for what was not evaluated.
        notes: things the user should know (an unreadable older results file replaced).
    """

    rows: pd.DataFrame
    results_file: Path
    bop19_files: list[Path] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def report(self) -> str:
        """Per protocol, model and method label: targets, ADD(-S) %, 2D %, images/s and the share outside the network."""
        lines = [*(f"note: {n}" for n in self.notes), "",
                 f"{'protocol':16s} {'model':28s} {'method':16s} {'targets':>7s} {'ADD(-S)%':>8s} {'2D%':>6s} "
                 f"{'img/s':>6s} {'outside net':>11s}"]
        for (protocol, model, method), g in self.rows.groupby(["protocol", "model", "method"], sort=True):
            per_image = g.drop_duplicates(["object", "scene_id", "im_id"])
            total = per_image[["net_ms", "vote_ms", "pnp_ms", "other_ms"]].sum(axis=1).mean()
            outside = 1 - per_image["net_ms"].mean() / total if total > 0 else float("nan")
            lines.append(f"{protocol:16s} {model:28s} {method:16s} {len(g):7d} {100 * g['add_pass'].mean():8.1f} "
                         f"{100 * g['proj_pass'].mean():6.1f} {1000 / total:6.1f} {100 * outside:10.0f}%")
        lines += [f"skipped: {s}" for s in self.skipped]
        bop = f"; BOP19 CSVs in {self.bop19_files[0].parent}" if self.bop19_files else ""
        lines += ["", f"{len(self.rows)} rows -> {self.results_file}{bop}; run `pvbench tables` for the tables"]
        return "\n".join(lines)


@dataclass(frozen=True)
class _Model:
    folder: Path
    variant: str
    objects: tuple[str, ...]
    ids: dict[str, int]


def _select_models(root: Path, variants: Sequence[str] | None, names: Sequence[str] | None = None) -> list[_Model]:
    from pvbench.pvnet.checkpoint import discover_models, load_checkpoint
    from pvbench.pvnet.registry import list_variants

    folders = discover_models(root)
    if not folders:
        raise PvbenchError(
            f"no trained model in {workspace.models_dir(root)}; train one first, e.g. "
            "`pvbench train --variant pvnet --objects duck --data DIR` (see `pvbench train --help`)"
        )
    if names:
        by_name = {f.name: f for f in folders}
        missing = [n for n in names if n not in by_name]
        if missing:
            raise PvbenchError(f"no model named {', '.join(missing)} in {workspace.models_dir(root)}; "
                               f"models there: {', '.join(sorted(by_name))}")
        folders = [by_name[n] for n in dict.fromkeys(names)]
    unknown = [v for v in variants or () if v not in list_variants()]
    if unknown:
        raise PvbenchError(f"unknown variant {', '.join(unknown)}; known variants: {', '.join(list_variants())}")
    models = []
    for folder in folders:
        meta = load_checkpoint(folder).meta
        if not variants or meta.variant in variants:
            models.append(_Model(folder, meta.variant, tuple(meta.object_names()), {o.name: o.id for o in meta.objects}))
    if not models:
        raise PvbenchError(f"no trained model of variant {', '.join(variants or ())} in {workspace.models_dir(root)}")
    return models


def _select_objects(models: list[_Model], objects: Sequence[str] | None) -> list[str]:
    trained = sorted({o for m in models for o in m.objects})
    if not objects:
        return trained
    chosen = [o.strip().lower() for o in objects if o.strip()]
    missing = [o for o in chosen if o not in trained]
    if missing:
        raise PvbenchError(f"no trained model for {', '.join(missing)}; trained objects: {', '.join(trained) or 'none'}")
    return chosen


def _select_protocols(names: Sequence[str] | None, bop_dir: Path | None, bop_split: str,
                      bop_reference: str | None) -> list[Protocol]:
    """The named protocols (all registered ones unless a BOP folder is given), then the BOP folder's."""
    protocols = parse_protocols(names) if names or bop_dir is None else []
    if bop_dir is not None:
        protocols.append(bop_protocol(bop_dir, bop_split, bop_reference))
    return protocols


def _check_filters(pixel_filter: str | None, also: Sequence[str]) -> tuple[str | None, tuple[str, ...]]:
    """Validated ``(override, ablation filters)``: registered pixel-filter names."""
    from pvbench.pvnet.filters import PIXEL_FILTERS

    names = [n for n in (pixel_filter, *also) if n]
    unknown = [n for n in names if n not in PIXEL_FILTERS]
    if unknown:
        raise PvbenchError(f"unknown pixel filter {', '.join(unknown)}; known: {', '.join(PIXEL_FILTERS)}")
    return pixel_filter, tuple(dict.fromkeys(n for n in also if n))


def _predictors(folder: Path, device: str | None, pixel_filter: str | None, also: tuple[str, ...],
                pipeline: str = "auto", first_pass_mask: str = "all", refine: str = "none",
                choice_mask: str = "auto") -> list:
    """The model's predictor: its own filter (or ``pixel_filter``), plus the ablation filters it supports,
    all voting on one network run per image.

    A predictor keeps no state between images (voting reseeds on every call), so one process loads
    each model once and scores every protocol with it (a checkpoint written since is loaded again).
    """
    ckpt = folder / "checkpoint.pt"
    stamp = (ckpt.stat().st_mtime_ns, ckpt.stat().st_size) if ckpt.is_file() else None
    return [_predictor(folder.resolve(), stamp, device, pixel_filter, also, pipeline, first_pass_mask, refine,
                       choice_mask)]


@functools.lru_cache(maxsize=8)
def _predictor(folder: Path, stamp: tuple[int, int] | None, device: str | None, pixel_filter: str | None,
               also: tuple[str, ...], pipeline: str, first_pass_mask: str, refine: str = "none",
               choice_mask: str = "auto"):
    from pvbench.pvnet.predict import Predictor

    return Predictor(folder, device=device, pixel_filter=pixel_filter, also_filters=also, pipeline=pipeline,
                     first_pass_mask=first_pass_mask, refine=refine, choice_mask=choice_mask)


def _scene_available(scene: str) -> bool:
    from pvbench.render.scenes import SCENES

    return scene in SCENES


def _merge(path: Path, rows: pd.DataFrame, notes: list[str]) -> pd.DataFrame:
    """``rows`` plus the rows of ``path`` for other (protocol, model, object) keys."""
    from pvbench.benchmark.results import COLUMNS, read_results

    if not path.is_file():
        return rows
    try:
        old = read_results(path)
    except PvbenchError as exc:
        notes.append(f"replacing {path}: {exc}")
        return rows
    done = set(zip(rows["protocol"], rows["model"], rows["object"]))
    keep = [key not in done for key in zip(old["protocol"], old["model"], old["object"])]
    return pd.concat([old[keep][list(COLUMNS)], rows[list(COLUMNS)]], ignore_index=True)


def evaluate_protocols(
    *,
    variants: Sequence[str] | None = None,
    objects: Sequence[str] | None = None,
    protocols: Sequence[str] | None = None,
    count: int | None = None,
    model_names: Sequence[str] | None = None,
    bop_dir: Path | None = None,
    bop_split: str = "test",
    bop_reference: str | None = AUTO,
    root: Path | None = None,
    out: Path | None = None,
    device: str | None = None,
    oracle: bool = True,
    overlays: int = 4,
    workers: int = 1,
    backend: str = "auto",
    rerender: bool = False,
    pixel_filter: str | None = None,
    pipeline: str = "auto",
    first_pass_mask: str = "all",
    refine: str = "none",
    choice_mask: str = "auto",
    also_filters: Sequence[str] = ("plain",),
    executor: str = "local",
    ray_address: str | None = None,
    resume: bool = False,
) -> EvaluationSummary:
    """Score the trained models (and the oracle) on the protocols; write the results.

    Args:
        variants, objects, protocols: names to narrow the run to (None: every
            trained variant and object; every registered protocol, or only the
            BOP folder's when ``bop_dir`` is given).
        count: test images per object and protocol (None: the protocol's own).
        model_names: model folders (their names under the workspace's
            ``models/``) to evaluate, None: all; rows of the others already
            in the results file are kept.
        bop_dir, bop_split: a real BOP dataset to evaluate on, and its split.
        bop_reference: its reference dataset: ``"LINEMOD"``, ``"LM-O"``, None
            (none) or :data:`~pvbench.benchmark.protocols.AUTO` (from its labels).
        root: the workspace (None: :func:`pvbench.workspace.root`).
        out: the results folder (None: :func:`pvbench.workspace.results_dir`).
        device: where the networks run (None: CUDA when available).
        oracle: also score the ground-truth-field oracle.
        overlays: qualitative overlays saved per model and protocol.
        workers, backend, rerender: for rendering missing test sets
            (``rerender``: replace a set rendered with other settings).
        pixel_filter: vote every model with this pixel filter instead of its
            variant's own (rows labelled ``variant/filter``).
        also_filters: ablation rows: each model is also scored with each of
            these filters that differs from the one it votes with and that its
            outputs support (``pvnet-vc/plain``: the same network, every pixel voting).
        pipeline: ``"auto"`` (each model's own: two stages for a model
            trained on object-centric crops), ``"two-stage"`` or ``"full"``
            (:class:`~pvbench.pvnet.predict.Predictor`); a pipeline other
            than the model's own is labelled ``:pipeline``.
        first_pass_mask: which pixels of a two-stage model's whole-image
            pass place its crop (:class:`~pvbench.pvnet.predict.Predictor`);
            other than ``"all"``, rows are labelled ``:first-MODE``.
        refine: ``"contour"``: each two-stage model's translation refined by
            its mask's outline (:mod:`pvbench.pvnet.contour`), rows labelled
            ``:contour``, and the same poses before the refinement scored too
            (the rows without the suffix); ``"joint"``: rotation and
            translation fitted to the keypoints and the outline together
            (:mod:`pvbench.pvnet.joint`), rows ``:joint``, with its first
            stage (``:contour``) and PnP's poses scored beside it;
            ``"search"``: the joint fit, then a wider rotation search scored
            by the predicted mask (:mod:`pvbench.pvnet.search`), rows
            ``:search``, with ``:joint``, ``:contour`` and PnP's rows beside
            it. A model without the two-stage pipeline is refused.
        choice_mask: the mask the rotation search chooses by: ``"auto"`` (a
            network's amodal mask where it predicts one, else its visible
            mask), ``"visible"`` (an amodal network's search rows then
            labelled ``:visible-choice``) or ``"amodal"``.
        executor, ray_address: ``"ray"`` scores each model and the oracle on
            each protocol and object as one Ray task (on the cluster at
            ``ray_address``, or a local instance with ``workers`` CPUs); the
            results file is the same as a local run's (timings aside).
        resume: take the rows of every unit (one model, or the oracle, on one
            protocol and object) that an interrupted run with the same
            settings, test sets and model files finished, instead of scoring
            it again. Each unit's rows wait in ``out/partial/`` from the moment
            it finishes until a run writes the results file
            (:data:`PARTIAL_DIR`).

    Raises:
        PvbenchError: bad names or numbers, no model, nothing to evaluate.
    """
    from pvbench.benchmark.bop19 import write_bop19
    from pvbench.benchmark.results import write_results

    if executor not in ("local", "ray"):
        raise PvbenchError(f"--executor must be local or ray, got {executor!r}")
    if executor == "ray":
        from pvbench.ray_support import check_reachable, import_ray

        import_ray()
        if ray_address:
            check_reachable(ray_address)
    if count is not None and count < 1:
        raise PvbenchError(f"--count must be >= 1, got {count}")
    if overlays < 0:
        raise PvbenchError(f"--overlays must be >= 0, got {overlays}")
    if bop_dir is None and bop_reference != AUTO:
        raise PvbenchError("--bop-reference says which papers' numbers a --bop-dir dataset is tabled beside; give --bop-dir too")
    root = workspace.root() if root is None else Path(root)
    out = workspace.results_dir(root) if out is None else Path(out)
    models = _select_models(root, variants, model_names)
    chosen = _select_objects(models, objects)
    selected = _select_protocols(protocols, bop_dir, bop_split, bop_reference)
    filters = _check_filters(pixel_filter, also_filters)
    explicit = bool(protocols) and bool(objects)
    all_rows: list[dict] = []
    skipped: list[str] = []
    jobs: list[_Job] = []
    for protocol in selected:
        if protocol.scene != "object" and not _scene_available(protocol.scene):
            skipped.append(f"{protocol.name} (the {protocol.scene} scene is not available)")
            continue
        jobs += _protocol_jobs(protocol, chosen, models, explicit, skipped, count=count, root=root, workers=workers,
                               backend=backend, rerender=rerender)
    from pvbench.pvnet.predict import FIRST_PASS_MASKS

    if first_pass_mask not in FIRST_PASS_MASKS:
        raise PvbenchError(f"--first-pass-mask must be one of {', '.join(FIRST_PASS_MASKS)}, got {first_pass_mask!r}")
    from pvbench.pvnet.contour import REFINEMENTS

    if refine not in REFINEMENTS:
        raise PvbenchError(f"--refine must be one of {', '.join(REFINEMENTS)}, got {refine!r}")
    from pvbench.pvnet.predict import CHOICE_MASKS

    if choice_mask not in CHOICE_MASKS:
        raise PvbenchError(f"--choice-mask must be one of {', '.join(CHOICE_MASKS)}, got {choice_mask!r}")
    kw = dict(count=count, out=out, device=device, overlays=overlays, filters=filters, pipeline=pipeline,
              first_pass_mask=first_pass_mask, refine=refine, choice_mask=choice_mask)
    units = _units(jobs, oracle)
    partial = out / PARTIAL_DIR
    data_stamps: dict[tuple[str, str], list] = {}  # each test set's files hashed once, whatever its units
    for job, _ in units:
        if (str(job.data_root), job.data_split) not in data_stamps:
            data_stamps[str(job.data_root), job.data_split] = _data_stamps(job)
    saves = [partial / _unit_file(job, model, kw, data_stamps[str(job.data_root), job.data_split])
             for job, model in units]
    per_unit: dict[int, list[dict]] = {}
    notes: list[str] = []
    if resume:
        for i, path in enumerate(saves):
            rows_i = _read_unit(path, notes)
            if rows_i is not None:
                per_unit[i] = rows_i
        if per_unit:
            notes.append(f"resumed: {len(per_unit)} of {len(units)} units (a model or the oracle on one protocol and "
                         f"object) from an interrupted run ({partial})")
    todo = [i for i in range(len(units)) if i not in per_unit]
    if executor == "ray":
        per_unit.update(zip(todo, _run_units_on_ray([units[i] for i in todo], [saves[i] for i in todo], ray_address,
                                                    workers, **kw)))
    else:
        for i in todo:
            job, model = units[i]
            per_unit[i] = _run_job(job, model, oracle=model is None, save_to=saves[i], **kw)
    for i in range(len(units)):
        all_rows += per_unit[i]
    if not all_rows:
        raise PvbenchError("nothing was evaluated: " + ("; ".join(skipped) or "no protocol applies to the trained objects"))
    rows = pd.DataFrame(all_rows)
    path = out / workspace.results_file(root).name
    merged = _merge(path, rows, notes)
    write_results(path, merged)
    splits = {p.name: p.bop_split for p in selected if p.is_real}
    bop_files = write_bop19(merged, out, splits, where=path)
    if partial.is_dir():  # the results file holds this run's units now; an older interrupted run's are void
        for f in partial.glob("*.pkl"):
            f.unlink()
        if not any(partial.iterdir()):
            partial.rmdir()
    return EvaluationSummary(rows, path, bop_files, skipped, notes)


@dataclass(frozen=True)
class _Job:
    """One object under one protocol: its test set and the models to score on it."""

    protocol: str
    reference: str | None
    data_root: Path
    data_split: str
    obj_id: int
    models: tuple[tuple[str, str, Path], ...]  # (variant, model name, folder)


def _protocol_jobs(protocol: Protocol, objects: list[str], models: list[_Model], explicit: bool,
                   skipped: list[str], *, count: int | None, root: Path, workers: int, backend: str,
                   rerender: bool) -> list[_Job]:
    """The jobs of every chosen object under one protocol, its test sets rendered (``skipped`` gets what does not apply)."""
    from pvbench.dataset.reader import BopDataset
    from pvbench.objects import LINEMOD_IDS

    present: dict[str, int] = {}
    if protocol.is_real:
        real = BopDataset(protocol.bop_dir, protocol.bop_split)
        present = {real.models.info(i).name: i for i in real.object_ids()}
    jobs: list[_Job] = []
    for obj in objects:
        obj_id = LINEMOD_IDS.get(obj) or next(m.ids[obj] for m in models if obj in m.ids)
        if protocol.is_real:
            if obj not in present:
                if explicit:
                    raise PvbenchError(f"{protocol.bop_dir} has no {obj}; it contains: {', '.join(sorted(present))}")
                skipped.append(f"{protocol.name}/{obj} (not in the dataset)")
                continue
            data_root, split = Path(protocol.bop_dir), protocol.bop_split
        else:
            if obj not in protocol.objects:
                if explicit:
                    protocol.check_object(obj)  # raises with the list of the protocol's objects
                skipped.append(f"{protocol.name}/{obj} (not in the protocol)")
                continue
            data_root = protocol.render_test_set(obj, obj_id, count, root=root, workers=workers, backend=backend,
                                                 rerender=rerender)
            split = "test"
        jobs.append(_Job(protocol.name, protocol.reference_dataset, data_root, split, obj_id,
                         tuple((m.variant, m.folder.name, m.folder) for m in models if obj in m.objects)))
    return jobs


#: the results folder's sub-folder where each finished unit's rows wait for the results file (``resume``)
PARTIAL_DIR = "partial"


def _units(jobs: list[_Job], oracle: bool) -> list[tuple[_Job, tuple[str, str, Path] | None]]:
    """The run's units, in the order of its rows: per job each model, then the oracle (``model`` None)."""
    units: list[tuple[_Job, tuple[str, str, Path] | None]] = []
    for job in jobs:
        units += [(job, m) for m in job.models]
        if oracle:
            units.append((dataclasses.replace(job, models=()), None))
    return units


def _stamps(paths) -> list:
    """``[name, sha1 of its bytes]`` of each existing file, ``[name, size, mtime_ns]`` for a checkpoint (``.pt``):
    what tells a changed file from the one scored. (Contents for the labels and manifests, which a render of a
    complete set rewrites unchanged; the file's stamp for a checkpoint, which nothing rewrites.)"""
    import hashlib

    out = []
    for f in sorted(Path(p) for p in paths):
        if not f.is_file():
            continue
        if f.suffix == ".pt":
            st = f.stat()
            out.append([str(f), st.st_size, st.st_mtime_ns])
        else:
            out.append([str(f), hashlib.sha1(f.read_bytes()).hexdigest()])
    return out


def _data_stamps(job: _Job) -> list:
    """:func:`_stamps` of a job's test set: its manifest (when pvbench rendered it) and its labels."""
    root = Path(job.data_root)
    return _stamps([root / "pvbench_manifest.json", *(root / job.data_split).glob("*/scene_gt.json")])


def _unit_file(job: _Job, model: tuple[str, str, Path] | None, kw: dict, data: list) -> str:
    """The file name of a unit's saved rows: its names, and a hash of everything its rows depend on (the
    version, the test set's files (``data``: their :func:`_stamps`), the model's files, the settings), so
    that only the same unit resumes."""
    import hashlib
    import json

    from pvbench import __version__

    root = Path(job.data_root)
    identity = {
        "pvbench": __version__, "protocol": job.protocol, "reference": job.reference, "data_root": str(root.resolve()),
        "split": job.data_split, "obj_id": job.obj_id, "data": data,
        "model": None if model is None else [model[0], model[1], str(Path(model[2]).resolve()),
                                             _stamps([*Path(model[2]).glob("*.json"), *Path(model[2]).glob("*.pt")])],
        "settings": {k: kw[k] for k in ("count", "device", "overlays", "filters", "pipeline", "first_pass_mask",
                                        "refine", "choice_mask")},
    }
    key = hashlib.sha1(json.dumps(identity, sort_keys=True, default=str).encode()).hexdigest()[:16]
    return f"{job.protocol}-obj{job.obj_id}-{'oracle' if model is None else model[1]}-{key}.pkl"


def _save_unit(path: Path, rows: list[dict]) -> None:
    import pickle

    from pvbench.dataset.atomic import atomic_write_bytes

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, pickle.dumps({"format": 1, "rows": rows}, protocol=4))


def _read_unit(path: Path, notes: list[str]) -> list[dict] | None:
    """A saved unit's rows, or None (no file; an unreadable one is scored again, with a note)."""
    import pickle

    if not path.is_file():
        return None
    try:
        saved = pickle.loads(path.read_bytes())
        if not (isinstance(saved, dict) and saved.get("format") == 1 and isinstance(saved.get("rows"), list)):
            raise ValueError("not a unit's rows")
    except Exception as exc:  # noqa: BLE001 - any damage means: score the unit again
        notes.append(f"{path}: unreadable ({exc}); scored again")
        return None
    return saved["rows"]


def _run_job(job: _Job, model: tuple[str, str, Path] | None, *, oracle: bool, count: int | None, out: Path,
             device: str | None, overlays: int, filters: tuple[str | None, tuple[str, ...]], pipeline: str,
             first_pass_mask: str = "all", refine: str = "none", choice_mask: str = "auto", progress: bool = True,
             save_to: Path | None = None) -> list[dict]:
    """The rows of ``job``: every one of its models (``model`` None) or that one model, and the oracle if asked;
    also saved to ``save_to`` when given (a unit that an interrupted run can resume)."""
    from pvbench.benchmark.evaluate import evaluate
    from pvbench.dataset.reader import BopDataset

    data = BopDataset(job.data_root, job.data_split)
    chosen = job.models if model is None else (model,)
    predictors = [(variant, name, p) for variant, name, folder in chosen
                  for p in _predictors(folder, device, *filters, pipeline=pipeline, first_pass_mask=first_pass_mask,
                                       refine=refine, choice_mask=choice_mask)]
    rows = evaluate(data, job.obj_id, job.protocol, predictors, oracle=oracle, count=count, results_dir=out,
                    overlays=overlays, reference=job.reference, progress=progress)
    if save_to is not None:
        _save_unit(save_to, rows)
    return rows


def _run_units_on_ray(units: list[tuple[_Job, tuple[str, str, Path] | None]], saves: list[Path],
                      address: str | None, cpus: int, **kw) -> list[list[dict]]:
    """Every unit (a model, or the oracle with ``model`` None, on one job) as a Ray task; each unit's rows, in
    the order of ``units``.

    The tasks read the test sets and models from their paths and write their
    overlays and saved rows into the results folder, so every node must see the
    workspace (one machine, or a shared filesystem); the results file is written
    by the caller.
    """
    from pvbench.ray_support import result, session

    with session(address, cpus) as ray:
        task = ray.remote(num_cpus=1, max_retries=3)(_run_job)
        refs = [task.remote(job, model, **kw, oracle=model is None, progress=False, save_to=save)
                for (job, model), save in zip(units, saves)]
        return [result(ray, ref, "a Ray evaluation task") for ref in refs]
