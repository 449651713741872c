"""Dataset generation: folders, resume, workers, determinism.

* Every image has its own seed, derived from the dataset seed, the split and
  the image index (:func:`~pvbench.render.config.image_seed`), so one
  worker, N workers, or a run killed and resumed write the same bytes.
* An image is complete once its records are in the scene's JSON files; a
  re-run renders only the missing images (identical bytes for any image file a
  killed run left behind) and does nothing on a complete dataset. A different
  config on an existing folder is refused unless ``overwrite``.
* One run at a time per folder: a run holds an OS file lock (``filelock``)
  on the folder from before it is touched to the end (:func:`folder_lock`); a
  second run on it stops at once with an error and changes nothing. The lock
  dies with its process, so a lock file a killed run left behind blocks nothing.
* Workers are separate processes (``spawn``), each with its own GL context;
  on OSMesa, whose pyrender path leaks, a worker is replaced after
  :data:`~pvbench.render.backends.OSMESA_RENDERS_PER_WORKER` images.
* With ``executor="ray"`` every image is a Ray task (:func:`ray_render_image`;
  each Ray worker process keeps its scene between tasks); Ray retries a task
  whose worker died. With ``ray_files="driver"`` a task returns the image's
  encoded files and the driver writes them, so the nodes need no shared
  filesystem and nothing is written by a task that dies; with ``"shared"``
  the tasks write into the output folder themselves (atomically; every node
  must see it). ``"auto"`` (default): shared on a local instance, driver on
  a cluster (:func:`ray_files_mode`).
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
import os
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from pvbench.dataset.atomic import remove_stale_temporaries
from pvbench.dataset.manifest import MANIFEST, config_hash, read_manifest, write_manifest
from pvbench.dataset.models import ModelSet, open_models
from pvbench.dataset.writer import (SceneWriter, encode_sample_files, write_camera_json, write_encoded_files,
                                    write_sample_files)
from pvbench.errors import PvbenchError
from pvbench.progress import Progress
from pvbench.render import backends
from pvbench.render.config import SPLITS, RenderConfig
from pvbench.render.labelling import IMAGES_PER_SCENE

CHUNK = 2  # images per task sent to a worker


@dataclass
class RenderJob:
    """One ``pvbench render`` invocation."""

    config: RenderConfig
    out: Path
    counts: dict[str, int]
    workers: int = 1
    backend: str = "auto"
    overwrite: bool = False
    progress: bool = True
    on_image: object = None  # optional callable, called once per finished image (benchmarks)
    executor: str = "local"  # "local": worker processes; "ray": one Ray task per image
    ray_address: str | None = None  # a Ray cluster to join (None: a local instance with ``workers`` CPUs)
    ray_files: str = "auto"  # "driver": tasks return the files' bytes; "shared": tasks write into ``out``;
    # "auto": shared on a local instance (this machine's folder), driver on a cluster (no shared filesystem needed)


@dataclass
class RenderSummary:
    out: Path
    rendered: dict[str, int] = field(default_factory=dict)
    existing: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0
    renderer: dict = field(default_factory=dict)


# --- folder state ------------------------------------------------------------------


def _identity(cfg: RenderConfig, backend: str) -> dict:
    return {**cfg.identity(), "backend": backend}


def _check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".pvbench-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise PvbenchError(f"output folder {out} cannot be written ({exc.strerror or exc})") from None


def _differences(old: dict, new: dict) -> str:
    keys = sorted(set(old) | set(new))
    diffs = [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in keys if old.get(k) != new.get(k)]
    return "; ".join(diffs[:4]) + (" ..." if len(diffs) > 4 else "")


class ConfigMismatch(PvbenchError):
    """An existing dataset folder was rendered with other settings (``differences`` lists them)."""

    def __init__(self, message: str, differences: str):
        super().__init__(message)
        self.differences = differences


#: Ending of a dataset folder's lock file, which lies beside the folder (``.<name>`` + this): inside
#: it, the file would become part of the dataset.
LOCK_SUFFIX = ".pvbench-render.lock"


def lock_path(out: Path) -> Path:
    """The lock file of dataset folder ``out`` (resolved, so every spelling of a folder shares one)."""
    full = Path(out).resolve()
    return full.parent / f".{full.name}{LOCK_SUFFIX}"


@contextmanager
def folder_lock(out: Path) -> Iterator[Path]:
    """Hold the lock of dataset folder ``out`` (yields the lock file's path).

    An OS lock (``flock``, ``LockFileEx``) on a file beside the folder: taken
    without waiting, released on exit and, by the OS, when the process dies,
    so a lock file left behind by a killed run does not block the next.

    Raises:
        PvbenchError: when another process holds it, or the lock file cannot be written.
    """
    from filelock import FileLock, Timeout

    path = lock_path(out)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        lock = FileLock(str(path), timeout=0)
        lock.acquire()
    except Timeout:
        raise PvbenchError(
            f"--out {out}: another pvbench render is writing this folder (lock {path}); "
            "wait for it to finish or choose another --out"
        ) from None
    except OSError as exc:
        raise PvbenchError(f"output folder {out} cannot be written ({exc.strerror or exc})") from None
    try:
        yield path
    finally:
        lock.release()


def prepare_folder(out: Path, identity: dict, overwrite: bool) -> bool:
    """Make ``out`` ready; returns True when it continues an existing dataset."""
    if out.exists() and not out.is_dir():
        raise PvbenchError(f"--out {out} exists and is not a folder")
    entries = [p for p in out.iterdir()] if out.is_dir() else []
    if not entries:
        _check_writable(out)
        return False
    if not (out / MANIFEST).is_file():
        raise PvbenchError(
            f"--out {out} is not empty and holds no {MANIFEST}: it is not a pvbench dataset, so it is "
            "left alone; choose another --out or empty it"
        )
    manifest = read_manifest(out)
    if manifest.get("config_hash") == config_hash(identity):
        _check_writable(out)
        return True
    if not overwrite:
        diffs = _differences(manifest["config"], identity)
        raise ConfigMismatch(
            f"--out {out} holds a dataset rendered with a different config ({diffs}); "
            "use --overwrite to replace it, or choose another --out",
            diffs,
        )
    for p in entries:  # a pvbench dataset: its own files only
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    _check_writable(out)
    return False


# --- workers -------------------------------------------------------------------------

_SCENE = None
_OUT: Path | None = None


def _make_scene(config: RenderConfig, models_dir: str | None):
    from pvbench.render.scenes import make_scene

    return make_scene(config, open_models(models_dir))


def _init_worker(config: RenderConfig, models_dir: str | None, backend: str, out: str) -> None:
    global _SCENE, _OUT
    backends.activate(backend)  # also sets llvmpipe's rasteriser threads (none: the worker's own)
    _SCENE = _make_scene(config, models_dir)
    _OUT = Path(out)


#: how a Ray task's image files reach the output folder (``RenderJob.ray_files``)
RAY_FILES = ("auto", "driver", "shared")


def ray_files_mode(ray_files: str, ray_address: str | None) -> str:
    """``driver`` or ``shared``: ``auto`` is ``shared`` on a local Ray instance (its tasks run on this machine,
    where the output folder is) and ``driver`` on a cluster (the nodes need no shared filesystem)."""
    if ray_files != "auto":
        return ray_files
    return "driver" if ray_address else "shared"


#: Ray task retries after a worker process dies (a node lost, a crash in the GL driver)
RAY_TASK_RETRIES = 3
#: test hook: ``INDEX:MARKER`` makes the Ray task of image INDEX kill its worker process once
#: (it creates MARKER first), to exercise Ray's retry
_CRASH_ONCE_ENV = "PVBENCH_TEST_RAY_CRASH_ONCE"
_RAY_SCENE: list = []  # [(config, backend), scene] of this Ray worker process


def ray_render_image(cfg: RenderConfig, backend: str, split: str, index: int, out: str | None):
    """One image as a Ray task: ``(index, label, files)``; ``files`` is None when the task wrote them into ``out``.

    The scene is built once per Ray worker process and config, as a local worker builds it once.
    """
    crash = os.environ.get(_CRASH_ONCE_ENV, "")
    if crash:
        at, _, marker = crash.partition(":")
        if at == str(index) and not os.path.exists(marker):
            Path(marker).touch()
            os._exit(17)
    key = (cfg, backend)
    if not _RAY_SCENE or _RAY_SCENE[0] != key:
        if _RAY_SCENE:
            _RAY_SCENE[1].close()
        backends.activate(backend)
        _RAY_SCENE[:] = [key, _make_scene(cfg, cfg.models)]
    sample = _RAY_SCENE[1].render(split, index)
    if out is not None:
        write_sample_files(Path(out), sample)
        return index, sample.label, None
    return index, sample.label, encode_sample_files(sample)


def _render_chunk(task: tuple[str, list[int]]):
    split, indices = task
    labels = []
    for index in indices:
        sample = _SCENE.render(split, index)
        write_sample_files(_OUT, sample)
        labels.append((index, sample.label))
    return split, labels


# --- the job -------------------------------------------------------------------------


def run(job: RenderJob) -> RenderSummary:
    """Render ``job``: prepares the folder, renders what is missing, returns a summary."""
    cfg = job.config
    for split in job.counts:
        if split not in SPLITS:
            raise PvbenchError(f"unknown split '{split}'; expected one of {', '.join(SPLITS)}")
    if job.workers < 1:
        raise PvbenchError(f"--workers must be >= 1, got {job.workers}")
    if job.executor not in ("local", "ray"):
        raise PvbenchError(f"--executor must be local or ray, got {job.executor!r}")
    if job.ray_files not in RAY_FILES:
        raise PvbenchError(f"--ray-files must be one of {', '.join(RAY_FILES)}, got {job.ray_files!r}")
    if job.executor == "ray":
        from pvbench.ray_support import check_reachable, import_ray

        import_ray()  # not installed: the error names the extra, before the folder is touched
        if job.ray_address:
            check_reachable(job.ray_address)
    importlib.import_module("trimesh")  # the meshes need it: imported while a prefetched GL probe runs

    info = backends.resolve(job.backend)
    models = open_models(cfg.models)
    models.resolve(",".join(cfg.objects))  # unknown names -> error listing the known ones
    from pvbench.render.scenes import check_scene

    check_scene(cfg, models)  # a config the scene cannot render fails before the folder is touched
    with folder_lock(job.out):
        return _run_locked(job, info, models)


def _run_locked(job: RenderJob, info: dict, models: ModelSet) -> RenderSummary:
    """:func:`run` once the folder is locked."""
    cfg, backend, out = job.config, info["backend"], job.out
    identity = _identity(cfg, backend)
    resumed = prepare_folder(out, identity, job.overwrite)
    remove_stale_temporaries(out)
    if not resumed:
        target_ids = [models.id_of(n) for n in cfg.objects]
        models.subset(target_ids).write(out / "models")
        write_camera_json(out, cfg.camera, cfg.depth_scale)
    old = read_manifest(out) if resumed else None
    counts = dict(old.get("config_counts", {})) if old else {}
    counts.update({s: max(n, counts.get(s, 0)) for s, n in job.counts.items()})
    manifest_cfg = dict(identity)
    write_manifest(out, manifest_cfg, cfg.seed, {k: v for k, v in info.items()})
    _record_counts(out, counts)
    summary = RenderSummary(out, renderer=info)
    start = time.perf_counter()
    for split, count in job.counts.items():
        writers: dict[int, SceneWriter] = {}
        done = set()
        for scene_id in range((count + IMAGES_PER_SCENE - 1) // IMAGES_PER_SCENE):
            w = SceneWriter(out, split, scene_id)
            writers[scene_id] = w
            done |= {scene_id * IMAGES_PER_SCENE + i for i in w.image_ids()}
        pending = [i for i in range(count) if i not in done]
        summary.existing[split] = count - len(pending)
        summary.rendered[split] = len(pending)
        if pending:
            _render_split(job, cfg, backend, split, pending, writers, models)
    summary.seconds = time.perf_counter() - start
    return summary


def _record_counts(out: Path, counts: dict[str, int]) -> None:
    """Store the requested image counts in the manifest (outside the config hash)."""
    from pvbench.dataset.jsonio import read_json, write_json

    m = read_json(out / MANIFEST)
    m["config_counts"] = counts
    write_json(out / MANIFEST, m)


def _render_split(job: RenderJob, cfg: RenderConfig, backend: str, split: str, pending: list[int], writers, models: ModelSet) -> None:
    flush_every = 2.0
    last_flush = time.perf_counter()

    def record(index: int, label) -> None:
        nonlocal last_flush
        writers[index // IMAGES_PER_SCENE].add_records(label)
        if job.on_image is not None:
            job.on_image()
        if time.perf_counter() - last_flush > flush_every:
            for w in writers.values():
                w.flush()
            last_flush = time.perf_counter()

    bar = Progress(len(pending), f"render {split}", unit="img") if job.progress else None
    try:
        use_pool = job.workers > 1 or backend == "osmesa"
        if job.executor == "ray":
            _render_on_ray(job, cfg, backend, split, pending, record, bar)
        elif not use_pool:
            global _SCENE, _OUT
            backends.activate(backend)
            if _SCENE is None or getattr(_SCENE, "cfg", None) != cfg:
                if _SCENE is not None:
                    _SCENE.close()
                _SCENE = _make_scene(cfg, cfg.models)
            _OUT = job.out
            for index in pending:
                _, labels = _render_chunk((split, [index]))
                for i, lab in labels:
                    record(i, lab)
                if bar:
                    bar.update(1)
        else:
            tasks = [(split, pending[i : i + CHUNK]) for i in range(0, len(pending), CHUNK)]
            per_worker = None
            if backend == "osmesa":
                per_worker = max(1, backends.OSMESA_RENDERS_PER_WORKER // CHUNK)
            ctx = mp.get_context("spawn")
            with ctx.Pool(
                job.workers, initializer=_init_worker, initargs=(cfg, cfg.models, backend, str(job.out)),
                maxtasksperchild=per_worker,
            ) as pool:
                for _, labels in pool.imap_unordered(_render_chunk, tasks):
                    for i, lab in labels:
                        record(i, lab)
                    if bar:
                        bar.update(len(labels))
    finally:
        for w in writers.values():
            w.flush()
        if bar:
            bar.close()


def _render_on_ray(job: RenderJob, cfg: RenderConfig, backend: str, split: str, pending: list[int], record, bar) -> None:
    """Render ``pending`` as one Ray task per image; records (and, by default, files) are written here as tasks finish.

    At most four tasks per cluster CPU are in flight, so the object store holds
    a bounded number of finished images however large the split.
    """
    from pvbench.ray_support import result, session

    with session(job.ray_address, job.workers) as ray:
        opts = dict(num_cpus=1, max_retries=RAY_TASK_RETRIES, retry_exceptions=False)
        if backend == "osmesa":  # its pyrender path leaks: a fresh worker process now and then
            opts["max_calls"] = backends.OSMESA_RENDERS_PER_WORKER
        task = ray.remote(**opts)(ray_render_image)
        cfg_ref = ray.put(cfg)
        shared = str(job.out.resolve()) if ray_files_mode(job.ray_files, job.ray_address) == "shared" else None
        window = 4 * max(1, int(ray.cluster_resources().get("CPU", 1)))
        todo = iter(pending)
        inflight = []

        def submit(n: int) -> None:
            for index in todo:
                inflight.append(task.remote(cfg_ref, backend, split, index, shared))
                n -= 1
                if n == 0:
                    return

        submit(window)
        while inflight:
            done, rest = ray.wait(inflight, num_returns=1)
            inflight[:] = rest
            for ref in done:
                index, label, files = result(ray, ref, f"a Ray render task of {split} (after up to "
                                                       f"{RAY_TASK_RETRIES} retries)")
                if files is not None:
                    write_encoded_files(job.out, files)
                record(index, label)
                if bar:
                    bar.update(1)
            submit(len(done))
