"""One docking episode: the world, the start, the loop of camera ticks, estimates, filter and control.

World (one per process and environment, :class:`DockWorld`): the robot scene's
MuJoCo world (:func:`pvbench.render.robot.model.build_world`) with the
LINEMOD stand-ins and the recovery module as props. Per episode, every draw
from the episode's generator (:func:`episode_rng`):

* the **module** (or the ``--target`` object): on land standing on the ground,
  on the surface a moored float whose docking face is at the floating robot's
  camera height, under water moored in mid-water 0.6 to 1.4 m down; its face
  turned by a random yaw;
* the **robot**: 1.0 to 3.0 m from the docking point, within +-45 degrees of
  the face's normal, facing the module within +-60 degrees (at rest on the
  ground, afloat at its draught, or at the module's depth +-0.3 m);
* **occluders**: 2 to 4 natural props of the environment (rocks and plants,
  logs, reeds and rocks, rocks and weeds) and 0 to 2 other objects between the
  start and the module, 0.15 to 0.5 m beside the straight line, plus the
  background scatter. They hide the module from some viewpoints, but from the
  start, with the robot turned to face it, at most ``MAX_START_OCCLUSION``
  (0.6) of it: the prop hiding most of the rest is taken away until that holds
  (measured with rays, not the renderer, so every estimator gets the same
  scenes), as the search only turns on the spot. They are not obstacles
  (props do not collide), path planning is not part of the task;
* the **light** and, on the surface, the waves (the scene's frozen pattern,
  drifting from a drawn origin; the physics floats the robot on the same waves).

Loop: physics at the model's 2 ms step; the controller (:mod:`.control`) at
20 Hz from the filtered target (:mod:`.filter`) and the robot's odometry;
every camera tick (5 Hz by default) the estimator (:mod:`.estimators`) gets
the frame and returns the module's pose in the camera, or nothing; the pose
goes into the world through the camera's pose and updates the filter.
Without any estimate yet the robot turns on the spot to search.

Success (:func:`docked`): the cabin camera within ``tol_m`` of the docking
point (``STANDOFF`` in front of the face's centre) and its heading within
``tol_deg`` of the face's inward normal (horizontal angle: the camera's fixed
10 degree pitch is part of its mount), held for ``hold_s``, within
``time_limit`` of simulated time.
"""

from __future__ import annotations

import contextlib

import math
import time
from dataclasses import dataclass, field

import numpy as np

from pvbench.errors import PvbenchError

from .control import CAMERA_OFFSET, GaitController, JetController, dock_goal, hull_yaw, jet_posture, steering_gait
from .filter import FilterConfig, TargetFilter, wrap

ENVS = ("land", "surface", "underwater")
DOCK_NAME = "dock"


#: the most of the target the props may hide from the start, facing it (the training sets' upper occlusion)
MAX_START_OCCLUSION = 0.6


@dataclass(frozen=True)
class DockConfig:
    """Settings of an episode (every length in metres, time in seconds, angle in degrees)."""

    env: str = "land"
    target: str = DOCK_NAME
    tick_hz: float = 5.0
    control_hz: float = 20.0
    time_limit: float = 60.0
    hold_s: float = 1.0
    tol_m: float = 0.05
    tol_deg: float = 10.0
    start_range: tuple[float, float] = (1.0, 3.0)
    start_bearing_deg: float = 45.0
    start_facing_deg: float = 60.0
    natural_occluders: tuple[int, int] = (2, 4)
    object_occluders: tuple[int, int] = (0, 2)
    width: int = 640
    height: int = 480
    #: a two-stage model places its crop by the filter's prediction while the filter tracks
    tracking: bool = True
    #: the filter tracks while its last accepted estimate is at most this old (s)
    tracking_age_s: float = 1.0

    def check(self) -> None:
        if self.env not in ENVS:
            raise PvbenchError(f"--env: unknown environment '{self.env}'; expected one of {', '.join(ENVS)}")
        for name in ("tick_hz", "control_hz", "time_limit", "hold_s", "tol_m", "tol_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise PvbenchError(f"dock: {name} must be a positive number, got {v!r}")
        if self.control_hz < self.tick_hz:
            raise PvbenchError(f"dock: the control rate ({self.control_hz} Hz) must be at least the camera's ({self.tick_hz} Hz)")


def episode_rng(seed: int, episode: int) -> np.random.Generator:
    """The generator of episode ``episode`` of a run with ``seed`` (independent of the other episodes)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(episode), 0xD0C]))


@dataclass
class Tick:
    """What one camera tick saw and did (for the video and the outcome)."""

    t: float
    rgb: np.ndarray | None
    T_true: np.ndarray  # the target's pose in the camera (4, 4)
    T_est: np.ndarray | None
    hull_xy: np.ndarray
    hull_yaw: float


@dataclass
class EpisodeResult:
    """The outcome of one episode (see the module docstring)."""

    env: str
    estimator: str
    seed: int
    episode: int
    success: bool
    time_to_dock: float | None
    path_length: float
    final_position_error: float
    final_heading_error_deg: float
    estimate_fraction: float
    ticks: int
    add_error: float | None  # median ADD of the estimates / the target's diameter (None: no estimate)
    start_range: float
    outcome: str = ""  # "docked", "timeout", or why the physics failed ("diverged: ...", "flipped")
    sim_s: float = 0.0  # simulated seconds
    timings_s: dict = field(default_factory=dict)  # wall seconds per stage (see run_episode)
    frames: list[Tick] = field(default_factory=list, repr=False)

    def as_row(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in ("frames", "timings_s")}


def docked(camera_pos: np.ndarray, camera_heading: float, goal_point: np.ndarray, goal_heading: float,
           tol_m: float, tol_deg: float) -> tuple[bool, float, float]:
    """Whether the camera is at the docking pose: ``(inside, position error m, heading error deg)``."""
    e = float(np.linalg.norm(np.asarray(camera_pos) - goal_point))
    h = abs(math.degrees(float(wrap(goal_heading - camera_heading))))
    return e <= tol_m and h <= tol_deg, e, h


def physics_failure(data, handles, env: str) -> str | None:
    """Why the simulation cannot go on (NaN state, an exploded velocity, the robot on its back), or None."""
    import mujoco

    w = mujoco.mjtWarning
    for kind in (w.mjWARN_BADQACC, w.mjWARN_BADQVEL, w.mjWARN_BADQPOS):
        if data.warning[kind].number > 0:  # MuJoCo resets the state after such a step: the episode is void
            return f"diverged: MuJoCo reset the simulation ({kind.name.removeprefix('mjWARN_').lower()})"
    q = data.qpos
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(data.qvel))):
        return "diverged: the state is not finite"
    if float(np.abs(data.qvel).max()) > 1e3:
        return "diverged: a velocity beyond 1000"
    up = data.xmat[handles.hull].reshape(3, 3)[:, 2]
    if env == "land" and up[2] < 0.0:
        return "flipped: the robot lies on its back"
    return None


def add_error(T_est: np.ndarray, T_true: np.ndarray, points: np.ndarray) -> float:
    """ADD (m): mean distance between the model points under the two poses."""
    a = points @ T_est[:3, :3].T + T_est[:3, 3]
    b = points @ T_true[:3, :3].T + T_true[:3, 3]
    return float(np.linalg.norm(a - b, axis=1).mean())


def dock_models():
    """The LINEMOD stand-ins and the recovery module in one model set."""
    from pvbench.dataset.models import ModelSet, open_models

    return ModelSet.merged(open_models(), open_models("dock"))


def target_face(models, obj_id: int) -> tuple[np.ndarray, np.ndarray]:
    """The docking face of a target in its model frame: the point (m) and the outward normal.

    The recovery module's is its funnel ring (:func:`pvbench.assets.procedural.dock_face`); any
    other object docks on the middle of its front (+x) side.
    """
    from pvbench.assets.procedural import MODULES, dock_face

    if models.info(obj_id).name == DOCK_NAME and obj_id == MODULES[DOCK_NAME][0]:
        return dock_face()
    v = models.mesh(obj_id).vertices
    centre = (v.min(axis=0) + v.max(axis=0)) / 2
    return np.array([v[:, 0].max(), centre[1], centre[2]]), np.array([1.0, 0.0, 0.0])


class DockWorld:
    """The MuJoCo world of the docking task for one environment (build once per process).

    ``render``: create the camera's renderer (needed by image-based estimators and videos).
    """

    def __init__(self, config: DockConfig, render: bool, models=None):
        from pvbench.geometry.camera import Camera, LINEMOD_CAMERA
        from pvbench.render.robot import model as rm
        from pvbench.render.robot import physics as rp
        from pvbench.render.robot.surroundings import Surroundings

        config.check()
        self.config = config
        self.models = models or dock_models()
        self.obj_id = self.models.id_of(config.target)
        c = LINEMOD_CAMERA
        self.camera = c if (config.width, config.height) == (c.width, c.height) else Camera(
            c.fx, c.fy, config.width / 2, config.height / 2, config.width, config.height)
        self.world = rm.build_world(config.env, self.models, [self.obj_id], self.camera.width, self.camera.height,
                                    fy=self.camera.fy)
        self.model, self.data = self.world.model, self.world.data
        self.robot = rp.RobotHandles(self.model)
        self.prop = self.world.objects[self.obj_id]
        self.surroundings = Surroundings(config.env, self.world, self.models)
        self.engine = None
        if render:
            from pvbench.render.robot.mujoco_engine import MjEngine

            self.engine = MjEngine(self.model, self.camera, self.robot.camera)
        mesh = self.models.mesh(self.obj_id)
        self.face_point, self.face_normal = target_face(self.models, self.obj_id)
        self.bottom = float(mesh.vertices[:, 2].min())
        self.diameter = float(self.models.info(self.obj_id).diameter)
        step = max(1, len(mesh.vertices) // 1000)
        self.points = np.asarray(mesh.vertices[::step], dtype=np.float64)
        self.keypoints_3d = self.models.keypoints(self.obj_id)
        from pvbench.geometry.bbox import bbox_corners

        self.box_corners = bbox_corners(mesh.vertices)
        self.float_camera_z = self._floating_camera_height() if config.env == "surface" else None

    def close(self) -> None:
        if self.engine is not None:
            self.engine.close()

    def _floating_camera_height(self) -> float:
        """The camera's height when the robot floats at rest in its swimming posture (2 s settled)."""
        import mujoco

        from pvbench.render.robot import model as rm
        from pvbench.render.robot import physics as rp

        m, d, h = self.model, self.data, self.robot
        mujoco.mj_resetData(m, d)
        self.world.park_all()
        d.qpos[h.qpos : h.qpos + 7] = [0, 0, rm.WATER_Z + rp.HULL_RADIUS - rp.floating_depth(h.mass), 1, 0, 0, 0]
        d.qpos[h.servo_qpos] = jet_posture("surface")
        d.ctrl[h.servos] = jet_posture("surface")
        hydro = rp.Hydro(water_level=rm.WATER_Z)
        for _ in range(int(2.0 / m.opt.timestep)):
            rp.apply_water(d, h, hydro, d.time)
            mujoco.mj_step(m, d)
        mujoco.mj_forward(m, d)
        z = float(d.cam_xpos[h.camera][2])
        mujoco.mj_resetData(m, d)
        return z

    # --- one episode ------------------------------------------------------------------------------

    def _setup(self, rng: np.random.Generator):
        """Place the target, the robot and the occluders; ``(face point, face normal, hydro)`` in the world."""
        import mujoco

        from pvbench.render.robot import model as rm
        from pvbench.render.robot import physics as rp
        from pvbench.render.robot.frame import yaw as yaw_matrix
        from pvbench.render.robot.surroundings import natural_size

        cfg, w, d, h = self.config, self.world, self.data, self.robot
        mujoco.mj_resetData(self.model, d)
        w.park_all()
        self.surroundings.set_light(rng)
        # the target
        psi = float(rng.uniform(-np.pi, np.pi))
        R = yaw_matrix(psi)
        if cfg.env == "land":
            z = -self.bottom
        elif cfg.env == "surface":
            z = self.float_camera_z - self.face_point[2]
        else:
            z = float(rng.uniform(-1.4, -0.6)) - self.face_point[2]
        pos = np.array([0.0, 0.0, z])
        w.place(self.prop, pos, R)
        face = pos + R @ self.face_point
        normal = R @ self.face_normal
        # the robot
        goal = dock_goal(face, normal)
        n_yaw = math.atan2(normal[1], normal[0])
        r0 = float(rng.uniform(*cfg.start_range))
        bearing = n_yaw + math.radians(float(rng.uniform(-cfg.start_bearing_deg, cfg.start_bearing_deg)))
        start = goal.camera_point[:2] + r0 * np.array([math.cos(bearing), math.sin(bearing)])
        to_target = math.atan2(pos[1] - start[1], pos[0] - start[0])
        heading = to_target + math.radians(float(rng.uniform(-cfg.start_facing_deg, cfg.start_facing_deg)))
        quat = [math.cos(heading / 2), 0.0, 0.0, math.sin(heading / 2)]
        hydro = None
        if cfg.env == "land":
            d.qpos[h.qpos : h.qpos + 7] = [start[0], start[1], 0.206, *quat]
            d.qpos[h.servo_qpos] = rp.posture(0.0)
        else:
            if cfg.env == "surface":
                z0 = rm.WATER_Z + rp.HULL_RADIUS - rp.floating_depth(h.mass)
                drift = float(rng.uniform(-np.pi, np.pi))
                waves = w.waves.placed(tuple(rng.uniform(-1, 1, 2)), float(rng.uniform(-np.pi, np.pi)),
                                       float(rng.uniform(0.1, 0.3)) * np.array([math.cos(drift), math.sin(drift)]))
                self.surroundings.waves = waves
                hydro = rp.Hydro(water_level=rm.WATER_Z, waves=waves)
            else:
                z0 = face[2] - CAMERA_OFFSET[2] + float(rng.uniform(-0.3, 0.3))
                hydro = rp.Hydro(water_level=rm.WATER_Z)
            d.qpos[h.qpos : h.qpos + 7] = [start[0], start[1], z0, *quat]
            d.qpos[h.servo_qpos] = jet_posture(cfg.env)
            d.ctrl[h.servos] = jet_posture(cfg.env)
        self._place_occluders(rng, start, pos, natural_size)
        mujoco.mj_forward(self.model, d)
        self._clear_start_view()
        return face, normal, hydro, r0

    def predicted_pose(self, flt: TargetFilter, t: float) -> np.ndarray | None:
        """The filter's prediction at ``t`` as the target's pose in the camera (upright, turned by its yaw)."""
        from pvbench.geometry.transforms import make_transform
        from pvbench.render.robot.frame import camera_view
        from pvbench.render.robot.frame import yaw as yaw_matrix

        flt.predict(t)
        state = flt.state()
        if state is None:
            return None
        f_w, f_yaw = state
        R_w = yaw_matrix(f_yaw - math.atan2(self.face_normal[1], self.face_normal[0]))
        view = camera_view(self.data, self.robot.camera)
        return make_transform(view.R.T @ R_w, view.to_cam(f_w - R_w @ self.face_point))

    def start_view_hidden(self) -> tuple[float, dict[int, int]]:
        """The fraction of the target hidden from the camera now, and the rays each prop stops.

        Rays from the camera to the target's sample points (:attr:`points`),
        against the props (scatter, target and occluder groups; not the ground,
        the water or the robot): a ray whose first hit is not the target is
        hidden, and counted against the prop it hit. The renderer is not used,
        so every estimator (``truth`` runs without one) gets the same scenes.
        """
        import mujoco

        from pvbench.render.robot import model as rm

        m, d, w = self.model, self.data, self.world
        eye = np.array(d.cam_xpos[self.robot.camera], dtype=np.float64)
        body = w.props.index(self.prop)
        R = np.array(d.mocap_quat[self.prop.mocap])
        Rm = np.zeros(9)
        mujoco.mju_quat2Mat(Rm, R)
        pts = self.points @ Rm.reshape(3, 3).T + d.mocap_pos[self.prop.mocap]
        vec = pts - eye
        n = len(vec)
        groups = np.zeros(6, np.uint8)
        groups[[rm.GROUP_SCATTER, rm.GROUP_TARGET, rm.GROUP_OCCLUDER]] = 1
        geomid = np.full(n, -1, np.int32)
        dist = np.zeros(n)
        mujoco.mj_multiRay(m, d, eye, vec.reshape(-1), groups, True, -1, geomid, dist, None, n, 1e3)
        owners = np.where(geomid >= 0, w.geom_owner[np.maximum(geomid, 0)], -1)
        hidden = (owners >= 0) & (owners != body)
        by_prop = {int(k): int(c) for k, c in zip(*np.unique(owners[hidden], return_counts=True))}
        return float(hidden.mean()) if n else 0.0, by_prop

    @contextlib.contextmanager
    def facing_target(self):
        """Within the block the robot is turned, where it stands, to face the target."""
        import mujoco

        d, h = self.data, self.robot
        quat = d.qpos[h.qpos + 3 : h.qpos + 7].copy()
        xy = d.qpos[h.qpos : h.qpos + 2]
        target = d.mocap_pos[self.prop.mocap]
        to_target = math.atan2(target[1] - xy[1], target[0] - xy[0])
        d.qpos[h.qpos + 3 : h.qpos + 7] = [math.cos(to_target / 2), 0.0, 0.0, math.sin(to_target / 2)]
        mujoco.mj_forward(self.model, d)
        try:
            yield
        finally:
            d.qpos[h.qpos + 3 : h.qpos + 7] = quat
            mujoco.mj_forward(self.model, d)

    def _clear_start_view(self) -> None:
        """Park the props that hide more than :data:`MAX_START_OCCLUSION` of the target from the start.

        Measured with the robot turned to face the target from where it starts:
        occluders may hide part of the module, as in the training sets, but
        never all of it, since the search only turns in place.
        """
        import mujoco

        with self.facing_target():
            hidden, by_prop = self.start_view_hidden()
            while hidden > MAX_START_OCCLUSION and by_prop:
                self.world.park(self.world.props[max(by_prop, key=lambda k: (by_prop[k], -k))])
                mujoco.mj_forward(self.model, self.data)
                hidden, by_prop = self.start_view_hidden()

    def _place_occluders(self, rng: np.random.Generator, start: np.ndarray, target: np.ndarray, natural_size) -> None:
        """Natural props and other objects between the start and the target, and the background scatter."""
        from pvbench.render.robot import model as rm
        from pvbench.render.robot.frame import yaw as yaw_matrix

        cfg, w = self.config, self.world
        line = target[:2] - start[:2]
        length = float(np.hypot(*line))
        along, across = line / max(length, 1e-9), np.array([-line[1], line[0]]) / max(length, 1e-9)

        def beside() -> np.ndarray:
            side = 1.0 if rng.random() < 0.5 else -1.0
            return start[:2] + along * length * rng.uniform(0.3, 0.8) + across * side * rng.uniform(0.15, 0.5)

        kinds = rm.NATURAL_KINDS[cfg.env]
        used: dict[str, int] = {}
        for _ in range(int(rng.integers(cfg.natural_occluders[0], cfg.natural_occluders[1] + 1))):
            kind = kinds[int(rng.integers(len(kinds)))]
            pool = w.occluders.get(kind, [])
            if used.get(kind, 0) >= len(pool):
                continue
            p = pool[used.get(kind, 0)]
            used[kind] = used.get(kind, 0) + 1
            size = {"rock": (0.12, 0.3), "plant": (0.2, 0.45), "log": (0.2, 0.4), "reed": (0.4, 0.9),
                    "weed": (1.0, 1.7)}[kind]
            self.surroundings.pose_natural(rng, p, beside(), float(rng.uniform(*size)))
        others = [i for i in sorted(w.objects) if i != self.obj_id]
        for i in rng.permutation(others)[: int(rng.integers(cfg.object_occluders[0], cfg.object_occluders[1] + 1))]:
            prop = w.objects[int(i)]
            mesh = self.models.mesh(int(i))
            xy = beside()
            if cfg.env == "land":
                z = -float(mesh.vertices[:, 2].min())
            elif cfg.env == "surface":
                z = rm.WATER_Z + 0.3 * float(mesh.vertices[:, 2].max())
            else:
                z = target[2] + float(rng.uniform(-0.2, 0.2))
            w.place(prop, np.array([xy[0], xy[1], z]), yaw_matrix(float(rng.uniform(-np.pi, np.pi))))
        for p in w.scatter:
            if rng.random() < 0.5:
                continue
            for _ in range(6):
                xy = target[:2] + rng.uniform(1.0, 6.0) * np.array(
                    [math.cos(a := rng.uniform(-np.pi, np.pi)), math.sin(a)])
                if float(np.hypot(*(xy - start[:2]))) > 0.6 and _off_path(xy, start[:2], target[:2], 0.6):
                    self.surroundings.pose_natural(rng, p, xy, natural_size(rng, p.kind))
                    break


def _off_path(p: np.ndarray, a: np.ndarray, b: np.ndarray, clearance: float) -> bool:
    """Whether ``p`` is at least ``clearance`` from the segment ``a``-``b``."""
    ab = b - a
    s = float(np.clip((p - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0))
    return float(np.hypot(*(p - (a + s * ab)))) >= clearance


def _render(dw: DockWorld, need_rgb: bool, need_mask: bool, t: float, water_rng: np.random.Generator,
            T_true: np.ndarray):
    """The camera's frame (colour, with the underwater look) and the target's visible mask, as asked.

    The mask alone (the oracle) is rendered in the window of the target's projected box only, without depth.
    """
    from pvbench.render.robot import model as rm
    from pvbench.render.robot.scene import ALL_GROUPS, soften_edges, world_points
    from pvbench.render.robot.frame import camera_view
    from pvbench.render.robot.underwater import WaterOptics, apply_underwater

    if dw.engine is None or not (need_rgb or need_mask):
        return None, None
    if dw.config.env == "surface":
        dw.surroundings.sim_time = t
        dw.surroundings.shape_waves()
    index = dw.world.props.index(dw.prop)
    if not need_rgb:
        roi = _box_window(dw, T_true)
        if roi is None:
            return None, np.zeros((dw.camera.height, dw.camera.width), bool)
        owner, _ = dw.engine.segment(dw.data, ALL_GROUPS, dw.world.geom_owner, depth=False, roi=roi)
        return None, owner == index
    owner, depth = dw.engine.segment(dw.data, ALL_GROUPS, dw.world.geom_owner)
    mask = owner == index
    rgb = soften_edges(dw.engine.color(dw.data, ALL_GROUPS), owner, depth)
    if dw.config.env == "underwater":
        optics = WaterOptics()
        cam = dw.camera
        pts = world_points(cam.K, depth.astype(np.float64), camera_view(dw.data, dw.robot.camera)) \
            if optics.caustics > 0 else None
        rgb = apply_underwater(rgb, depth.astype(np.float64), cam.K, optics, water_rng, pts, rm.WATER_Z)
    return rgb, mask


def _box_window(dw: DockWorld, T: np.ndarray) -> tuple[int, int, int, int] | None:
    """``(x0, y0, w, h)`` of the target's projected 3D box in the image (2 px margin), or None when unseen."""
    X = dw.box_corners @ T[:3, :3].T + T[:3, 3]
    if X[:, 2].max() <= 0.01:
        return None
    X = X[X[:, 2] > 0.01]
    K, W, H = dw.camera.K, dw.camera.width, dw.camera.height
    u = K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2]
    v = K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]
    if len(X) < 8:  # a corner behind the camera: the box may cover any part of the image
        return 0, 0, W, H
    x0, x1 = int(max(0, np.floor(u.min()) - 2)), int(min(W, np.ceil(u.max()) + 3))
    y0, y1 = int(max(0, np.floor(v.min()) - 2)), int(min(H, np.ceil(v.max()) + 3))
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1 - x0, y1 - y0


def run_episode(dw: DockWorld, estimator_spec: str, seed: int, episode: int, pose_noise: float = 0.0,
                record: bool = False) -> EpisodeResult:
    """Run episode ``episode`` of a run with ``seed``; ``record`` keeps every tick's frame (for a video)."""
    import mujoco

    from pvbench.render.robot import physics as rp
    from pvbench.render.robot.frame import camera_view, kinematics, pose_label

    from .estimators import Frame, make_estimator

    cfg, m, d, h = dw.config, dw.model, dw.data, dw.robot
    rng = episode_rng(seed, episode)
    face, normal, hydro, r0 = dw._setup(rng)
    est_rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(episode), 0xE57]))
    water_rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(episode), 0x57A7]))
    estimator = make_estimator(estimator_spec, obj_id=dw.obj_id, keypoints_3d=dw.keypoints_3d, points=dw.points,
                               diameter=dw.diameter, camera=dw.camera, pose_noise=pose_noise, rng=est_rng,
                               seed=int(rng.integers(2**31)), tracking=cfg.tracking)
    need_rgb = estimator.needs_rgb or record
    truth_goal = dock_goal(face, normal)
    flt = TargetFilter(FilterConfig())
    land = cfg.env == "land"
    gait = GaitController() if land else None
    jets = None if land else JetController(env=cfg.env)
    dt = float(m.opt.timestep)
    n_ctrl = max(1, round(1.0 / (cfg.control_hz * dt)))
    n_tick = max(1, round(1.0 / (cfg.tick_hz * dt)))
    total = round(cfg.time_limit / dt)
    gait_cmd, thrust, servos = None, np.zeros(4), None
    hold_start, success, t_dock = None, False, None
    path, last_xy = 0.0, d.xpos[h.hull][:2].copy()
    ticks, with_estimate, adds, frames = 0, 0, [], []
    last_accepted: float | None = None
    pos_err = head_err = float("nan")
    outcome = "timeout"
    clock = {"physics": 0.0, "camera": 0.0, "estimate": 0.0, "control": 0.0}
    sub: dict[str, float] = {}
    wall0 = time.perf_counter()
    k = 0
    for k in range(total + 1):
        t = k * dt
        if k % n_tick == 0:
            c0 = time.perf_counter()
            kinematics(m, d)
            T_true = pose_label(d, h.camera, dw.prop.body)
            rgb, mask = _render(dw, need_rgb, estimator.needs_mask, t, water_rng, T_true)
            c1 = time.perf_counter()
            prior = None
            if estimator.takes_prior and last_accepted is not None and t - last_accepted <= cfg.tracking_age_s:
                prior = dw.predicted_pose(flt, t)
            T_est = estimator(Frame(rgb, mask, T_true, dw.camera.K, dw.camera.width, dw.camera.height, prior))
            c2 = time.perf_counter()
            clock["camera"] += c1 - c0
            clock["estimate"] += c2 - c1
            for name, ms in getattr(estimator, "last_timings_ms", {}).items():
                sub[name] = sub.get(name, 0.0) + ms / 1000.0
            ticks += 1
            if T_est is not None:
                with_estimate += 1
                adds.append(add_error(T_est, T_true, dw.points) / dw.diameter)
                view = camera_view(d, h.camera)
                f_w = view.to_world(T_est[:3, :3] @ dw.face_point + T_est[:3, 3])
                n_w = view.R @ (T_est[:3, :3] @ dw.face_normal)
                if flt.update(np.array([*f_w, math.atan2(n_w[1], n_w[0])]), float(np.linalg.norm(T_est[:3, 3])), t):
                    last_accepted = t
            if record:
                frames.append(Tick(t, rgb, T_true, T_est, d.xpos[h.hull][:2].copy(), hull_yaw(d.xmat[h.hull].reshape(3, 3))))
            clock["control"] += time.perf_counter() - c2
        if k % n_ctrl == 0:
            c0 = time.perf_counter()
            failure = physics_failure(d, h, cfg.env)
            if failure is not None:
                outcome = failure
                break
            R = d.xmat[h.hull].reshape(3, 3)
            xy = d.xpos[h.hull][:2].copy()
            path += float(np.hypot(*(xy - last_xy)))
            last_xy = xy
            inside, pos_err, head_err = docked(d.cam_xpos[h.camera], hull_yaw(R), truth_goal.camera_point,
                                               truth_goal.heading, cfg.tol_m, cfg.tol_deg)
            if inside:
                hold_start = t if hold_start is None else hold_start
                if t - hold_start >= cfg.hold_s - 1e-9:
                    success, t_dock, outcome = True, hold_start, "docked"
                    break
            else:
                hold_start = None
            if k == total:
                break
            flt.predict(t)
            state = flt.state()
            goal = None
            if state is not None:
                f_w, f_yaw = state
                goal = dock_goal(f_w, np.array([math.cos(f_yaw), math.sin(f_yaw), 0.0]))
            if land:
                gait_cmd = gait.command(goal, d.xpos[h.hull], hull_yaw(R)) if goal is not None else None
            else:
                cmd = jets.command(goal, d, h, f_w) if goal is not None else jets.search(d, h)
                thrust, servos = cmd.thrust, cmd.servos
                d.ctrl[h.servos] = servos
            clock["control"] += time.perf_counter() - c0
        c0 = time.perf_counter()
        if land:
            if gait_cmd is None:  # search: turn on the spot
                d.ctrl[h.servos] = steering_gait(t, 0.0, SEARCH_TURN)
            elif gait_cmd.stand:
                d.ctrl[h.servos] = rp.posture(0.0)
            else:
                d.ctrl[h.servos] = steering_gait(t, gait_cmd.forward, gait_cmd.turn, gait_cmd.lateral)
        else:
            d.ctrl[h.jets] = thrust
            rp.apply_water(d, h, hydro, d.time)
        mujoco.mj_step(m, d)
        clock["physics"] += time.perf_counter() - c0
    clock["total"] = time.perf_counter() - wall0
    clock.update({f"estimate.{k2}": v for k2, v in sub.items()})

    def finite(v: float, digits: int) -> float | None:
        return round(float(v), digits) if np.isfinite(v) else None

    return EpisodeResult(
        env=cfg.env, estimator=estimator.name, seed=int(seed), episode=int(episode), success=success,
        time_to_dock=t_dock, path_length=round(path, 4), final_position_error=finite(pos_err, 4),
        final_heading_error_deg=finite(head_err, 3), estimate_fraction=round(with_estimate / max(ticks, 1), 4),
        ticks=ticks, add_error=float(np.median(adds)) if adds else None, start_range=round(r0, 4), outcome=outcome,
        sim_s=round(k * dt, 4), timings_s=clock, frames=frames)


#: hip sweep (rad) of the search turn on land (about 20 degrees/s, clockwise)
SEARCH_TURN = math.radians(15.0)
