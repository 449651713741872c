"""The robot scene (`pvbench render --scene robot`): labels, physics, the underwater model, determinism, bad input.

Small images (320x240 or 160x120) keep the file fast; physics tests run the
robot alone (no GL).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from pvbench.cli import main
from pvbench.dataset import BopDataset
from pvbench.errors import PvbenchError
from pvbench.geometry.camera import LINEMOD_CAMERA
from pvbench.geometry.raster import mask_iou, rasterize_silhouette
from pvbench.occluders.occlusion import OcclusionSpec
from pvbench.render import backends
from pvbench.render.robot import model as rm
from pvbench.render.robot import physics as rp
from pvbench.render.config import RenderConfig
from pvbench.render.robot.underwater import WATER_COLOUR, WaterOptics, apply_underwater
from helpers import cli, tree_digest

ENVS = ("land", "surface", "underwater")
SMALL = LINEMOD_CAMERA.resized(320, 240)
TINY = ["--size", "160x120", "--distance", "0.3:0.5", "--split", "train", "--no-check"]



def robot_config(env: str, **kw) -> RenderConfig:
    base = dict(objects=("duck", "cat"), scene="robot", env=env, camera=SMALL, distance=(0.35, 0.6))
    base.update(kw)
    return RenderConfig(**base)


@pytest.fixture(scope="module", params=ENVS)
def rendered(request, models):
    """(env, scene, samples): three frames of each environment at 320x240."""
    from pvbench.render.scenes import make_scene

    scene = make_scene(robot_config(request.param), models)
    samples = [scene.render("train", i) for i in range(3)]
    yield request.param, scene, samples
    scene.close()


# --- labels ---------------------------------------------------------------------------------


def test_full_masks_match_reprojected_models(rendered, models):
    env, _, samples = rendered
    ious = []
    for s in samples:
        assert s.label.environment == env
        for gt_id, t in enumerate(s.label.targets):
            mesh = models.mesh(t.obj_id)
            sil = rasterize_silhouette(s.label.camera.K, t.T_m2c, mesh.vertices, mesh.faces, SMALL.width, SMALL.height)
            ious.append(mask_iou(sil, s.masks[gt_id]))
    assert len(ious) == 6
    assert min(ious) >= 0.98, (env, ious)


def test_occlusion_is_measured_and_reached(rendered):
    env, scene, samples = rendered
    for s in samples:
        for gt_id, t in enumerate(s.label.targets):
            vis, full = s.masks_visib[gt_id], s.masks[gt_id]
            assert not (vis & ~full).any()
            assert t.px_count_visib == vis.sum() and t.px_count_all >= full.sum()
            assert t.occlusion_measured == pytest.approx(1 - t.px_count_visib / t.px_count_all)
            assert abs(t.occlusion_measured - t.occlusion_requested) <= scene.cfg.tolerance
            kp = t.keypoints_2d
            assert kp.shape == (9, 2) and np.all(np.isfinite(kp))
        assert s.depth.dtype == np.uint16 and (s.depth > 0).any()
        assert s.label.extra["robot"]["behaviour"] == {"land": "walk", "surface": "float", "underwater": "dive"}[env]


def test_label_pose_is_mujocos_camera_and_body_pose(rendered):
    """T_m2c = CV_TO_GL @ inv(T_cam_world_gl) @ T_obj_world, read back from MuJoCo after the frame."""
    _, scene, samples = rendered
    s = scene.render("train", 7)
    d, cam = scene.data, scene.robot.camera
    for t in s.label.targets:
        body = scene.world.objects[t.obj_id].body
        T_ow = np.eye(4)
        T_ow[:3, :3], T_ow[:3, 3] = d.xmat[body].reshape(3, 3), d.xpos[body]
        T_cw = np.eye(4)
        T_cw[:3, :3], T_cw[:3, 3] = d.cam_xmat[cam].reshape(3, 3), d.cam_xpos[cam]
        expected = np.diag([1.0, -1.0, -1.0, 1.0]) @ np.linalg.inv(T_cw) @ T_ow
        np.testing.assert_allclose(t.T_m2c, expected, atol=1e-9)
        assert t.T_m2c[2, 3] > 0  # in front of the camera (OpenCV: z forward)
    np.testing.assert_allclose(s.label.camera.K, SMALL.K)


def test_same_frames_in_any_order(rendered):
    """A scene keeps no state between frames: frame 2 is the same after frame 0 as on its own."""
    _, scene, samples = rendered
    again = scene.render("train", 2)
    first = scene.render("train", 0)
    assert np.array_equal(again.rgb, samples[2].rgb) and np.array_equal(again.depth, samples[2].depth)
    assert np.array_equal(first.rgb, samples[0].rgb)
    for a, b in zip(again.label.targets, samples[2].label.targets):
        np.testing.assert_array_equal(a.T_m2c, b.T_m2c)


def test_occlusion_zero_and_one_target_per_image(models):
    from pvbench.render.scenes import make_scene

    scene = make_scene(robot_config("land", occlusion=OcclusionSpec(0.0, 0.0), one_per_image=True,
                                    occluder_kinds=("primitives",)), models)
    for i in range(2):
        s = scene.render("test", i)
        assert len(s.label.targets) == 1
        assert s.label.targets[0].occlusion_measured <= scene.cfg.tolerance
    scene.close()


# --- physics -----------------------------------------------------------------------------------


def _robot(env: str):
    import mujoco

    m, d = rm.physics_world(env)
    h = rp.RobotHandles(m)
    mujoco.mj_forward(m, d)
    return m, d, h


def test_robot_figures():
    m, _, h = _robot("land")
    assert h.mass == pytest.approx(6.0, abs=0.01)
    assert m.nu == 12 and len(h.servos) == 8 and len(h.jets) == 4
    assert h.max_thrust == pytest.approx(1.5)
    mw, _, hw = _robot("underwater")
    net = (rp.RHO_WATER * rp.HULL_VOLUME - hw.mass) * rp.GRAVITY
    assert 0.5 < net < 5.0  # flooded ballast: just positively buoyant under water


def test_floats_in_its_band_on_the_surface():
    """Released 0.3 m above the water, it settles with its centre 0.005 to 0.025 m above the surface."""
    import mujoco

    m, d, h = _robot("surface")
    d.qpos[h.qpos : h.qpos + 3] = (0.0, 0.0, 0.3 + rp.HULL_RADIUS)
    mujoco.mj_forward(m, d)
    rp.simulate(m, d, h, rp.Command("idle"), 6.0, rp.Hydro())
    z = float(d.xpos[h.hull][2])
    predicted = rp.HULL_RADIUS - rp.floating_depth(h.mass)  # 0.0152 m for 6.0 kg
    assert 0.005 <= z <= 0.025 and z == pytest.approx(predicted, abs=0.003), z
    assert abs(d.qvel[h.qvel + 2]) < 0.01
    assert d.xmat[h.hull][8] > 0.99  # upright


def test_jets_move_it_in_the_commanded_direction_on_the_surface():
    import mujoco

    m, d, h = _robot("surface")
    d.qpos[h.qpos : h.qpos + 3] = (0.0, 0.0, rp.HULL_RADIUS - rp.floating_depth(h.mass))
    d.qpos[h.servo_qpos] = rp.posture(rp.KNEE_CRUISE)
    mujoco.mj_forward(m, d)
    heading = 2.0
    direction = np.array([np.cos(heading), np.sin(heading), 0.0])
    start = d.xpos[h.hull].copy()
    rp.simulate(m, d, h, rp.Command("float", direction=direction, effort=0.8), 4.0, rp.Hydro())
    move = d.xpos[h.hull] - start
    along = float(move @ direction)
    across = float(np.linalg.norm(move[:2] - along * direction[:2]))
    assert along > 0.5 and across < 0.1 * along, move
    assert abs(d.xpos[h.hull][2]) < 0.05  # still afloat


def test_thrust_down_makes_it_dive_under_water():
    import mujoco

    m, d, h = _robot("underwater")
    d.qpos[h.qpos : h.qpos + 3] = (0.0, 0.0, -1.0)
    d.qpos[h.servo_qpos] = rp.posture(rp.swim_knee([0.0, 0.0, -1.0]))
    mujoco.mj_forward(m, d)
    rp.simulate(m, d, h, rp.Command("dive", direction=np.array([0.0, 0.0, -1.0]), effort=1.0), 3.0, rp.Hydro())
    dived = -1.0 - float(d.xpos[h.hull][2])
    assert dived > 0.3, dived
    # without thrust the same robot rises: the dive is the jets' doing
    m2, d2, h2 = _robot("underwater")
    d2.qpos[h2.qpos : h2.qpos + 3] = (0.0, 0.0, -1.0)
    mujoco.mj_forward(m2, d2)
    rp.simulate(m2, d2, h2, rp.Command("idle"), 3.0, rp.Hydro())
    assert d2.xpos[h2.hull][2] > -1.0


def test_gait_walks_a_body_length_in_ten_seconds_without_falling():
    import mujoco

    m, d, h = _robot("land")
    d.qpos[h.qpos : h.qpos + 3] = (0.0, 0.0, 0.206)
    d.qpos[h.servo_qpos] = rp.gait_targets(0.0)
    mujoco.mj_forward(m, d)
    start = d.xpos[h.hull].copy()
    lowest_up, lowest_z = 1.0, 1.0
    for k in range(20):
        rp.simulate(m, d, h, rp.Command("walk"), 0.5, None, t0=0.5 * k)
        lowest_up = min(lowest_up, float(d.xmat[h.hull][8]))
        lowest_z = min(lowest_z, float(d.xpos[h.hull][2]))
    forward = float((d.xpos[h.hull] - start)[0])
    assert forward >= 0.30, forward  # one body length: the hull's diameter
    assert lowest_up > 0.9 and lowest_z > 0.15, (lowest_up, lowest_z)


def test_buoyancy_is_the_submerged_cap():
    R = rp.HULL_RADIUS
    assert rp.cap_volume(0.0) == 0.0
    assert rp.cap_volume(2 * R) == pytest.approx(rp.HULL_VOLUME)
    assert rp.cap_volume(R) == pytest.approx(rp.HULL_VOLUME / 2)
    hydro = rp.Hydro()
    z = np.zeros(3)
    f, _, frac = hydro.wrench(np.array([0.0, 0.0, -1.0]), z, z, z, 0.0)
    assert frac == pytest.approx(1.0) and f[2] == pytest.approx(rp.RHO_WATER * rp.GRAVITY * rp.HULL_VOLUME)
    f, _, frac = hydro.wrench(np.array([0.0, 0.0, 1.0]), z, z, z, 0.0)
    assert frac == 0.0 and not f.any()


# --- the underwater image model ---------------------------------------------------------------------


def _target_image(depth_m: float):
    H, W = 60, 80
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[:] = (220, 190, 40)  # a yellow target filling the view
    depth = np.full((H, W), depth_m, np.float32)
    return rgb, depth


def test_far_targets_fade_to_the_water_colour():
    water = np.asarray(WATER_COLOUR) * 255
    optics = WaterOptics(turbidity=1.0, caustics=0.0, particles=0)
    K = SMALL.K
    dist = []
    for z in (0.5, 1.0, 3.0, 30.0):
        rgb, depth = _target_image(z)
        out = apply_underwater(rgb, depth, K, optics, np.random.default_rng(0))
        dist.append(float(np.linalg.norm(out.reshape(-1, 3).mean(axis=0) - water)))
    assert dist[0] > dist[1] > dist[2] > dist[3], dist
    assert dist[2] < 0.7 * dist[0]  # measurably closer at 3 m than at 0.5 m
    assert dist[3] < 10  # far away: the water colour
    murky = apply_underwater(*_target_image(3.0), K, WaterOptics(turbidity=3.0, caustics=0.0, particles=0),
                             np.random.default_rng(0))
    assert np.linalg.norm(murky.reshape(-1, 3).mean(axis=0) - water) < dist[2]


def test_turbidity_zero_is_the_plain_render():
    rgb = np.random.default_rng(1).integers(0, 256, (40, 50, 3), dtype=np.uint8)
    depth = np.random.default_rng(2).uniform(0, 5, (40, 50)).astype(np.float32)
    out = apply_underwater(rgb, depth, SMALL.K, WaterOptics(turbidity=0.0), np.random.default_rng(0))
    assert out is rgb or np.array_equal(out, rgb)


def test_underwater_scene_fades_with_turbidity_and_keeps_labels(models):
    """Same frame with turbidity 0 (the plain render) and 2: labels identical; the target shifts towards the water colour."""
    from pvbench.render.scenes import make_scene

    plain = make_scene(robot_config("underwater", extra={"turbidity": 0.0}), models).render("train", 1)
    murky = make_scene(robot_config("underwater", extra={"turbidity": 2.0, "particles": 0}), models).render("train", 1)
    assert np.array_equal(plain.depth, murky.depth)
    for a, b in zip(plain.masks_visib, murky.masks_visib):
        assert np.array_equal(a, b)
    water = np.asarray(WATER_COLOUR) * 255
    vis = plain.masks_visib[0]
    d_plain = np.linalg.norm(plain.rgb[vis].mean(axis=0) - water)
    d_murky = np.linalg.norm(murky.rgb[vis].mean(axis=0) - water)
    assert d_murky < d_plain
    sky = plain.depth == 0
    if sky.any():  # open water: the veiling light itself
        assert np.abs(murky.rgb[sky].mean(axis=0) - water).max() < 8


# --- the CLI: determinism, workers, resume, bad input -------------------------------------------------


def test_same_seed_same_bytes_workers_and_resume(tmp_path):
    base = ["render", "--scene", "robot", "--env", "surface", *TINY, "--seed", "3"]
    ref = tmp_path / "ref"
    assert main([*base, "--count", "4", "--out", str(ref)]) == 0
    pvb = json.loads((ref / "train" / "000000" / "scene_pvbench.json").read_text())
    assert {r["environment"] for r in pvb.values()} == {"surface"}
    two = tmp_path / "two"
    proc = cli(*base, "--count", "4", "--out", str(two), "--workers", "2")
    assert proc.returncode == 0, proc.stderr
    assert tree_digest(two) == tree_digest(ref)
    part = tmp_path / "part"
    assert main([*base, "--count", "2", "--out", str(part)]) == 0
    assert main([*base, "--count", "4", "--out", str(part)]) == 0
    a, b = tree_digest(part), tree_digest(ref)
    assert {k: v for k, v in a.items() if k != "pvbench_manifest.json"} == {
        k: v for k, v in b.items() if k != "pvbench_manifest.json"}


@pytest.mark.skipif("osmesa" not in backends.available_backends(), reason="OSMesa not installed")
def test_osmesa_backend_labels_match(tmp_path, models):
    out = tmp_path / "osm"
    proc = cli("render", "--scene", "robot", "--env", "underwater", "--size", "320x240", "--distance", "0.35:0.6",
               "--split", "train", "--count", "2", "--backend", "osmesa", "--out", str(out), "--no-check")
    assert proc.returncode == 0, proc.stderr
    ds = BopDataset(out, "train")
    for lab in ds.labels:
        s = ds.load(lab, depth=False)
        for gt_id, t in enumerate(lab.targets):
            mesh = models.mesh(t.obj_id)
            sil = rasterize_silhouette(lab.camera.K, t.T_m2c, mesh.vertices, mesh.faces, 320, 240)
            assert mask_iou(sil, s.masks[gt_id]) >= 0.98


def test_robot_dataset_passes_the_checker_and_previews(tmp_path):
    out = tmp_path / "land"
    preview = tmp_path / "preview.png"
    args = ["render", "--scene", "robot", "--env", "land", "--size", "320x240", "--distance", "0.35:0.6",
            "--split", "train", "--count", "2", "--out", str(out), "--preview", str(preview)]
    assert main(args) == 0
    assert preview.is_file() and preview.stat().st_size > 1000
    ds = BopDataset(out, "train")
    assert len(ds) == 2
    cam = json.loads((out / "camera.json").read_text())
    np.testing.assert_allclose(ds.labels[0].camera.K, [[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]])


def test_unknown_environment(models):
    from pvbench.render.scenes import make_scene

    with pytest.raises(PvbenchError, match="unknown environment 'moon'; expected one of land, surface, underwater"):
        make_scene(robot_config("moon"), models)
    proc = cli("render", "--scene", "robot", "--env", "moon", "--count", "1")
    assert proc.returncode == 2 and "moon" in proc.stderr


def test_object_that_does_not_fit(tmp_path, models):
    from pvbench.dataset.models import ModelSet
    from pvbench.mesh import mesh_from_arrays

    s = 0.6  # a 1.2 m cube: four times the robot
    V = np.array([[x, y, z] for x in (-s, s) for y in (-s, s) for z in (-s, s)])
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    big = ModelSet.from_meshes({30: ("crate", mesh_from_arrays(V, F, name="crate")), 9: ("duck", models.mesh(9))})
    folder = tmp_path / "models"
    big.write(folder)
    out = tmp_path / "o"
    proc = cli("render", "--scene", "robot", "--models", str(folder), "--objects", "crate", *TINY, "--count", "1",
               "--out", str(out))
    assert proc.returncode == 2
    assert "does not fit the robot scene" in proc.stderr and "crate" in proc.stderr, proc.stderr
    assert not list(out.rglob("rgb/*.png"))


def test_unreachable_occlusion_is_an_error_and_nothing_is_damaged(tmp_path):
    existing = tmp_path / "existing"
    base = ["render", "--scene", "robot", "--env", "land", *TINY]
    assert main([*base, "--count", "2", "--out", str(existing)]) == 0
    digest = tree_digest(existing)
    # every model is a target and only 'objects' may occlude: nothing can hide 90 %
    every = "ape,can,cat,driller,duck,eggbox,glue,holepuncher"
    bad = [*base, "--objects", every, "--one-per-image", "--occluders", "objects", "--occlusion", "0.9", "--count", "2"]
    out = tmp_path / "bad"
    proc = cli(*bad, "--out", str(out))
    assert proc.returncode == 2
    error = proc.stderr.strip().splitlines()[-1]  # after the progress bar
    assert error.startswith("pvbench render: error: image ") and "no placement reached the requested occlusion" in error
    assert "Traceback" not in proc.stderr
    # an image the scatter happened to hide enough may be there, but never one without its labels
    scene = out / "train" / "000000"
    records = json.loads((scene / "scene_gt.json").read_text()) if (scene / "scene_gt.json").exists() else {}
    assert {int(p.stem) for p in scene.glob("rgb/*.png")} == {int(k) for k in records}
    assert len(records) < 2
    # the same bad settings on an existing dataset are refused and change nothing
    proc = cli(*bad, "--out", str(existing))
    assert proc.returncode == 2 and "different config" in proc.stderr
    assert tree_digest(existing) == digest


@pytest.mark.parametrize("env", ["land", "surface", "underwater"])
def test_close_truncated_views_of_the_dock_module_keep_exact_labels(models, env):
    """--truncation: the recovery module close up, partly outside the image; BOP's accounting of the border
    (on the surface the water and the border together stay within the request)."""
    from pvbench.dataset.models import open_models
    from pvbench.render.scenes import make_scene

    dock = open_models("dock")
    cfg = RenderConfig(objects=("dock",), scene="robot", env=env, camera=SMALL, distance=(0.3, 0.8),
                       occlusion=OcclusionSpec(0.0, 0.8), truncation=0.6, models="dock", seed=3)
    assert cfg.identity()["truncation"] == 0.6
    assert cfg.identity()["truncation_revision"] == 2  # patches sized by the need, the draught leaving the border its share
    assert "truncation" not in robot_config(env).identity()  # older configs keep their hash
    scene = make_scene(cfg, dock)
    try:
        samples = [scene.render("train", i) for i in range(12)]
    finally:
        scene.close()
    beyond = []
    for s in samples:
        for gt_id, t in enumerate(s.label.targets):
            mesh = dock.mesh(t.obj_id)
            pad = 320
            sil = rasterize_silhouette(s.label.camera.K, t.T_m2c, mesh.vertices, mesh.faces, 320, 240, pad=pad)
            inside = sil[pad:pad + 240, pad:pad + 320]
            assert mask_iou(inside, s.masks[gt_id]) >= 0.98
            assert t.px_count_all == pytest.approx(sil.sum(), rel=0.02)  # the pixels beyond the border counted
            beyond.append(1 - inside.sum() / sil.sum())
            occ = 1 - s.masks_visib[gt_id].sum() / t.px_count_all
            assert abs(occ - t.occlusion_requested) <= cfg.tolerance + 1e-9
    assert max(beyond) > 0.1, f"no view was truncated: {beyond}"


def test_a_patch_for_a_target_that_fills_the_view_is_sized_by_what_it_must_hide():
    """Close up, a patch as wide as the target is as large as the image and hides too much wherever it lies."""
    import numpy as np

    from pvbench.render import occlusion_control as oc

    rng = np.random.default_rng(0)
    for need in (500, 5_000, 40_000, 400_000):
        for grow in (1.0, 1.3, 2.2):
            w, h = oc.patch_size_for_need(rng, need, grow, (480, 640))
            assert w <= 0.9 * 640 + 1e-6 and h <= 0.9 * 480 + 1e-6
            if 3.0 * need * grow**2 < 0.25 * 480 * 640:  # not capped by the image: 1.5 to 3 times the need
                assert 1.5 * need * grow**2 - 1e-6 <= w * h <= 3.0 * need * grow**2 + 1e-6


@pytest.mark.parametrize("env,seed,indices", [("land", 17, [69]), ("surface", 18, list(range(12)))])
def test_the_docking_studys_close_views_render_at_full_size(models, env, seed, indices):
    """The close views of scripts/dock_models.sh (the module 0.4-1 m away, up to 0.7 outside the 640x480
    image, occlusion 0-0.8). On land, image 69 of seed 17 failed in all its 40 draws when a patch was as
    wide as the module (as large as the image, it hid too much wherever it lay); on the surface, image 10 of
    seed 18 failed when the water's draught was drawn from the request alone, the border hiding its own
    share on top."""
    from pvbench.cli import build_parser
    from pvbench.commands.render import build_config
    from pvbench.dataset.models import open_models
    from pvbench.render.scenes import make_scene

    argv = ["render", "--scene", "robot", "--env", env, "--models", "dock", "--objects", "dock", "--occlusion", "0:0.8",
            "--distance", "0.4:1.0", "--truncation", "0.7", "--seed", str(seed), "--out", "unused"]
    cfg = build_config(build_parser(argv).parse_args(argv))  # the script's settings, as its command gives them
    scene = make_scene(cfg, open_models("dock"))
    try:
        samples = [scene.render("train", i) for i in indices]
    finally:
        scene.close()
    for s in samples:
        for gt_id, t in enumerate(s.label.targets):
            occ = 1 - s.masks_visib[gt_id].sum() / t.px_count_all
            assert abs(occ - t.occlusion_requested) <= cfg.tolerance + 1e-9
