"""Docking with a trained model: the target check, tracking by the filter's prediction, a full episode."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from helpers import cli

from pvbench.errors import PvbenchError
from pvbench.tasks.dock.episode import DockConfig, DockWorld, episode_rng, run_episode
from pvbench.tasks.dock.estimators import make_estimator
from pvbench.tasks.dock.filter import FilterConfig, TargetFilter


@pytest.fixture(scope="module")
def duck_model(tmp_path_factory) -> Path:
    """A few steps of a two-stage pvnet on duck: enough to run, not to dock."""
    root = tmp_path_factory.mktemp("dock-model")
    data = root / "duck"
    p = cli("render", "--objects", "duck", "--occlusion", "0:0.3", "--split", "train", "--count", "8",
            "--out", str(data), "--no-check", "--workers", "1")
    assert p.returncode == 0, p.stderr
    p = cli("train", "--variant", "pvnet", "--objects", "duck", "--profile", "tiny", "--steps", "6", "--data", str(data),
            "--object-crop", "64", "--out", str(root / "m"), "--no-progress")
    assert p.returncode == 0, p.stderr
    return root / "m"


def test_a_model_of_another_object_than_the_target_is_refused(duck_model) -> None:
    with pytest.raises(PvbenchError, match="trained on duck, not on the docking target"):
        make_estimator(str(duck_model), obj_id=101, keypoints_3d=np.zeros((9, 3)), points=np.zeros((4, 3)),
                       diameter=0.5, camera=None, pose_noise=0.0, rng=np.random.default_rng(0), seed=0)
    p = cli("task", "dock", "--env", "land", "--estimator", str(duck_model), "--episodes", "1")
    assert p.returncode == 2 and "trained on duck" in p.stderr


def test_the_filters_prediction_is_the_targets_pose_in_the_camera() -> None:
    world = DockWorld(DockConfig(env="land"), render=False)
    try:
        world._setup(episode_rng(0, 1))
        import mujoco

        from pvbench.render.robot.frame import camera_view, kinematics, pose_label

        kinematics(world.model, world.data)
        mujoco.mj_forward(world.model, world.data)
        T_true = pose_label(world.data, world.robot.camera, world.prop.body)
        view = camera_view(world.data, world.robot.camera)
        f_w = view.to_world(T_true[:3, :3] @ world.face_point + T_true[:3, 3])
        n_w = view.R @ (T_true[:3, :3] @ world.face_normal)
        flt = TargetFilter(FilterConfig())
        flt.update(np.array([*f_w, math.atan2(n_w[1], n_w[0])]), float(np.linalg.norm(T_true[:3, 3])), 0.0)
        T = world.predicted_pose(flt, 0.0)
        assert np.allclose(T[:3, 3], T_true[:3, 3], atol=1e-6) and np.allclose(T[:3, :3], T_true[:3, :3], atol=1e-6)
    finally:
        world.close()


def test_tracking_skips_the_whole_image_pass(duck_model, monkeypatch) -> None:
    from pvbench.dataset.images import read_rgb
    from pvbench.dataset.reader import BopDataset
    from pvbench.pvnet.predict import Predictor

    p = Predictor(duck_model, device="cpu")
    data = Path(p.meta.data["root"])
    lab = BopDataset(data, "train").labels[0]
    rgb, T = read_rgb(lab.rgb_path), lab.targets[0].T_m2c
    sizes, net = [], p.model

    def recording(x):
        sizes.append(tuple(x.shape[2:]))
        return net(x)

    monkeypatch.setattr(p, "model", recording)
    p.predict(rgb, lab.camera)
    assert sizes[0] != (64, 64) and sizes[1:] == [(64, 64), (64, 64)]  # whole image, then two crops
    sizes.clear()
    p.predict(rgb, lab.camera, prior={9: T})
    assert sizes == [(64, 64), (64, 64)]
    sizes.clear()
    behind = T.copy()
    behind[2, 3] = -1.0
    p.predict(rgb, lab.camera, prior={9: behind})  # no use: the whole-image pass runs
    assert sizes[0] != (64, 64)
    with pytest.raises(PvbenchError, match="4x4"):
        p.predict(rgb, lab.camera, prior={9: np.eye(3)})


@pytest.mark.parametrize("tracking", [True, False])
def test_a_model_episode_runs_with_and_without_tracking(duck_model, tracking, monkeypatch) -> None:
    import pvbench.tasks.dock.estimators as est

    priors = []
    original = est.ModelEstimator.__call__

    def perfect(self, frame):  # the model runs (with its prior), the loop gets the truth while in view
        priors.append(frame.prior is not None)
        original(self, frame)
        return frame.T_true if frame.in_view() else None

    monkeypatch.setattr(est.ModelEstimator, "__call__", perfect)
    world = DockWorld(DockConfig(env="land", target="duck", time_limit=3.0, tracking=tracking), render=True)
    try:
        row = run_episode(world, str(duck_model), 0, 3).as_row()  # episode 3: the duck in view from the start
    finally:
        world.close()
    assert row["ticks"] == len(priors) == 16
    assert row["estimator"].endswith(":m" if tracking else ":m:no-tracking")
    seen = row["estimate_fraction"]
    if tracking:  # once the filter holds an estimate, every later frame carries its prediction
        assert seen > 0.5 and sum(priors) >= int(seen * len(priors)) - 1
    else:
        assert not any(priors)
