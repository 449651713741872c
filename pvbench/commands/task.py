"""``pvbench task dock``: the robot docks with its recovery module, steering by a pose estimator.

    pvbench task dock --env land --estimator truth --episodes 20
    pvbench task dock --env underwater --estimator workspace/models/pvnet-dock-cpu --episodes 20 --workers 2
    pvbench task dock --env surface --estimator truth --pose-noise 0.2 --episodes 20
    pvbench task dock --env land --estimator oracle --episodes 1 --video dock.gif

Each run's episodes join ``$PVBENCH_WORKSPACE/results/dock/episodes.csv``
(rows of the same environment, estimator, seed and episode are replaced),
from which ``dock.md`` / ``.csv`` / ``.tex`` (success rate with its Wilson
interval, median time, final errors, ticks with an estimate, the estimator's
ADD error) and ``dock-success-vs-add.png`` are rebuilt. See
:mod:`pvbench.tasks.dock`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="task", metavar="TASK", required=True)
    p = sub.add_parser("dock", help="approach and dock with the recovery module (MuJoCo, closed loop)",
                       description="approach and dock with the recovery module (MuJoCo, closed loop)")
    p.add_argument("--env", required=True, choices=("land", "surface", "underwater"))
    p.add_argument("--estimator", required=True, metavar="MODEL_DIR|oracle|truth|none",
                   help="a trained model folder, or oracle (voting on the true mask and field), truth (the "
                        "simulator, when the module is in view), none (never an estimate)")
    p.add_argument("--episodes", type=int, default=20, help="episodes (20)")
    p.add_argument("--seed", type=int, default=0, help="the run's seed: episode i of seed S is always the same (0)")
    p.add_argument("--target", default="dock", help="what to dock with: the recovery module (dock) or a bundled object")
    p.add_argument("--pose-noise", type=float, default=0.0, metavar="ADD_FRACTION",
                   help="with --estimator truth: perturb each pose by a random rigid motion of this ADD "
                        "(a fraction of the target's diameter)")
    p.add_argument("--tick-hz", type=float, default=5.0, help="camera ticks per second (5)")
    p.add_argument("--time-limit", type=float, default=60.0, help="simulated seconds per episode (60)")
    p.add_argument("--no-tracking", action="store_true",
                   help="a model runs its whole-image pass on every frame (default: while the filter tracks the "
                        "module, its prediction places the crop of a two-stage model)")
    p.add_argument("--workers", type=int, default=1, help="episodes in parallel processes (1)")
    p.add_argument("--backend", default="auto", help="OpenGL backend of the camera renderer (auto, egl, osmesa)")
    p.add_argument("--out", type=Path, help="results folder (default: $PVBENCH_WORKSPACE/results/dock)")
    p.add_argument("--json", type=Path, help="also write this run's episodes and summary as JSON")
    p.add_argument("--video", type=Path, help="write one episode as a GIF (or MP4 with the 'video' extra)")
    p.add_argument("--video-episode", type=int, default=0, help="the episode --video shows (0)")


def run(args: argparse.Namespace) -> int:
    import pandas as pd

    from pvbench import workspace
    from pvbench.progress import Progress
    from pvbench.dataset.atomic import atomic_write_text
    from pvbench.errors import PvbenchError
    from pvbench.tasks.dock.episode import DockConfig
    from pvbench.tasks.dock.report import merge_rows, read_episodes, summarise, success_table, write_outputs
    from pvbench.tasks.dock.run import DockRun, check_video_path, run_dock, write_video

    config = DockConfig(env=args.env, target=args.target.strip().lower(), tick_hz=args.tick_hz,
                        time_limit=args.time_limit, tracking=not args.no_tracking)
    dock_run = DockRun(config, args.estimator, args.episodes, args.seed, args.pose_noise, args.workers, args.backend)
    dock_run.check()
    if args.video is not None and not 0 <= args.video_episode < args.episodes:
        raise PvbenchError(f"--video-episode must be one of the run's episodes, 0 to {args.episodes - 1}")
    if args.video is not None:
        check_video_path(args.video)
    if args.json is not None and args.json.is_dir():
        raise PvbenchError(f"--json {args.json}: is a folder; give a file name")
    out = args.out or workspace.results_dir() / "dock"
    old_path = out / "episodes.csv"
    old = read_episodes(old_path) if old_path.is_file() else None  # a corrupt file stops the run before any work

    bar = Progress(args.episodes, f"dock {args.env} {args.estimator}", unit="episode")
    try:
        rows = run_dock(dock_run, lambda done, total: bar.update(1))
    finally:
        bar.close()
    merged = merge_rows(old, rows)
    paths = write_outputs(merged, out)
    this = summarise(pd.DataFrame(rows))
    print(success_table(this).markdown())
    if args.json is not None:
        atomic_write_text(args.json, json.dumps({"episodes": rows, "summary": this.to_dict("records")}, indent=1,
                                                default=float) + "\n")
    if args.video is not None:
        write_video(dock_run, args.video_episode, args.video)
        print(f"video -> {args.video}")
    print(f"{len(rows)} episodes -> {paths['episodes']}; tables {paths['markdown']}, plot {paths['plot']}")
    return 0
