"""The docking task: filter, controllers, estimators, episodes, outcomes, the CLI."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pvbench.errors import PvbenchError
from pvbench.tasks.dock.control import CAMERA_FORWARD, STANDOFF, dock_goal, steering_gait
from pvbench.tasks.dock.episode import DockConfig, DockWorld, add_error, run_episode
from pvbench.tasks.dock.estimators import perturb
from pvbench.tasks.dock.filter import TargetFilter
from pvbench.tasks.dock.report import merge_rows, summarise, wilson
from pvbench.tasks.dock.run import DockRun, run_dock


# --- pieces -----------------------------------------------------------------------------------


def test_wilson_interval_known_values() -> None:
    lo, hi = wilson(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.1611, abs=1e-4)
    lo, hi = wilson(20, 20)
    assert hi == 1.0 and lo == pytest.approx(0.8389, abs=1e-4)
    lo, hi = wilson(10, 20)
    assert lo == pytest.approx(0.2993, abs=1e-4) and hi == pytest.approx(0.7007, abs=1e-4)


def test_wilson_interval_holds_the_rate_and_the_plot_takes_every_edge(tmp_path: Path) -> None:
    # at 4 of 4 the rounded upper bound once fell below the rate and the plot's error bars failed
    for n in range(1, 41):
        for k in range(n + 1):
            lo, hi = wilson(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0
        assert wilson(n, n)[1] == 1.0 and wilson(0, n)[0] == 0.0
    rows = pd.DataFrame([
        {"env": "land", "estimator": "oracle", "seed": 0, "episode": e, "success": True, "time_to_dock": 10.0,
         "path_length": 1.0, "final_position_error": 0.01, "final_heading_error_deg": 1.0,
         "estimate_fraction": 1.0, "ticks": 50, "add_error": 0.001, "start_range": 2.0, "outcome": "docked",
         "sim_s": 10.0} for e in range(4)])
    from pvbench.tasks.dock.report import plot_success_against_add

    plot_success_against_add(summarise(rows), tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_filter_smooths_holds_gates_and_restarts() -> None:
    f = TargetFilter()
    assert not f.ready and f.state() is None
    rng = np.random.default_rng(0)
    truth = np.array([1.0, 2.0, 0.3, 0.5])
    for i in range(50):
        z = truth + rng.normal(0, [0.03, 0.03, 0.03, 0.05])
        assert f.update(z, 2.0, 0.2 * i)
    pos, yaw = f.state()
    assert np.linalg.norm(pos - truth[:3]) < 0.03 and abs(yaw - truth[3]) < 0.05
    # no measurement for 2 s: the target is held where it was
    f.predict(0.2 * 49 + 2.0)
    pos2, _ = f.state()
    assert np.linalg.norm(pos2 - pos) < 0.05
    # a grossly wrong pose is rejected, three in a row restart the filter on the new place
    far = truth + np.array([3.0, 0.0, 0.0, 0.0])
    t = 0.2 * 49 + 2.0
    assert not f.update(far, 2.0, t + 0.2) and not f.update(far, 2.0, t + 0.4)
    assert np.linalg.norm(f.state()[0] - truth[:3]) < 0.1
    assert f.update(far, 2.0, t + 0.6)
    assert np.linalg.norm(f.state()[0] - far[:3]) < 1e-9


def test_dock_goal_is_the_standoff_in_front_of_the_face() -> None:
    face = np.array([1.0, 2.0, 0.3])
    normal = np.array([0.0, 1.0, 0.0])
    g = dock_goal(face, normal)
    assert np.allclose(g.camera_point, face + STANDOFF * normal)
    assert g.heading == pytest.approx(-math.pi / 2)
    assert np.allclose(g.position[:2], [1.0, 2.0 + STANDOFF + CAMERA_FORWARD])
    with pytest.raises(ValueError, match="horizontal normal"):
        dock_goal(face, np.array([0.0, 0.0, 1.0]))


def test_steering_gait_walks_and_turns_both_ways() -> None:
    import mujoco

    from pvbench.render.robot import physics as rp
    from pvbench.render.robot.model import physics_world

    def run(forward: float, turn: float) -> tuple[float, float]:
        m, d = physics_world("land")
        h = rp.RobotHandles(m)
        d.qpos[h.qpos : h.qpos + 7] = [0, 0, 0.206, 1, 0, 0, 0]
        for k in range(int(3.0 / m.opt.timestep)):
            d.ctrl[h.servos] = steering_gait(k * m.opt.timestep, forward, turn)
            mujoco.mj_step(m, d)
        R = d.xmat[h.hull].reshape(3, 3)
        return float(d.xpos[h.hull][0]), math.degrees(math.atan2(R[1, 0], R[0, 0]))

    x, yaw = run(math.radians(25), 0.0)
    assert x > 0.3 and abs(yaw) < 15, (x, yaw)  # about 0.18 m/s at 2 Hz
    _, right = run(0.0, math.radians(15))
    _, left = run(0.0, -math.radians(15))
    assert right < -20 and left > 20, (right, left)


def test_perturb_gives_the_asked_add() -> None:
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(200, 3)) * 0.05
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 1.0]
    for add in (0.002, 0.02, 0.1):
        P = perturb(T, pts, add, rng)
        assert add_error(P, T, pts) == pytest.approx(add, rel=1e-6)
        assert np.allclose(P[:3, :3] @ P[:3, :3].T, np.eye(3), atol=1e-12)


def test_merge_rows_replaces_the_same_episodes_only() -> None:
    row = {"env": "land", "estimator": "truth", "seed": 0, "episode": 0, "success": True, "time_to_dock": 10.0,
           "path_length": 1.0, "final_position_error": 0.01, "final_heading_error_deg": 1.0,
           "estimate_fraction": 0.5, "ticks": 10, "add_error": 0.0, "start_range": 1.5}
    old = merge_rows(None, [row, {**row, "episode": 1}, {**row, "env": "surface"}])
    new = merge_rows(old, [{**row, "success": False}])
    assert len(new) == 3
    assert not new[(new["env"] == "land") & (new["episode"] == 0)]["success"].item()
    assert new[(new["env"] == "land") & (new["episode"] == 1)]["success"].item()


# --- episodes -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def land_world():
    w = DockWorld(DockConfig(env="land"), render=False)
    yield w
    w.close()


@pytest.mark.parametrize("env", ["land", "surface", "underwater"])
def test_the_start_view_hides_at_most_the_cap(env: str, monkeypatch) -> None:
    from pvbench.tasks.dock import episode as ep

    world = DockWorld(DockConfig(env=env), render=False)
    try:
        def worst() -> float:
            out = []
            for e in range(20):
                world._setup(ep.episode_rng(0, e))
                with world.facing_target():
                    out.append(world.start_view_hidden()[0])
            return max(out)

        assert worst() <= ep.MAX_START_OCCLUSION
        if env == "surface":  # without the cap a floating log hides the whole module in some of these episodes
            monkeypatch.setattr(ep, "MAX_START_OCCLUSION", 1.0)
            assert worst() > 0.9
    finally:
        world.close()


def test_same_seed_same_episode_bit_for_bit(land_world) -> None:
    a = run_episode(land_world, "truth", 7, 3).as_row()
    b = run_episode(land_world, "truth", 7, 3).as_row()
    c = run_episode(land_world, "truth", 7, 4).as_row()
    assert a == b
    assert a != c


def test_workers_give_the_same_episodes() -> None:
    cfg = DockConfig(env="land", time_limit=4.0)
    one = run_dock(DockRun(cfg, "truth", episodes=3, seed=5, workers=1))
    two = run_dock(DockRun(cfg, "truth", episodes=3, seed=5, workers=2))
    assert one == two
    assert [r["episode"] for r in one] == [0, 1, 2]


@pytest.mark.slow
@pytest.mark.parametrize("env,floor", [("land", 0.9), ("underwater", 0.9), ("surface", 0.8)])
def test_truth_docks_and_none_does_not(env: str, floor: float) -> None:
    """The controller works (truth docks in at least 90% / 80% of 20) and the task is not trivial (none <= 10%)."""
    cfg = DockConfig(env=env)
    truth = run_dock(DockRun(cfg, "truth", episodes=20, seed=0, workers=2))
    rate = np.mean([r["success"] for r in truth])
    assert rate >= floor, pd.DataFrame(truth)
    none = run_dock(DockRun(DockConfig(env=env, time_limit=30.0), "none", episodes=10, seed=0, workers=2))
    assert np.mean([r["success"] for r in none]) <= 0.1
    assert all(r["estimate_fraction"] == 0 for r in none)


@pytest.mark.slow
def test_success_falls_as_the_pose_noise_grows() -> None:
    cfg = DockConfig(env="land")
    rates = []
    for noise in (0.0, 0.3, 1.0):
        rows = run_dock(DockRun(cfg, "truth", episodes=12, seed=1, pose_noise=noise, workers=2))
        rates.append(np.mean([r["success"] for r in rows]))
        if noise:
            assert np.median([r["add_error"] for r in rows]) == pytest.approx(noise, rel=1e-3)
    assert rates[0] >= rates[1] >= rates[2] and rates[2] < rates[0] - 0.3, rates


# --- the command line ------------------------------------------------------------------------


def _cli(ws: Path, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PVBENCH_WORKSPACE=str(ws))
    return subprocess.run([sys.executable, "-m", "pvbench.cli", "task", "dock", *args], capture_output=True,
                          text=True, env=env, timeout=900)


def test_cli_runs_merges_and_writes_tables_json_and_video(tmp_path: Path) -> None:
    ws = tmp_path / "ws"
    p = _cli(ws, "--env", "land", "--estimator", "truth", "--episodes", "2", "--json", str(tmp_path / "r.json"))
    assert p.returncode == 0, p.stderr
    assert "| land | truth | 2 |" in p.stdout
    p = _cli(ws, "--env", "surface", "--estimator", "none", "--episodes", "1", "--time-limit", "2",
             "--video", str(tmp_path / "v.gif"))
    assert p.returncode == 0, p.stderr
    out = ws / "results" / "dock"
    rows = pd.read_csv(out / "episodes.csv")
    assert sorted(set(zip(rows["env"], rows["estimator"]))) == [("land", "truth"), ("surface", "none")]
    md = (out / "dock.md").read_text()
    assert "| land | truth | 2 |" in md and "| surface | none | 1 | 0 [0, 79] |" in md
    assert (out / "dock.tex").read_text().startswith("\\begin{table}")
    assert (out / "dock-success-vs-add.png").stat().st_size > 1000
    data = json.loads((tmp_path / "r.json").read_text())
    assert len(data["episodes"]) == 2 and data["summary"][0]["episodes"] == 2
    import imageio.v3 as iio

    frames = iio.imread(tmp_path / "v.gif", index=None)
    assert frames.shape[0] == 11 and frames.shape[2] == 640 + 480  # camera image beside the top view
    summary = summarise(rows)
    assert set(summary["env"]) == {"land", "surface"}


def test_mp4_video_through_ffmpeg(tmp_path: Path) -> None:
    """The `video` extra (installed by `make test`): an MP4 of a short episode."""
    from pvbench.tasks.dock.run import write_video

    path = tmp_path / "v.mp4"
    result = write_video(DockRun(DockConfig(env="underwater", time_limit=1.0), "truth", episodes=1), 0, path)
    assert result.ticks == 6
    import imageio.v3 as iio

    frames = iio.imread(path, index=None)
    assert frames.shape[0] == 6 and frames.shape[1:] == (480, 640 + 480, 3)


def test_cli_bad_input_is_a_clear_error_and_keeps_the_results(tmp_path: Path) -> None:
    ws = tmp_path / "ws"
    out = ws / "results" / "dock"
    out.mkdir(parents=True)
    bad = out / "episodes.csv"
    bad.write_text("env,estimator\nland,truth\n")

    def fails(*args: str) -> str:
        p = _cli(ws, *args)
        assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
        return p.stderr

    assert "missing columns" in fails("--env", "land", "--estimator", "truth", "--episodes", "1")
    assert bad.read_text() == "env,estimator\nland,truth\n"  # untouched
    bad.unlink()
    assert "expected truth, oracle, none or a trained model folder" in fails("--env", "land", "--estimator", "nope")
    assert "use it with --estimator truth" in fails("--env", "land", "--estimator", "oracle", "--pose-noise", "0.1")
    assert "--episodes must be a positive integer" in fails("--env", "land", "--estimator", "truth", "--episodes", "0")
    assert "expected a .gif" in fails("--env", "land", "--estimator", "truth", "--episodes", "1", "--video",
                                      str(tmp_path / "v.txt"))
    assert "unknown object" in fails("--env", "land", "--estimator", "truth", "--target", "teapot")
    assert not (out / "episodes.csv").exists()


def test_a_model_estimator_must_know_the_target(tmp_path: Path) -> None:
    from pvbench.tasks.dock.estimators import make_estimator

    with pytest.raises(PvbenchError, match="trained model folder"):
        make_estimator(str(tmp_path), obj_id=101, keypoints_3d=np.zeros((9, 3)), points=np.zeros((4, 3)),
                       diameter=0.5, camera=None, pose_noise=0.0, rng=np.random.default_rng(0), seed=0)


def test_a_diverging_or_flipped_episode_is_a_failure_with_its_reason(land_world, monkeypatch) -> None:
    import pvbench.tasks.dock.control as control
    from pvbench.tasks.dock.episode import physics_failure

    original = control.GaitController.command
    calls = {"n": 0}

    def blow_up(self, goal, position, heading):
        calls["n"] += 1
        if calls["n"] == 5:
            land_world.data.qvel[:] = np.nan
        return original(self, goal, position, heading)

    monkeypatch.setattr(control.GaitController, "command", blow_up)
    r = run_episode(land_world, "truth", 0, 0)
    assert not r.success and r.outcome.startswith("diverged"), r.outcome
    monkeypatch.setattr(control.GaitController, "command", original)
    d, h = land_world.data, land_world.robot
    import mujoco

    mujoco.mj_resetData(land_world.model, d)
    d.qpos[h.qpos + 3 : h.qpos + 7] = [0.0, 1.0, 0.0, 0.0]  # upside down
    mujoco.mj_forward(land_world.model, d)
    assert physics_failure(d, h, "land") == "flipped: the robot lies on its back"
    ok = run_episode(land_world, "truth", 0, 0)
    assert ok.success and ok.outcome == "docked" and ok.timings_s["physics"] > 0


def test_bench_dock_reports_the_stages(tmp_path: Path) -> None:
    from pvbench.tasks.dock.bench import STAGES, DockBenchOptions, run

    rows = run(DockBenchOptions(envs=("surface",), estimators=("truth",), episodes=1, time_limit=3.0,
                                json=tmp_path / "b.json"))
    assert rows[0]["estimator"] == "truth" and rows[0]["realtime_factor"] > 0
    assert set(rows[0]["share"]) == set(STAGES) and 0.5 < sum(rows[0]["share"].values()) <= 1.0 + 1e-9
    assert json.loads((tmp_path / "b.json").read_text())[0]["env"] == "surface"


def test_the_module_renders_by_the_bundled_set_name(tmp_path: Path) -> None:
    """Training data of the docking target: `pvbench render --models dock --objects dock` (robot scene here)."""
    out = tmp_path / "dock-set"
    env = dict(os.environ)
    p = subprocess.run([sys.executable, "-m", "pvbench.cli", "render", "--scene", "robot", "--env", "land",
                        "--models", "dock", "--objects", "dock", "--count", "1", "--split", "train", "--out", str(out)],
                       capture_output=True, text=True, env=env, timeout=300, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    manifest = json.loads((out / "pvbench_manifest.json").read_text())
    assert manifest["config"]["models"] == "dock"
    gt = json.loads((out / "train" / "000000" / "scene_gt.json").read_text())
    assert gt["0"][0]["obj_id"] == 101
