"""The robot scene: what the spherical amphibious robot's camera sees, with exact labels.

The MuJoCo world (:mod:`pvbench.render.robot_model`) holds the robot, one of
three environments and every object model as a posable prop. Per image (all
draws from the image's own generator, seeded by
:func:`~pvbench.render.object_scene.image_seed`):

1. **Physics** (:mod:`pvbench.render.robot_physics`): the robot starts from a
   seeded state and acts for a seeded 0.4 to 1.0 s: on ``land`` it walks (a
   trot of its eight servos, at a drawn frequency and stride), on the
   ``surface`` it floats and cruises with its jets (buoyancy of the submerged
   hull, drag, waves), ``underwater`` it swims forwards and dives with its jets.
   Its camera's pose is read from the simulation state.
2. **Targets** are put where the robot looks, at a camera depth ``t_z`` in
   ``RenderConfig.distance``: standing upright with a random heading on the
   ground (land) or the seabed, floating partly submerged on the waves
   (surface: how deep is drawn so that the water hides part of the requested
   occlusion), or hovering at any orientation under water (half of the
   targets). Their projected 3D boxes lie inside the image and apart, as in
   the object scene.
3. **Natural scatter** (rocks, plants, logs, reeds, weeds) is strewn over the
   view; what it hides of a target counts towards that target's occlusion (a
   piece that hides more than the request is removed).
4. **Occluders** top each target up to its requested occlusion exactly as
   ``pvbench render`` does (:func:`~pvbench.occluders.placement.choose_shift`
   on silhouettes from segmentation passes, moved, re-measured): ``objects``
   are the other models, ``primitives`` are the environment's natural shapes
   (rocks, plants, logs, reeds, weeds, rescaled per use) and ``patches`` are 2D
   cut-outs pasted on the image; of the kinds allowed, natural shapes are
   drawn three times as often as each other kind (:data:`KIND_WEIGHT`). A 3D
   occluder stays physical: it stands on the ground or the seabed, or floats,
   across the line of sight to the target; an image shift moves it sideways
   along its support (turned with the bearing, so the camera sees the same
   side) and up or down only as far as it can sink or rise
   (:func:`choose_shift_band`); hovering under water, it moves parallel to
   the image plane at its depth. Its silhouette comes from a pass of it alone,
   in the image window its bounding sphere covers.
5. **Images and labels**: one segmentation + depth pass of the whole scene
   (visible masks, depth), one of the targets alone (full masks; targets never
   overlap each other), then one colour pass, whose outlines are softened
   (:func:`_soften_edges`); under water the image model of
   :mod:`pvbench.render.underwater` is applied to the colour with the rendered
   depth. ``T_m2c`` comes from MuJoCo's camera and body poses,
   ``opengl_to_opencv_pose(inv(T_cam_world_gl) @ T_obj_world)``; K is
   ``RenderConfig.camera`` (LINEMOD's by default), imposed on MuJoCo's
   frustum (:mod:`pvbench.render.mujoco_engine`), so ``camera.json``, every
   ``cam_K`` and the object scene's datasets agree.

An image whose targets do not all land within ``tolerance`` of their request
is drawn again (the physics is kept), up to
:data:`~pvbench.render.occlusion_control.MAX_ATTEMPTS` times, then an error,
as in the object scene (occlusion control and labelling are shared:
:mod:`pvbench.render.occlusion_control`, :mod:`pvbench.render.labelling`).

Options in ``RenderConfig.extra`` (part of the dataset's identity):
``turbidity`` (1.0), ``caustics`` (0.3), ``particles`` (60) for the
underwater image model, ``waves`` (total amplitude of the surface's waves,
0.012 m, at most 0.038; 0 for a flat sea). ``views``, ``max_inplane_deg``,
``lights`` and ``backgrounds`` belong to the object scene and are ignored
here: the environment sets orientations, light and background. Each label's
``extra["robot"]`` records the behaviour, the simulated time and the hull's
world pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pvbench.dataset.labels import Sample
from pvbench.dataset.models import ModelSet
from pvbench.errors import PvbenchError
from pvbench.geometry.bbox import bbox_corners
from pvbench.geometry.camera import CV_TO_GL, project_points
from pvbench.geometry.rotations import axis_angle_to_matrix, matrix_to_quaternion, random_rotation
from pvbench.geometry.transforms import invert_transform, make_transform
from pvbench.occluders.kinds import OCCLUDER_KINDS, OccluderContext, Patch
from pvbench.occluders.placement import Placement, choose_shift
from pvbench.render import labelling
from pvbench.render import occlusion_control as oc
from pvbench.render import robot_model as rm
from pvbench.render import robot_physics as rp
from pvbench.render.backgrounds import texture
from pvbench.render.config import RenderConfig, image_seed
from pvbench.render.occlusion_control import AIM
from pvbench.render.underwater import WaterOptics, apply_underwater

#: The largest model the robot's world takes (m): twice the robot's diameter.
MAX_TARGET_DIAMETER = 0.6
MIN_PIXELS = 30
ALL_GROUPS = {rm.GROUP_WORLD, rm.GROUP_SCATTER, rm.GROUP_TARGET, rm.GROUP_OCCLUDER}
MIN_CLEARANCE = 0.12  # m: nothing placed nearer to the camera than this (it sits in a hull of radius 0.15)
#: Natural props (unit height at scale 1): top of the shape / its height, horizontal reach / height,
#: and the range of the origin's height above the support / height (buried, sunk or afloat).
NATURAL_TOP = {"rock": 1.0, "plant": 0.75, "log": 1.0, "reed": 0.95, "weed": 0.9}
NATURAL_RADIUS = {"rock": 0.6, "plant": 0.45, "log": 1.1, "reed": 0.3, "weed": 0.4}
NATURAL_SPHERE = {"rock": 0.62, "plant": 1.05, "log": 1.75, "reed": 0.6, "weed": 0.75}  # about (0, 0, 0.5)
NATURAL_LIFT = {"rock": (-0.6, -0.05), "plant": (-0.5, 0.0), "log": (-0.45, -0.15), "reed": (-0.5, 0.0),
                "weed": (-0.5, 0.0)}
WATER_STREAM = 0x57A7E4  # the underwater model's own random stream (seeded from the image seed)
FIT_ROUNDS = 4  # silhouettes per 3D occluder: place, then up to 3 corrections
#: How often each occluder kind is drawn, relative to the others.
KIND_WEIGHT = {"primitives": 3.0, "objects": 1.0, "patches": 1.0}


@dataclass
class _View:
    """The camera's pose in the world for one frame (OpenCV axes)."""

    R: np.ndarray  # (3, 3) camera-to-world rotation
    c: np.ndarray  # (3,) camera centre

    @property
    def T_w2c(self) -> np.ndarray:
        return invert_transform(make_transform(self.R, self.c))

    def to_world(self, X_c: np.ndarray) -> np.ndarray:
        return np.asarray(X_c) @ self.R.T + self.c

    def to_cam(self, X_w: np.ndarray) -> np.ndarray:
        return (np.asarray(X_w) - self.c) @ self.R

    def ray(self, K: np.ndarray, u: float, v: float) -> np.ndarray:
        """World direction (3,) of the ray through pixel (u, v), with unit camera-z component."""
        return self.R @ np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])


@dataclass
class _Target:
    obj_id: int
    prop: rm.Prop
    R: np.ndarray  # world rotation
    pos: np.ndarray  # world position
    support: str  # "ground", "float", "free"
    occ: float
    T: np.ndarray | None = None  # T_m2c
    full: np.ndarray | None = None
    px_all: int = 0
    visible: np.ndarray | None = None
    box: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # projected 3D box (x0, y0, x1, y1)


@dataclass
class _Placed:
    """A 3D occluder being placed.

    ``support``: ``"ground"`` (standing on the plane ``z = plane``), ``"float"``
    (on the waves) or ``"free"`` (hovering). ``anchor``: the world point under
    the prop's origin on its support (or the origin itself when free);
    ``lift``: the origin's height above the anchor, within ``lift_range``
    (how deep a rock may be buried, a log or an object may float).
    """

    prop: rm.Prop
    R: np.ndarray
    support: str
    anchor: np.ndarray
    lift: float = 0.0
    lift_range: tuple[float, float] = (0.0, 0.0)
    centre_up: float = 0.0  # height of the prop's middle above its origin (for the depth of a shift)


def check_config(config: RenderConfig, models: ModelSet) -> None:
    """Raise :class:`PvbenchError` when the robot scene cannot render ``config`` (no GL needed)."""
    if config.env not in rm.ENVIRONMENTS:
        raise PvbenchError(f"unknown environment '{config.env}'; expected one of {', '.join(rm.ENVIRONMENTS)}")
    ids = [models.id_of(n) for n in config.objects]
    cam = config.camera
    lo, hi = config.distance
    if lo < 0.25:
        raise PvbenchError(
            f"--distance {lo}:{hi}: the robot scene needs targets at least 0.25 m away "
            "(the camera sits in a hull of radius 0.15 m)"
        )
    for obj_id in ids:
        info = models.info(obj_id)
        d = models.mesh(obj_id).diameter
        if d > MAX_TARGET_DIAMETER:
            raise PvbenchError(
                f"object '{info.name}' ({d:.2f} m across) does not fit the robot scene: targets may be at most "
                f"{MAX_TARGET_DIAMETER} m across (the robot is 0.30 m); scale the model or use the object scene"
            )
        if d * min(cam.fx, cam.fy) / hi > 0.9 * min(cam.width, cam.height):
            raise PvbenchError(
                f"object '{info.name}' ({d:.2f} m across) does not fit in the robot's {cam.width}x{cam.height} view "
                f"even at the far end of --distance ({hi} m); use a larger --distance"
            )
    problems = WaterOptics.from_extra(config.extra).problems() if config.env == "underwater" else []
    if problems:
        raise PvbenchError("underwater options: " + "; ".join(problems))


class RobotScene:
    """Renders images of a :class:`RenderConfig` with ``scene="robot"`` (one instance per process)."""

    def __init__(self, config: RenderConfig, models: ModelSet):
        check_config(config, models)
        self.cfg = config
        self.models = models
        self.cam = config.camera
        self.env = config.env
        self.target_ids = [models.id_of(n) for n in config.objects]
        self.wave_amplitude = float(config.extra.get("waves", 0.012))
        self.world = rm.build_world(config.env, models, self.target_ids, self.cam.width, self.cam.height,
                                    self.wave_amplitude, fy=self.cam.fy)
        self.model, self.data = self.world.model, self.world.data
        self.robot = rp.RobotHandles(self.model)
        from pvbench.render.mujoco_engine import MjEngine

        self.engine = MjEngine(self.model, self.cam, self.robot.camera)
        self.optics = WaterOptics.from_extra(config.extra)
        self.hydro = rp.Hydro(water_level=rm.WATER_Z)
        self.waves = rp.Waves()
        self.sim_time = 0.0
        self._calibrate()

    # --- set-up ------------------------------------------------------------------------------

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

    # --- one image -----------------------------------------------------------------------------

    def render(self, split: str, index: int) -> Sample:
        """Render image ``index`` of ``split`` (deterministic for the config and backend)."""
        seed = image_seed(self.cfg.seed, split, index)
        rng = np.random.default_rng(seed)
        ids = labelling.image_targets(self.target_ids, index, self.cfg.one_per_image)
        robot_state = self._simulate(rng)
        water_rng = np.random.default_rng(np.random.SeedSequence([seed, WATER_STREAM]))
        frame = oc.first_success(lambda: self._attempt(rng, ids, water_rng))
        if isinstance(frame, str):
            raise oc.unreachable(f"image {index} of {split} ({self.env})", self.cfg.tolerance, frame)
        return labelling.make_sample(split, index, seed, self.cam, self.cfg.depth_scale, self.env, frame,
                                     extra={"robot": robot_state})

    # --- physics -------------------------------------------------------------------------------

    def _simulate(self, rng: np.random.Generator) -> dict:
        """Run the robot for a seeded while; returns what the label records about it."""
        import mujoco

        m, d, h = self.model, self.data, self.robot
        mujoco.mj_resetData(m, d)
        self.world.park_all()
        yaw = rng.uniform(-np.pi, np.pi)
        x0, y0 = rng.uniform(-2.0, 2.0, 2)
        duration = float(rng.uniform(0.4, 1.0))
        quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        hydro = None
        if self.env == "land":
            gait = rp.Gait(rng.uniform(0.8, 1.2), np.radians(rng.uniform(18, 28)), np.radians(rng.uniform(28, 40)))
            t0 = float(rng.uniform(0, 1.0 / gait.frequency))
            d.qpos[h.servo_qpos] = rp.gait_targets(t0, gait)
            d.qpos[h.qpos : h.qpos + 7] = [x0, y0, 0.206, *quat]
            command = rp.Command("walk", gait=gait)
        elif self.env == "surface":
            drift_dir = rng.uniform(-np.pi, np.pi)
            self.waves = self.world.waves.placed((x0 + rng.uniform(-1, 1), y0 + rng.uniform(-1, 1)),
                                                 rng.uniform(-np.pi, np.pi),
                                                 rng.uniform(0.2, 0.6) * np.array([np.cos(drift_dir), np.sin(drift_dir)]))
            hydro = rp.Hydro(water_level=rm.WATER_Z, waves=self.waves)
            z0 = rm.WATER_Z + rp.HULL_RADIUS - rp.floating_depth(h.mass) + rng.uniform(-0.01, 0.01)
            tilt = axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0, np.radians(4)))
            q = matrix_to_quaternion(tilt @ _yaw(yaw))
            d.qpos[h.qpos : h.qpos + 7] = [x0, y0, z0, *q]
            d.qpos[h.servo_qpos] = rp.posture(rp.KNEE_CRUISE)
            heading = yaw + rng.uniform(-0.4, 0.4)
            command = rp.Command("float", direction=np.array([np.cos(heading), np.sin(heading), 0.0]),
                                 effort=float(rng.uniform(0.2, 0.9)))
            t0 = 0.0
        else:
            hydro = rp.Hydro(water_level=rm.WATER_Z)
            z0 = rm.SEABED_Z + rng.uniform(0.45, 0.8)
            d.qpos[h.qpos : h.qpos + 7] = [x0, y0, z0, *quat]
            direction = fwd + np.array([0.0, 0.0, rng.uniform(-0.6, 0.1)])
            d.qpos[h.servo_qpos] = rp.posture(rp.swim_knee(direction))
            command = rp.Command("dive", direction=direction, effort=float(rng.uniform(0.3, 1.0)))
            t0 = 0.0
        mujoco.mj_forward(m, d)
        rp.simulate(m, d, h, command, duration, hydro, t0=t0)
        mujoco.mj_forward(m, d)
        self.sim_time = float(d.time)
        pos = d.xpos[h.hull].copy()
        frac = 0.0
        if hydro is not None:
            frac = rp.cap_volume(float(hydro.water_height(pos[0], pos[1], self.sim_time)) - (pos[2] - rp.HULL_RADIUS))
            frac = float(frac / rp.HULL_VOLUME)
        return {
            "behaviour": command.behaviour,
            "sim_seconds": round(duration, 4),
            "hull_position_m": [float(v) for v in pos],
            "hull_quat_wxyz": [float(v) for v in d.xquat[h.hull]],
            "submerged_fraction": frac,
        }

    def _view(self) -> _View:
        d, c = self.data, self.robot.camera
        R_gl = d.cam_xmat[c].reshape(3, 3)
        return _View(R_gl @ CV_TO_GL[:3, :3], d.cam_xpos[c].copy())

    def _kinematics(self) -> None:
        import mujoco

        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    # --- an attempt ----------------------------------------------------------------------------

    def _attempt(self, rng: np.random.Generator, ids: list[int], water_rng: np.random.Generator):
        w, eng, cam = self.world, self.engine, self.cam
        W, H = cam.width, cam.height
        for p in w.props:
            w.park(p)
        self._kinematics()
        view = self._view()
        self._set_light(rng)
        if self.env == "surface":
            self._shape_waves(view)
        targets = self._place_targets(rng, ids, view)
        if targets is None:
            return "targets do not fit in the robot's view without overlapping"
        self._kinematics()
        floating = self.env == "surface"
        owner, depth_t = eng.segment(self.data, {rm.GROUP_TARGET}, w.geom_owner, floating, _roi(targets, W, H))
        if floating:
            if not self._float_targets(rng, targets, owner, depth_t, view):
                return "floating targets overlap in the image"
            self._kinematics()
            owner, _ = eng.segment(self.data, {rm.GROUP_TARGET}, w.geom_owner, False, _roi(targets, W, H))
        roi = _roi(targets, W, H)  # every target lies in it: the passes that only measure targets render it alone
        for t in targets:
            t.T = self._pose_label(t.prop)
            t.full = owner == w.props.index(t.prop)
            n_in = int(t.full.sum())
            if n_in < MIN_PIXELS:
                return "a target is too small in the image"
            t.px_all = n_in + labelling.pixels_beyond_border(cam, self.models, t.obj_id, t.T, t.full)
        # natural scatter, counted as occlusion
        self._scatter(rng, targets, view)
        self._kinematics()
        seen = {rm.GROUP_WORLD, rm.GROUP_SCATTER, rm.GROUP_TARGET}
        vis_owner, _ = eng.segment(self.data, seen, w.geom_owner, False, roi)
        removed = False
        for t in targets:
            t.visible = t.full & (vis_owner == w.props.index(t.prop))
            hidden = 1.0 - t.visible.sum() / t.px_all
            if hidden > t.occ + AIM:
                for k in np.unique(vis_owner[t.full & ~t.visible]):
                    if k >= 0 and w.props[k].group == rm.GROUP_SCATTER:
                        w.park(w.props[k])
                        removed = True
        if removed:
            self._kinematics()
            vis_owner, _ = eng.segment(self.data, seen, w.geom_owner, False, roi)
            for t in targets:
                t.visible = t.full & (vis_owner == w.props.index(t.prop))
        used: set[str] = set()
        patches: list[tuple[Patch, int, int]] = []

        def place(t: _Target, need: int, others: np.ndarray) -> bool:
            return self._place_occluder(rng, t, need, others, used, patches, view)

        failed = oc.hide_targets(rng, targets, self.cfg.occluders_per_target, place,
                                 "the environment hides a target beyond its occlusion")
        if failed:
            return failed
        # the final passes: masks and depth first (an attempt that misses its occlusion stops here), then colour
        self._kinematics()
        owner, depth = eng.segment(self.data, ALL_GROUPS, w.geom_owner)
        patch_mask = labelling.patch_mask(patches, (H, W))
        visible = [t.full & (owner == w.props.index(t.prop)) & ~patch_mask for t in targets]
        measured = labelling.measure_targets(targets, visible, self.cfg.tolerance, cam, self.models)
        if isinstance(measured, str):
            return measured
        out_targets, masks, visibs = measured
        depth_m = depth.astype(np.float64)
        if patches:  # cut-outs just in front of the nearest target behind them
            near = []
            for t in targets:
                own = t.full & (owner == w.props.index(t.prop))
                near.append(float(depth[own].min()) if own.any()
                            else float(t.T[2, 3]) - 0.5 * self.models.mesh(t.obj_id).diameter)
            depth_m[patch_mask] = 0.9 * min(near)
        rgb = _soften_edges(eng.color(self.data, ALL_GROUPS), owner, depth)
        labelling.paste_patches(rgb, patches)
        if self.env == "underwater" and self.optics.turbidity > 0:
            # its own generator: the water's look never changes the scene's draws
            pts = self._world_points(depth_m, view) if self.optics.caustics > 0 else None
            rgb = apply_underwater(rgb, depth_m, cam.K, self.optics, water_rng, pts, rm.WATER_Z)
        depth_raw = labelling.depth_to_raw(depth_m, self.cfg.depth_scale)
        labelling.fill_gt_info(out_targets, masks, visibs, [t.px_all for t in targets], depth_raw)
        return np.ascontiguousarray(rgb), depth_raw, out_targets, masks, visibs

    # --- targets -------------------------------------------------------------------------------

    def _pose_label(self, prop: rm.Prop) -> np.ndarray:
        """``T_m2c`` of a prop from the simulation state (body and camera poses)."""
        d, c = self.data, self.robot.camera
        T_obj_world = make_transform(d.xmat[prop.body].reshape(3, 3), d.xpos[prop.body])
        T_cam_world_gl = make_transform(d.cam_xmat[c].reshape(3, 3), d.cam_xpos[c])
        return CV_TO_GL @ invert_transform(T_cam_world_gl) @ T_obj_world

    def _support_of_target(self, rng: np.random.Generator) -> tuple[str, float]:
        if self.env == "land":
            return "ground", 0.0
        if self.env == "surface":
            return "float", rm.WATER_Z
        return ("ground", rm.SEABED_Z) if rng.random() < 0.5 else ("free", 0.0)

    def _place_targets(self, rng, ids: list[int], view: _View) -> list[_Target] | None:
        cam, K = self.cam, self.cam.K
        boxes, out = [], []
        for obj_id in ids:
            mesh = self.models.mesh(obj_id)
            corners = bbox_corners(mesh.vertices)
            support, z_plane = self._support_of_target(rng)
            occ = self.cfg.occlusion.draw(rng)
            placed = False
            for k in range(100):
                if k == 50 and self.env == "underwater" and support == "ground":
                    support = "free"  # the seabed is out of view here: this one hovers
                elif k == 50:
                    break
                tz = rng.uniform(*self.cfg.distance)
                u = rng.uniform(0, cam.width)
                x_c = (u - K[0, 2]) * tz / K[0, 0]
                if support == "free":
                    R = random_rotation(rng)
                    v = rng.uniform(0, cam.height)
                    P = view.to_world(np.array([x_c, (v - K[1, 2]) * tz / K[1, 1], tz]))
                    Vw = mesh.vertices @ R.T + P
                    if Vw[:, 2].min() < rm.SEABED_Z + 0.02 or Vw[:, 2].max() > rm.WATER_Z - 0.05:
                        continue
                else:
                    R = _yaw(rng.uniform(-np.pi, np.pi))
                    if support == "float":
                        R = axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0, np.radians(10))) @ R
                    zs = (mesh.vertices @ R.T)[:, 2]
                    lift = -zs.min()
                    if support == "float":
                        lift -= 0.3 * (zs.max() - zs.min())  # provisional; adjusted by _float_targets
                    z_origin = z_plane + lift
                    a = view.R[2]  # world z of camera-frame axes
                    if abs(a[1]) < 1e-3:
                        return None
                    y_c = (z_origin - view.c[2] - a[0] * x_c - a[2] * tz) / a[1]
                    P = view.to_world(np.array([x_c, y_c, tz]))
                T_c = view.T_w2c @ make_transform(R, P)
                if not self._box_ok(T_c, corners, boxes):
                    continue
                uv = project_points(K, T_c, corners)
                boxes.append((*uv.min(axis=0), *uv.max(axis=0)))
                prop = self.world.objects[obj_id]
                self.world.place(prop, P, R)
                out.append(_Target(obj_id, prop, R, P, support, occ, box=boxes[-1]))
                placed = True
                break
            if not placed:
                return None
        return out

    def _box_ok(self, T_c: np.ndarray, corners: np.ndarray, boxes: list) -> bool:
        cam = self.cam
        Xc = corners @ T_c[:3, :3].T + T_c[:3, 3]
        if Xc[:, 2].min() < MIN_CLEARANCE + 0.1:
            return False
        uv = project_points(cam.K, T_c, corners)
        x0, y0 = uv.min(axis=0)
        x1, y1 = uv.max(axis=0)
        if x0 < 1 or y0 < 1 or x1 > cam.width - 2 or y1 > cam.height - 2:
            return False
        return not any(x0 < b[2] and b[0] < x1 and y0 < b[3] and b[1] < y1 for b in boxes)

    def _float_targets(self, rng, targets: list[_Target], owner, depth, view: _View) -> bool:
        """Set each floating target's draught so that the water hides a drawn part of its request."""
        w, K = self.world, self.cam.K
        for t in targets:
            m = owner == w.props.index(t.prop)
            if m.sum() < MIN_PIXELS:
                continue
            vs, us = np.nonzero(m)
            z = depth[vs, us].astype(np.float64)
            X_c = np.stack([(us - K[0, 2]) / K[0, 0] * z, (vs - K[1, 2]) / K[1, 1] * z, z], axis=1)
            X_w = view.to_world(X_c)
            h = X_w[:, 2] - self.hydro.water_level - self.waves.height(X_w[:, 0], X_w[:, 1], self.sim_time)
            want = float(rng.uniform(0.1, 0.7)) * t.occ
            shift = -float(np.quantile(h, want))
            # keep it afloat: at least a fifth of its height above the mean surface
            zs = (self.models.mesh(t.obj_id).vertices @ t.R.T)[:, 2] + t.pos[2]
            top_room = zs.max() - 0.2 * (zs.max() - zs.min()) - self.hydro.water_level
            shift = max(shift, -top_room)
            t.pos = t.pos + np.array([0.0, 0.0, shift])
            w.place(t.prop, t.pos, t.R)
        boxes = []
        for t in targets:
            T_c = view.T_w2c @ make_transform(t.R, t.pos)
            corners = bbox_corners(self.models.mesh(t.obj_id).vertices)
            if not self._box_ok(T_c, corners, boxes):
                return False
            uv = project_points(K, T_c, corners)
            boxes.append((*uv.min(axis=0), *uv.max(axis=0)))
            t.box = boxes[-1]
        return True

    # --- environment ------------------------------------------------------------------------------

    def _set_light(self, rng: np.random.Generator) -> None:
        m = self.model
        el = rng.uniform(np.radians(35), np.radians(80))
        az = rng.uniform(-np.pi, np.pi)
        m.light_dir[self.world.sun_light] = [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)]
        k = rng.uniform(0.5, 0.9) if self.env != "underwater" else rng.uniform(0.35, 0.6)
        m.light_diffuse[self.world.sun_light] = np.clip(k * (1.0 - rng.uniform(0, 0.15, 3)), 0, 1)
        m.vis.headlight.ambient[:] = rng.uniform(0.15, 0.35)
        m.vis.headlight.diffuse[:] = rng.uniform(0.2, 0.45)

    def _shape_waves(self, view: _View) -> None:
        """Put the wave height field where this frame's pattern is (its frame's origin and yaw at ``sim_time``)."""
        w, m = self.world, self.model
        o = self.waves.frame_origin(self.sim_time)
        yaw = self.waves.yaw
        m.geom_pos[w.wave_geom, :2] = o
        m.geom_quat[w.wave_geom] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]

    def _surface_z(self, x: float, y: float) -> float:
        return float(self.hydro.water_level + self.waves.height(x, y, self.sim_time))

    def _scatter(self, rng: np.random.Generator, targets: list[_Target], view: _View) -> None:
        """Strew the environment's natural props over the view (some may hide targets)."""
        w = self.world
        fwd = view.R[:, 2].copy()
        fwd[2] = 0.0
        fwd /= max(np.linalg.norm(fwd), 1e-9)
        heading = np.arctan2(fwd[1], fwd[0])
        robot_xy = self.data.xpos[self.robot.hull][:2]
        for p in w.scatter:
            if rng.random() < 0.35:
                continue  # not every piece in every frame
            for _ in range(6):
                dist = 0.35 * (8.0 / 0.35) ** rng.random()
                bearing = heading + rng.uniform(-0.7, 0.7)
                xy = robot_xy + dist * np.array([np.cos(bearing), np.sin(bearing)])
                size = self._natural_size(rng, p.kind) * (0.6 + 0.3 * dist)
                if any(np.hypot(*(xy - t.pos[:2])) < 0.6 * size + 0.5 * self.models.mesh(t.obj_id).diameter
                       for t in targets):
                    continue
                self._pose_natural(rng, p, xy, size)
                break

    def _natural_size(self, rng, kind: str) -> float:
        lo, hi = {"rock": (0.05, 0.2), "plant": (0.1, 0.3), "log": (0.04, 0.1), "reed": (0.25, 0.7),
                  "weed": (0.3, 0.9)}[kind]
        return float(rng.uniform(lo, hi))

    def _pose_natural(self, rng, p: rm.Prop, xy: np.ndarray, size: float) -> None:
        """Scale, tint and rest natural prop ``p`` on its support at ``xy`` (its height ``size``)."""
        w = self.world
        w.set_scale(p, size)
        w.set_rgba(p, np.clip(p.base_rgba * np.append(rng.uniform(0.75, 1.2, 3), 1.0), 0, 1))
        R, lift = self._natural_rest(rng, p.kind, size)
        z = self._plane_z(p.kind)
        if p.kind == "log":
            z = self._surface_z(*xy)
        w.place(p, np.array([xy[0], xy[1], z + lift]), R)

    def _natural_rest(self, rng, kind: str, size: float) -> tuple[np.ndarray, float]:
        """Rotation and origin height above the support of a natural prop of height ``size``."""
        R = _yaw(rng.uniform(-np.pi, np.pi))
        if kind == "rock":
            R = axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0, np.radians(20))) @ R
            return R, -size * rng.uniform(0.1, 0.35)  # partly buried
        if kind == "log":
            return R, -0.5 * size * rng.uniform(0.3, 0.7)  # floating, about half under
        if kind == "weed":
            R = axis_angle_to_matrix(rng.normal(size=3) * [1, 1, 0], rng.uniform(0, np.radians(12))) @ R
        return R, -0.02 * size

    def _plane_z(self, kind: str) -> float:
        """The plane a natural prop of ``kind`` stands on in this environment."""
        if self.env == "underwater":
            return rm.SEABED_Z
        return 0.0

    # --- occluders -------------------------------------------------------------------------------

    def _context(self, used: set[str]) -> OccluderContext:
        objs = {p.name: self.models.mesh(i).diameter for i, p in self.world.objects.items()
                if i not in self.target_ids and p.name not in used}
        prims = {p.name: 1.0 for ps in self.world.occluders.values() for p in ps if p.name not in used}
        return OccluderContext(objs, prims, texture)

    def _draw_kind(self, rng) -> str:
        """An occluder kind of the config; the environment's natural shapes weigh 3 to 1."""
        kinds = list(self.cfg.occluder_kinds)
        weights = np.array([KIND_WEIGHT.get(k, 1.0) for k in kinds])
        return kinds[int(rng.choice(len(kinds), p=weights / weights.sum()))]

    def _place_occluder(self, rng, t: _Target, need: int, others, used: set[str], patches: list, view) -> bool:
        """Hide ``need`` more pixels of target ``t``; True when an occluder was placed."""
        aim = oc.aim_at(t)
        if aim is None:
            return False
        (cu, cv), tol = aim.centre, aim.tol
        for attempt in range(6):
            kind = self._draw_kind(rng)
            grow = oc.grow_factor(1.3, attempt, need, t.visible)
            ctx = self._context(used)
            if kind == "patches":
                patch = OCCLUDER_KINDS.get("patches").make(rng, ctx, *oc.patch_size(rng, aim.extent, grow))
                if oc.place_patch(rng, t, patch, need, aim, others, patches):
                    return True
                continue
            pool = ctx.object_keys if kind == "objects" else ctx.primitive_keys
            if not pool:
                continue
            names = sorted(pool)
            name = names[int(rng.integers(len(names)))]
            prop = next(p for p in self.world.props if p.name == name)
            placed = self._start_3d(rng, t, prop, cu, cv, grow, view)
            if placed is not None and self._fit_3d(rng, t, placed, need, tol, others, view):
                used.add(prop.name)
                return True
            self.world.park(prop)
        return False

    def _target_height(self, t: _Target) -> float:
        zs = (self.models.mesh(t.obj_id).vertices @ t.R.T)[:, 2]
        return float(zs.max() - zs.min())

    def _start_3d(self, rng, t: _Target, prop: rm.Prop, cu: float, cv: float, grow: float,
                  view: _View) -> _Placed | None:
        """A provisional pose for ``prop`` across the line of sight to target ``t``'s visible centroid (cu, cv).

        A resting prop stands on its support under a point Q of the sight line,
        tall enough to cut it; a hovering one (objects under water) sits on it.
        """
        K = self.cam.K
        w = self.world
        d_t = self.models.mesh(t.obj_id).diameter
        P = view.c + view.ray(K, cu, cv) * float(t.T[2, 3])  # the target's visible centroid, about
        if prop.kind == "object" and self.env == "underwater":  # hovering debris, moved parallel to the image plane
            d_o = self.models.mesh(prop.obj_id).diameter
            z_near = float(t.T[2, 3]) - 0.5 * d_t
            z_o = d_o * t.T[2, 3] / (rng.uniform(0.6, 1.1) * grow * d_t)
            z_o = float(np.clip(z_o, MIN_CLEARANCE + 0.5 * d_o, z_near - 0.5 * d_o - 0.01))
            if z_o - 0.5 * d_o < MIN_CLEARANCE:
                return None
            Q = view.c + view.ray(K, cu, cv) * z_o
            return self._set_placed(_Placed(prop, random_rotation(rng), "free", Q))
        if prop.kind == "object":
            R = _yaw(rng.uniform(-np.pi, np.pi))
            zs = (self.models.mesh(prop.obj_id).vertices @ R.T)[:, 2]
            zmin, zmax = float(zs.min()), float(zs.max())
            height = zmax - zmin
            if self.env == "surface":
                support, lift_range = "float", (-zmin - 0.6 * height, -zmin - 0.1 * height)
            else:
                support, lift_range = "ground", (-zmin - 0.3 * height, -zmin)
            radius, top, size = 0.5 * self.models.mesh(prop.obj_id).diameter, zmax, None
        else:
            h_t = self._target_height(t)
            support = "float" if prop.kind == "log" else "ground"
            R = None
            radius = top = 0.0
            height = zmin = None
        z_plane = self._plane_z(prop.kind)
        for _ in range(8):
            f = float(rng.uniform(0.7, 0.95))
            Q = view.c + f * (P - view.c)
            base = self._surface_z(Q[0], Q[1]) if support == "float" else z_plane
            h_q = max(float(Q[2] - base), 0.005)  # how tall the prop must stand to cut the sight line
            if prop.kind != "object":
                frac = NATURAL_TOP[prop.kind]
                size = max(h_t * rng.uniform(0.8, 1.3) * grow, h_q / frac * rng.uniform(1.15, 1.5))
                if prop.kind in ("reed", "weed"):
                    size *= rng.uniform(1.2, 2.0)
                if size > max(4.0 * h_t, 2.0 * h_q / frac):
                    continue
                radius = NATURAL_RADIUS[prop.kind] * size
                lo, hi = NATURAL_LIFT[prop.kind]
                lift_range = (lo * size, hi * size)
                top = frac * size
            need_lift = 1.05 * h_q - top  # the lowest lift at which the prop still cuts the sight line
            if need_lift > lift_range[1]:
                continue
            gap = float(np.hypot(*(P[:2] - Q[:2])))
            if gap < radius + 0.5 * d_t + 0.01 or float(view.to_cam(Q)[2]) - radius < MIN_CLEARANCE:
                continue
            break
        else:
            return None
        if prop.kind != "object":
            w.set_scale(prop, size)
            w.set_rgba(prop, np.clip(prop.base_rgba * np.append(rng.uniform(0.75, 1.2, 3), 1.0), 0, 1))
            R, _ = self._natural_rest(rng, prop.kind, size)
            if prop.kind == "log":  # lying across the line of sight
                sight = np.arctan2(*(P[1::-1] - view.c[1::-1]))
                R = _yaw(sight + np.pi / 2 + rng.uniform(-0.5, 0.5))
        lift = float(rng.uniform(max(lift_range[0], need_lift), lift_range[1]))
        A = np.array([Q[0], Q[1], z_plane])
        return self._set_placed(_Placed(prop, R, support, A, lift, lift_range, 0.5 * top))

    def _set_placed(self, pl: _Placed) -> _Placed:
        pos = pl.anchor.copy()
        if pl.support == "float":
            pos[2] = self._surface_z(pos[0], pos[1])
        pos[2] += pl.lift
        self.world.place(pl.prop, pos, pl.R)
        self._kinematics()
        return pl

    def _shift_scale(self, pl: _Placed, view: _View) -> tuple[np.ndarray, float, float]:
        """For a resting prop: world motion per pixel of dx (3,), and lift per pixel of dy, at its depth."""
        K = self.cam.K
        mid = pl.anchor + np.array([0.0, 0.0, pl.lift + pl.centre_up])
        z = max(float(view.to_cam(mid)[2]), MIN_CLEARANCE)
        side = view.R[:, 0].copy()
        side[2] = 0.0  # along the support: the camera's x axis, made horizontal
        side /= max(np.linalg.norm(side), 1e-9)
        per_dx = side * (z / K[0, 0])
        r21 = float(view.R[2, 1])  # world z of the camera's y axis (about -cos(pitch))
        per_dy = z / (K[1, 1] * r21) if abs(r21) > 0.2 else 0.0
        return per_dx, per_dy, z

    def _dy_band(self, pl: _Placed, view: _View) -> tuple[float, float] | None:
        """The vertical shifts (px) a resting prop can make by changing its lift (None: any)."""
        if pl.support == "free":
            return None
        _, per_dy, _ = self._shift_scale(pl, view)
        if per_dy == 0.0:
            return (0.0, 0.0)
        a, b = (pl.lift_range[0] - pl.lift) / per_dy, (pl.lift_range[1] - pl.lift) / per_dy
        return (min(a, b), max(a, b))

    def _move(self, pl: _Placed, dx: int, dy: int, view: _View) -> bool:
        """Move a placed occluder so that its image moves by about (dx, dy) pixels; False when it cannot."""
        K = self.cam.K
        if pl.support == "free":
            Xc = view.to_cam(pl.anchor)
            new = view.to_world(Xc + np.array([dx * Xc[2] / K[0, 0], dy * Xc[2] / K[1, 1], 0.0]))
            pl.R = _rotation_between(pl.anchor - view.c, new - view.c) @ pl.R  # seen from the same side
            pl.anchor = new
        else:
            per_dx, per_dy, _ = self._shift_scale(pl, view)
            anchor = pl.anchor + dx * per_dx
            lift = float(np.clip(pl.lift + dy * per_dy, *pl.lift_range))
            if view.to_cam(anchor)[2] < MIN_CLEARANCE:
                return False
            turn = np.arctan2(*(anchor[1::-1] - view.c[1::-1])) - np.arctan2(*(pl.anchor[1::-1] - view.c[1::-1]))
            pl.R = _yaw(turn) @ pl.R  # turned with the bearing: seen from the same side, its outline keeps its shape
            pl.anchor, pl.lift = anchor, lift
        self._set_placed(pl)
        return True

    def _prop_roi(self, prop: rm.Prop) -> tuple[int, int, int, int] | None:
        """The image window (x, y, w, h) that holds all of ``prop``'s silhouette (its bounding sphere's), or None."""
        d, K, cam = self.data, self.cam.K, self.cam
        R = d.xmat[prop.body].reshape(3, 3)
        if prop.kind == "object":
            centre_b, rho = self._object_sphere(prop.obj_id)
        else:
            centre_b, rho = np.array([0.0, 0.0, 0.5 * prop.scale]), NATURAL_SPHERE[prop.kind] * prop.scale
        Xc = self._view().to_cam(d.xpos[prop.body] + R @ centre_b)
        if Xc[2] - rho < 0.02:
            return None
        u, v = K[0, 0] * Xc[0] / Xc[2] + K[0, 2], K[1, 1] * Xc[1] / Xc[2] + K[1, 2]
        r = max(K[0, 0], K[1, 1]) * rho / (Xc[2] - rho) + 2.0
        x0, y0 = max(0, int(np.floor(u - r))), max(0, int(np.floor(v - r)))
        x1, y1 = min(cam.width, int(np.ceil(u + r)) + 1), min(cam.height, int(np.ceil(v + r)) + 1)
        if x1 <= x0 or y1 <= y0:
            return (0, 0, 1, 1)
        return x0, y0, x1 - x0, y1 - y0

    def _object_sphere(self, obj_id: int) -> tuple[np.ndarray, float]:
        V = self.models.mesh(obj_id).vertices
        lo, hi = V.min(axis=0), V.max(axis=0)
        return 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo))

    def _silhouette(self, prop: rm.Prop, t: _Target) -> np.ndarray:
        """The prop's silhouette, alone, rendered in the window that holds it."""
        H, W = t.full.shape
        d, w = self.data, self.world
        roi = self._prop_roi(prop)
        # alone: the occluders placed before it are moved away for the pass
        others = [p.mocap for p in w.props if p.group == rm.GROUP_OCCLUDER and p is not prop
                  and d.mocap_pos[p.mocap, 2] > rm.PARK_Z + 1]
        saved = d.mocap_pos[others].copy()
        d.mocap_pos[others, 2] = rm.PARK_Z
        self._kinematics()
        try:
            owner, _ = self.engine.segment(d, {rm.GROUP_OCCLUDER}, w.geom_owner, depth=False, roi=roi)
            sil = owner == w.props.index(prop)
        finally:
            d.mocap_pos[others] = saved
            self._kinematics()
        return sil

    def _fit_3d(self, rng, t: _Target, pl: _Placed, need: int, tol: int, others, view: _View) -> bool:
        """Shift, re-measure, correct: True once the occluder hides ``need`` +- ``tol`` pixels (2 tol at the last)."""
        for it in range(FIT_ROUNDS):
            sil = self._silhouette(pl.prop, t)
            if not sil.any():
                return False
            covered = int((sil & t.visible).sum())
            last = it == FIT_ROUNDS - 1
            if abs(covered - need) <= (2 * tol if last else tol) and not (sil & others).any():
                t.visible &= ~sil
                return True
            if last:
                return False
            # the first move goes anywhere that works; corrections take the smallest such moves,
            # since a resting prop seen from a new angle changes its outline a little
            p = choose_shift_band(rng, t.visible, sil, need, tol, others, self._dy_band(pl, view), nearest=it > 0)
            if p is None or not self._move(pl, p.dx, p.dy, view):
                return False
        return False

    # --- outputs ---------------------------------------------------------------------------------

    def _world_points(self, depth_m: np.ndarray, view: _View, step: int = 1) -> np.ndarray:
        """World coordinates (H, W, 3) float32 of the points seen at every pixel (from the z-depth)."""
        K = self.cam.K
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


def _soften_edges(rgb: np.ndarray, owner: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Antialias outlines cheaply: where the owner changes or the depth jumps by over 3 %, blend in a 3x3 mean.

    MuJoCo's multisampling would do better but costs 2.5 times the colour pass on llvmpipe.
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


def _roi(targets: list[_Target], width: int, height: int, margin: int = 3) -> tuple[int, int, int, int]:
    """The window (x, y, w, h) holding every target's projected 3D box, plus ``margin`` pixels."""
    x0 = max(0, int(np.floor(min(t.box[0] for t in targets))) - margin)
    y0 = max(0, int(np.floor(min(t.box[1] for t in targets))) - margin)
    x1 = min(width, int(np.ceil(max(t.box[2] for t in targets))) + margin + 1)
    y1 = min(height, int(np.ceil(max(t.box[3] for t in targets))) + margin + 1)
    return x0, y0, x1 - x0, y1 - y0


def choose_shift_band(rng, visible, silhouette, goal: int, tolerance: int, forbidden, dy_band,
                      nearest: bool = False) -> Placement | None:
    """:func:`~pvbench.occluders.placement.choose_shift` with vertical shifts limited to ``dy_band``."""
    return choose_shift(rng, visible, silhouette, goal, tolerance, forbidden, max_shift=None,
                        dy_band=None if dy_band is None else tuple(dy_band), nearest=nearest)


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking direction ``a`` to direction ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.eye(3)
    return axis_angle_to_matrix(axis / s, float(np.arctan2(s, np.dot(a, b))))


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
