"""The robot scene: what the spherical amphibious robot's camera sees, with exact labels.

The MuJoCo world (:mod:`pvbench.render.robot.model`) holds the robot, one of
three environments and every object model as a posable prop. Per image (all
draws from the image's own generator, :func:`~pvbench.render.config.image_seed`):

1. **Physics** (:mod:`pvbench.render.robot.motion`): the robot acts for a
   seeded while (walks, floats and cruises, or dives); its camera's pose is
   read from the simulation state.
2. **Targets** (:mod:`pvbench.render.robot.targets`) are put where the robot
   looks, on the ground, the seabed or the waves, or hovering under water.
3. **Natural scatter** (:mod:`pvbench.render.robot.surroundings`) is strewn
   over the view; what it hides of a target counts towards that target's
   occlusion (a piece that hides more than the request is removed).
4. **Occluders** top each target up to its requested occlusion as in the
   object scene (:mod:`pvbench.render.occlusion_control`), physical props
   placed across the line of sight (:mod:`pvbench.render.robot.occluders`).
5. **Images and labels**: one segmentation + depth pass of the whole scene
   (visible masks, depth), one of the targets alone (full masks; targets never
   overlap each other), then one colour pass, whose outlines are softened
   (:func:`soften_edges`); under water the image model of
   :mod:`pvbench.render.robot.underwater` is applied to the colour with the
   rendered depth. ``T_m2c`` comes from MuJoCo's camera and body poses
   (:func:`~pvbench.render.robot.frame.pose_label`); K is
   ``RenderConfig.camera`` (LINEMOD's by default), imposed on MuJoCo's
   frustum (:mod:`pvbench.render.robot.mujoco_engine`), so ``camera.json``,
   every ``cam_K`` and the object scene's datasets agree.

An image whose targets do not all land within ``tolerance`` of their request
is drawn again (the physics is kept), up to
:data:`~pvbench.render.occlusion_control.MAX_ATTEMPTS` times, then an error.
Options in ``RenderConfig.extra``: :mod:`pvbench.render.robot.config`. Each
label's ``extra["robot"]`` records the behaviour, the simulated time and the
hull's world pose.
"""

from __future__ import annotations

import numpy as np

from pvbench.dataset.labels import Sample
from pvbench.dataset.models import ModelSet
from pvbench.occluders.kinds import Patch
from pvbench.render import labelling
from pvbench.render import occlusion_control as oc
from pvbench.render.config import RenderConfig, image_seed
from pvbench.render.effects import apply_effects
from pvbench.render.robot import model as rm
from pvbench.render.robot import physics as rp
from pvbench.render.robot.config import DEFAULT_WAVES, MIN_PIXELS, check_config
from pvbench.render.robot.frame import View, camera_view, kinematics, pose_label
from pvbench.render.robot.motion import simulate
from pvbench.render.robot.occluders import OccluderPlacer
from pvbench.render.robot.surroundings import Surroundings
from pvbench.render.robot.targets import Target, TargetLayout, targets_window
from pvbench.render.robot.underwater import WaterOptics, apply_underwater

ALL_GROUPS = {rm.GROUP_WORLD, rm.GROUP_SCATTER, rm.GROUP_TARGET, rm.GROUP_OCCLUDER}
SEEN_GROUPS = {rm.GROUP_WORLD, rm.GROUP_SCATTER, rm.GROUP_TARGET}  # before the occluders
WATER_STREAM = 0x57A7E4  # the underwater model's own random stream (seeded from the image seed)


class RobotScene:
    """Renders images of a :class:`RenderConfig` with ``scene="robot"`` (one instance per process)."""

    def __init__(self, config: RenderConfig, models: ModelSet):
        check_config(config, models)
        self.cfg = config
        self.models = models
        self.cam = config.camera
        self.env = config.env
        self.target_ids = [models.id_of(n) for n in config.objects]
        self.wave_amplitude = float(config.extra.get("waves", DEFAULT_WAVES))
        self.world = rm.build_world(config.env, models, self.target_ids, self.cam.width, self.cam.height,
                                    self.wave_amplitude, fy=self.cam.fy)
        self.model, self.data = self.world.model, self.world.data
        self.robot = rp.RobotHandles(self.model)
        from pvbench.render.robot.mujoco_engine import MjEngine

        self.engine = MjEngine(self.model, self.cam, self.robot.camera)
        self.optics = WaterOptics.from_extra(config.extra)
        self.surroundings = Surroundings(self.env, self.world, models)
        self.targets = TargetLayout(config, models, self.surroundings)
        self.occluders = OccluderPlacer(config, models, self.surroundings, self.engine, self.robot.camera,
                                        self.target_ids)
        self._calibrate()

    def _calibrate(self) -> None:
        import mujoco

        w, d = self.world, self.data
        mujoco.mj_resetData(self.model, d)
        d.qpos[self.robot.qpos : self.robot.qpos + 3] = (0.0, 0.0, 50.0)  # clear of the world
        mujoco.mj_forward(self.model, d)
        view = self._view()
        calib = w.calib
        idx = w.props.index(calib)

        def place_quad(centre_c: np.ndarray, half: float) -> None:
            w.set_scale(calib, half)
            w.place(calib, view.to_world(centre_c), view.R)
            mujoco.mj_kinematics(self.model, d)

        self.engine.calibrate(d, place_quad, idx, w.geom_owner, rm.GROUP_CALIB)
        w.park(calib)
        mujoco.mj_resetData(self.model, d)

    def gl_info(self) -> dict:
        return {**self.engine.gl_info(), "pixel_offset": list(self.engine.pixel_offset), "renderer": "mujoco"}

    def close(self) -> None:
        self.engine.close()

    def _view(self) -> View:
        return camera_view(self.data, self.robot.camera)

    def _kinematics(self) -> None:
        kinematics(self.model, self.data)

    # --- one image -----------------------------------------------------------------------------

    def render(self, split: str, index: int) -> Sample:
        """Render image ``index`` of ``split`` (deterministic for the config and backend)."""
        seed = image_seed(self.cfg.seed, split, index)
        rng = np.random.default_rng(seed)
        ids = labelling.image_targets(self.target_ids, index, self.cfg.one_per_image)
        episode = simulate(rng, self.env, self.world, self.robot)
        if episode.waves is not None:
            self.surroundings.waves = episode.waves
        self.surroundings.sim_time = episode.sim_time
        water_rng = np.random.default_rng(np.random.SeedSequence([seed, WATER_STREAM]))
        frame = oc.first_success(lambda: self._attempt(rng, ids, water_rng))
        if isinstance(frame, str):
            raise oc.unreachable(f"image {index} of {split} ({self.env})", self.cfg.tolerance, frame)
        sample = labelling.make_sample(split, index, seed, self.cam, self.cfg.depth_scale, self.env, frame,
                                       extra={"robot": episode.state})
        sample.rgb = apply_effects(sample.rgb, self.cfg.effects, seed)  # the labels stay the clean scene's
        return sample

    def _attempt(self, rng: np.random.Generator, ids: list[int], water_rng: np.random.Generator):
        """One draw of the frame's scene: ``(rgb, depth_raw, labels, masks, visibs)``, or why it failed."""
        w = self.world
        for p in w.props:
            w.park(p)
        self._kinematics()
        view = self._view()
        self.surroundings.set_light(rng)
        if self.env == "surface":
            self.surroundings.shape_waves()
        targets = self._measure_targets(rng, ids, view)
        if isinstance(targets, str):
            return targets
        self._scatter(rng, targets, view)
        used: set[str] = set()
        patches: list[tuple[Patch, int, int]] = []

        def place(t: Target, need: int, others: np.ndarray) -> bool:
            return self.occluders.place(rng, t, need, others, used, patches, view)

        failed = oc.hide_targets(rng, targets, self.cfg.occluders_per_target, place,
                                 "the environment hides a target beyond its occlusion")
        if failed:
            return failed
        return self._final_passes(targets, patches, view, water_rng)

    def _measure_targets(self, rng: np.random.Generator, ids: list[int], view: View) -> list[Target] | str:
        """Targets placed (afloat at their draught on the surface) and measured alone, or why not."""
        w, eng, cam = self.world, self.engine, self.cam
        W, H = cam.width, cam.height
        targets = self.targets.place(rng, ids, view)
        if targets is None:
            return "targets do not fit in the robot's view without overlapping"
        self._kinematics()
        floating = self.env == "surface"
        owner, depth_t = eng.segment(self.data, {rm.GROUP_TARGET}, w.geom_owner, floating,
                                     targets_window(targets, W, H))
        if floating:
            if not self.targets.float_targets(rng, targets, owner, depth_t, view):
                return "floating targets overlap in the image"
            self._kinematics()
            owner, _ = eng.segment(self.data, {rm.GROUP_TARGET}, w.geom_owner, False, targets_window(targets, W, H))
        for t in targets:
            t.T = pose_label(self.data, self.robot.camera, t.prop.body)
            t.full = owner == w.props.index(t.prop)
            n_in = int(t.full.sum())
            if n_in < MIN_PIXELS:
                return "a target is too small in the image"
            t.px_all = n_in + labelling.pixels_beyond_border(cam, self.models, t.obj_id, t.T, t.full)
        return targets

    def _scatter(self, rng: np.random.Generator, targets: list[Target], view: View) -> None:
        """Strew natural scatter and measure what it hides (``t.visible``); a piece hiding too much goes."""
        w, eng = self.world, self.engine
        # every target lies in this window: the passes that only measure targets render it alone
        roi = targets_window(targets, self.cam.width, self.cam.height)
        self.surroundings.scatter(rng, targets, view, self.data.xpos[self.robot.hull][:2])
        self._kinematics()
        vis_owner, _ = eng.segment(self.data, SEEN_GROUPS, w.geom_owner, False, roi)
        removed = False
        for t in targets:
            t.visible = t.full & (vis_owner == w.props.index(t.prop))
            hidden = 1.0 - t.visible.sum() / t.px_all
            if hidden > t.occ + oc.AIM:
                for k in np.unique(vis_owner[t.full & ~t.visible]):
                    if k >= 0 and w.props[k].group == rm.GROUP_SCATTER:
                        w.park(w.props[k])
                        removed = True
        if removed:
            self._kinematics()
            vis_owner, _ = eng.segment(self.data, SEEN_GROUPS, w.geom_owner, False, roi)
            for t in targets:
                t.visible = t.full & (vis_owner == w.props.index(t.prop))

    def _final_passes(self, targets: list[Target], patches: list[tuple[Patch, int, int]], view: View,
                      water_rng: np.random.Generator):
        """Masks and depth first (an attempt that misses its occlusion stops there), then colour."""
        w, eng, cam = self.world, self.engine, self.cam
        self._kinematics()
        owner, depth = eng.segment(self.data, ALL_GROUPS, w.geom_owner)
        patch_mask = labelling.patch_mask(patches, (cam.height, cam.width))
        visible = [t.full & (owner == w.props.index(t.prop)) & ~patch_mask for t in targets]
        measured = labelling.measure_targets(targets, visible, self.cfg.tolerance, cam, self.models)
        if isinstance(measured, str):
            return measured
        labels, masks, visibs = measured
        depth_m = depth.astype(np.float64)
        if patches:  # cut-outs just in front of the nearest target behind them
            near = []
            for t in targets:
                own = t.full & (owner == w.props.index(t.prop))
                near.append(float(depth[own].min()) if own.any()
                            else float(t.T[2, 3]) - 0.5 * self.models.mesh(t.obj_id).diameter)
            depth_m[patch_mask] = 0.9 * min(near)
        rgb = soften_edges(eng.color(self.data, ALL_GROUPS), owner, depth)
        labelling.paste_patches(rgb, patches)
        if self.env == "underwater" and self.optics.turbidity > 0:
            # its own generator: the water's look never changes the scene's draws
            pts = world_points(cam.K, depth_m, view) if self.optics.caustics > 0 else None
            rgb = apply_underwater(rgb, depth_m, cam.K, self.optics, water_rng, pts, rm.WATER_Z)
        depth_raw = labelling.depth_to_raw(depth_m, self.cfg.depth_scale)
        labelling.fill_gt_info(labels, masks, visibs, [t.px_all for t in targets], depth_raw)
        return np.ascontiguousarray(rgb), depth_raw, labels, masks, visibs


def world_points(K: np.ndarray, depth_m: np.ndarray, view: View) -> np.ndarray:
    """World coordinates (H, W, 3) float32 of the points seen at every pixel, from the z-depth (H, W) metres."""
    H, W = depth_m.shape
    u = ((np.arange(W) - K[0, 2]) / K[0, 0]).astype(np.float32)
    v = ((np.arange(H) - K[1, 2]) / K[1, 1]).astype(np.float32)
    z = depth_m.astype(np.float32)
    R = view.R.astype(np.float32)
    c = view.c.astype(np.float32)
    out = np.empty((H, W, 3), np.float32)
    for i in range(3):
        out[..., i] = (R[i, 0] * u[None, :] + R[i, 1] * v[:, None] + R[i, 2]) * z + c[i]
    return out


def soften_edges(rgb: np.ndarray, owner: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Antialias outlines cheaply: where the owner changes or the depth jumps by over 3 %, blend in a 3x3 mean.

    ``rgb`` (H, W, 3) uint8, ``owner`` (H, W) int, ``depth`` (H, W) float32 metres. MuJoCo's
    multisampling would do better but costs 2.5 times the colour pass on llvmpipe.
    """
    import cv2

    z = np.where(depth > 0, depth, np.float32(1e3))
    step_x = (owner[:, 1:] != owner[:, :-1]) | (np.abs(z[:, 1:] - z[:, :-1]) > np.float32(0.03) * np.minimum(z[:, 1:], z[:, :-1]))
    step_y = (owner[1:] != owner[:-1]) | (np.abs(z[1:] - z[:-1]) > np.float32(0.03) * np.minimum(z[1:], z[:-1]))
    edge = np.zeros(owner.shape, bool)
    edge[:, 1:] |= step_x
    edge[:, :-1] |= step_x
    edge[1:] |= step_y
    edge[:-1] |= step_y
    blurred = cv2.blur(rgb, (3, 3))
    out = rgb.copy()
    out[edge] = ((rgb[edge].astype(np.uint16) + blurred[edge]) // 2).astype(np.uint8)
    return out
