"""Docking runs: episodes in parallel workers, the results file, the tables, the video.

Each episode has its own generator (:func:`~pvbench.tasks.dock.episode.episode_rng`
of the run's seed and the episode's index), so a run with N workers gives the
same episodes as a serial one; rows are written sorted by episode. Workers are
spawned processes, each building its own :class:`~pvbench.tasks.dock.episode.DockWorld`
(and renderer), as rendering workers do.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pvbench.errors import PvbenchError

from .episode import DockConfig, DockWorld, EpisodeResult, Tick, run_episode

_WORLD: DockWorld | None = None


@dataclass(frozen=True)
class DockRun:
    """One run: ``episodes`` episodes of ``config`` with ``estimator``, from ``seed``."""

    config: DockConfig
    estimator: str
    episodes: int = 20
    seed: int = 0
    pose_noise: float = 0.0
    workers: int = 1
    backend: str = "auto"

    def check(self) -> None:
        self.config.check()
        if not isinstance(self.episodes, int) or self.episodes < 1:
            raise PvbenchError(f"--episodes must be a positive integer, got {self.episodes!r}")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise PvbenchError(f"--workers must be a positive integer, got {self.workers!r}")
        if not (self.pose_noise >= 0 and math.isfinite(self.pose_noise)):
            raise PvbenchError(f"--pose-noise must be a fraction of the diameter >= 0, got {self.pose_noise}")
        if self.pose_noise and self.estimator != "truth":
            raise PvbenchError("--pose-noise perturbs the simulator's truth; use it with --estimator truth")

    @property
    def needs_render(self) -> bool:
        return self.estimator not in ("truth", "none")


def _activate(backend: str) -> None:
    from pvbench.render import backends

    backends.activate(backends.resolve(backend)["backend"])


def _share_cores(workers: int) -> None:
    """Give each of ``workers`` processes its share of the cores for torch and OpenCV.

    Every process would otherwise start a thread per core: with two workers on
    two cores the oracle's and the networks' torch threads contend and an
    episode ran five times slower than in one process.
    """
    import cv2
    import torch

    threads = max(1, (os.cpu_count() or 1) // workers)
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)


def _init(run: DockRun) -> None:
    global _WORLD
    from pvbench.render import backends

    backends.activate(run.backend)  # resolved (probed) once, by run_dock
    if run.workers > 1:
        _share_cores(min(run.workers, run.episodes))
    _WORLD = DockWorld(run.config, render=run.needs_render)


def _one(args: tuple[DockRun, int]) -> dict:
    run, episode = args
    return run_episode(_WORLD, run.estimator, run.seed, episode, run.pose_noise).as_row()


def run_dock(run: DockRun, progress=None) -> list[dict]:
    """The rows of every episode of ``run``, sorted by episode (``progress(done, total)`` after each)."""
    run.check()
    if run.estimator not in ("truth", "oracle", "none") and not (Path(run.estimator) / "checkpoint.pt").is_file():
        raise PvbenchError(f"--estimator {run.estimator!r}: expected truth, oracle, none or a trained model folder "
                           f"(with checkpoint.pt)")
    from pvbench.render import backends

    run = replace(run, backend=backends.resolve(run.backend)["backend"])  # one probe, before any worker starts
    tasks = [(run, e) for e in range(run.episodes)]
    rows: list[dict] = []
    if run.workers == 1:
        global _WORLD
        _init(run)
        try:
            for t in tasks:
                rows.append(_one(t))
                if progress:
                    progress(len(rows), len(tasks))
        finally:
            _WORLD.close()
            _WORLD = None
    else:
        with mp.get_context("spawn").Pool(min(run.workers, run.episodes), initializer=_init, initargs=(run,)) as pool:
            for row in pool.imap_unordered(_one, tasks):
                rows.append(row)
                if progress:
                    progress(len(rows), len(tasks))
    return sorted(rows, key=lambda r: r["episode"])


# --- the video -----------------------------------------------------------------------------


def record_episode(run: DockRun, episode: int) -> tuple[EpisodeResult, DockWorld]:
    """Episode ``episode`` of ``run`` with every tick's frame kept (rendered, whatever the estimator)."""
    _activate(run.backend)
    world = DockWorld(run.config, render=True)
    return run_episode(world, run.estimator, run.seed, episode, run.pose_noise, record=True), world


def _top_view(ticks: list[Tick], upto: int, target_xy: np.ndarray, face_xy: np.ndarray, normal: np.ndarray,
              size: int) -> np.ndarray:
    """A top view (size x size RGB) of the robot's path up to tick ``upto``, the module and its face."""
    import cv2

    pts = np.array([t.hull_xy for t in ticks] + [target_xy, face_xy])
    lo, hi = pts.min(axis=0) - 0.4, pts.max(axis=0) + 0.4
    span = float(max(hi - lo))
    scale = (size - 20) / span

    def px(xy):
        return (int(10 + (xy[0] - lo[0]) * scale), int(size - 10 - (xy[1] - lo[1]) * scale))

    img = np.full((size, size, 3), 245, np.uint8)
    cv2.circle(img, px(target_xy), max(3, int(0.15 * scale)), (90, 90, 110), -1, cv2.LINE_AA)
    cv2.arrowedLine(img, px(face_xy), px(face_xy + 0.3 * normal[:2]), (230, 170, 0), 2, cv2.LINE_AA)
    path = np.array([px(t.hull_xy) for t in ticks[: upto + 1]], np.int32)
    if len(path) > 1:
        cv2.polylines(img, [path], False, (40, 90, 255), 2, cv2.LINE_AA)
    t = ticks[upto]
    c = px(t.hull_xy)
    cv2.circle(img, c, max(3, int(0.15 * scale)), (255, 140, 0), 2, cv2.LINE_AA)
    tip = t.hull_xy + 0.25 * np.array([math.cos(t.hull_yaw), math.sin(t.hull_yaw)])
    cv2.line(img, c, px(tip), (255, 140, 0), 2, cv2.LINE_AA)
    return img


def check_video_path(path: Path) -> str:
    """The video's suffix, or a clear error when pvbench cannot write that format here."""
    suffix = Path(path).suffix.lower()
    if suffix not in (".gif", ".mp4", ".webm", ".avi", ".mkv"):
        raise PvbenchError(f"--video {path}: expected a .gif, .mp4, .webm, .avi or .mkv file")
    if suffix != ".gif":
        try:
            import importlib

            importlib.import_module("imageio_ffmpeg")
        except ImportError:
            raise PvbenchError(f"--video {path}: writing {suffix} needs ffmpeg through imageio-ffmpeg; "
                               "install the extra: pip install 'pvbench[video]' (or write a .gif)") from None
    return suffix


def write_video(run: DockRun, episode: int, path: Path, fps: float | None = None) -> EpisodeResult:
    """Episode ``episode`` as an animated GIF (or MP4 / other formats imageio writes with ffmpeg).

    Each frame: the camera's image with the estimated box in blue and the true one in green
    (:mod:`pvbench.draw`), beside a top view of the path.
    """
    import imageio.v3 as iio

    from pvbench.draw import BLUE, GREEN, draw_box, draw_label
    from pvbench.geometry.bbox import bbox_corners

    path = Path(path)
    suffix = check_video_path(path)
    result, world = record_episode(run, episode)
    try:
        corners = bbox_corners(world.models.mesh(world.obj_id).vertices)
        target_xy = world.data.xpos[world.prop.body][:2].copy()
        R = world.data.xmat[world.prop.body].reshape(3, 3)
        face = world.data.xpos[world.prop.body] + R @ world.face_point
        normal = R @ world.face_normal
        K = world.camera.K
        frames = []
        for i, t in enumerate(result.frames):
            img = t.rgb.copy()
            if t.T_true[2, 3] > 0.05:
                draw_box(img, K, t.T_true, corners, GREEN)
            if t.T_est is not None and t.T_est[2, 3] > 0.05:
                draw_box(img, K, t.T_est, corners, BLUE)
            draw_label(img, f"{run.config.env}  {result.estimator}  t={t.t:5.1f} s", 8, 18)
            top = _top_view(result.frames, i, target_xy, face[:2], normal, img.shape[0])
            frames.append(np.concatenate([img, top], axis=1))
    finally:
        world.close()
    fps = fps or run.config.tick_hz
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial" + path.suffix)
    if suffix == ".gif":
        iio.imwrite(tmp, np.stack(frames), duration=1000.0 / fps, loop=0)
    else:
        iio.imwrite(tmp, np.stack(frames), fps=fps, codec="libx264" if suffix == ".mp4" else None)
    tmp.replace(path)
    return replace(result, frames=[])
