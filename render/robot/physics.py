"""Physics of the spherical amphibious robot: hydrodynamics, gait, jets and behaviours.

Units: metres, kilograms, seconds, newtons; world frame z up, the water's mean
surface at ``z = water_level``.

* **Buoyancy** comes from the submerged volume of the hull sphere alone (radius
  :data:`HULL_RADIUS`): with the sphere's centre at ``z_c`` and the local water
  height ``eta``, the submerged depth is ``h = clip(eta - (z_c - R), 0, 2R)``
  and the submerged volume the spherical cap ``V = pi h^2 (3R - h) / 3``. The
  force ``rho g V`` acts straight up through the sphere's centre (the centroid
  of any cap of a sphere lies on the vertical through its centre) and is
  applied with ``xfrc_applied`` every step, with the torque it makes about the
  hull's centre of mass (which lies 0.02 m below the sphere's centre: this
  is what rights the robot). MuJoCo's global ``density``/``viscosity`` stay 0.
  The legs' own volume is neglected (about 0.5 l against the hull's 14.1 l).
* **Drag**, scaled by the submerged fraction ``V / V_sphere``: linear plus
  quadratic in the hull's velocity relative to still water,
  ``F = -f (c_lin v + 0.5 rho C_d A |v| v)`` with ``A = pi R^2``, and the same
  form for the angular velocity. Added mass is not modelled.
* **Waves**: a frozen pattern of a few sinusoids drifting over the water
  (:class:`Waves`); the buoyancy uses the wave height at the hull's centre, the
  renderer draws the same surface (a height field built once, moved per frame).
* **Servos**: the eight position actuators; :func:`gait_targets` is a diagonal
  trot (front-left with rear-right, rear-left with front-right): the hip servos
  sweep the feet backwards in stance, the knee servos lift them in swing.
* **Jets**: each pushes the robot along its shank towards the hull
  (``-z`` of its nozzle site); :func:`allocate_thrust` finds the four thrusts
  in ``[0, max]`` whose sum is closest to a wanted world force (bounded least
  squares), and :func:`allocate_along` scales the force down along its
  direction when it is out of reach. The swimming postures point the shanks
  horizontally outwards on the surface (:data:`KNEE_CRUISE`; afloat only the
  horizontal push is allocated) and, under water, up and outwards to go down
  (:func:`swim_knee`), so that the jets can push forwards, sideways and down.
  Under water the wanted force also cancels the hull's net buoyancy (a
  depth-keeping feed-forward), so "forwards" stays level.

Behaviours (:func:`simulate`): ``walk`` (land), ``float`` (cruising on the
surface with the jets) and ``dive`` (under water, forwards and down). Every
draw comes from the caller's generator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

RHO_WATER = 1000.0  # kg/m^3, fresh water
GRAVITY = 9.81
HULL_RADIUS = 0.15
HULL_VOLUME = 4.0 / 3.0 * np.pi * HULL_RADIUS**3
LEGS = ("fl", "rl", "rr", "fr")
#: +1 for the left legs, -1 for the right ones (the hip sweep that moves a foot backwards).
LEG_SIDE = (1.0, 1.0, -1.0, -1.0)
#: Diagonal trot: front-left with rear-right, rear-left with front-right.
LEG_PHASE = (0.0, 0.5, 0.0, 0.5)
KNEE_CRUISE = np.radians(90.0)  # shanks horizontal, outwards


def swim_knee(direction: np.ndarray) -> float:
    """Knee angle (rad) for a wanted force along ``direction``: 90 deg level, up to 150 deg (jets up) to dive."""
    d = np.asarray(direction, dtype=np.float64)
    dz = float(d[2] / max(np.linalg.norm(d), 1e-9))
    return float(np.radians(np.clip(90.0 - 60.0 * dz, 30.0, 150.0)))


def cap_volume(h: np.ndarray | float, radius: float = HULL_RADIUS) -> np.ndarray | float:
    """Volume (m^3) of the cap of depth ``h`` (m) of a sphere; ``h`` is clipped to [0, 2 radius]."""
    h = np.clip(h, 0.0, 2.0 * radius)
    return np.pi * h * h * (3.0 * radius - h) / 3.0


def floating_depth(mass: float, radius: float = HULL_RADIUS) -> float:
    """Submerged depth ``h`` (m) at which the hull of a robot of ``mass`` (kg) floats (bisection)."""
    target = mass / RHO_WATER
    if target >= 4.0 / 3.0 * np.pi * radius**3:
        return 2.0 * radius
    lo, hi = 0.0, 2.0 * radius
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cap_volume(mid, radius) < target else (lo, mid)
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class Waves:
    """A frozen wave pattern drifting over the water (metres, seconds).

    ``eta(x, y, t) = sum_k a_k sin(k_k . p + phi_k)`` with ``p`` the point in
    the pattern's frame: ``p = R(-yaw) ((x, y) - origin - drift t)``. A frozen
    pattern is what the renderer can draw cheaply (a height field built once
    and moved per frame); each frame places it anew (:meth:`placed`), which
    draws the sea's phase.

    Attributes:
        amplitude, wavelength, direction, phase: (K,) the components (m, m, rad, rad).
        origin: (2,) where the pattern's origin is at t = 0; yaw: its rotation (rad);
        drift: (2,) its velocity (m/s).
    """

    amplitude: np.ndarray = field(default_factory=lambda: np.zeros(0))
    wavelength: np.ndarray = field(default_factory=lambda: np.ones(0))
    direction: np.ndarray = field(default_factory=lambda: np.zeros(0))
    phase: np.ndarray = field(default_factory=lambda: np.zeros(0))
    origin: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0
    drift: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def draw(cls, rng: np.random.Generator, max_amplitude: float = 0.012, count: int = 3) -> "Waves":
        """A calm random sea: ``count`` components, total amplitude ``max_amplitude``, wavelengths 0.6 to 2.5 m."""
        a = rng.dirichlet(np.full(count, 2.0)) * max_amplitude
        lam = rng.uniform(0.6, 2.5, count)
        main = rng.uniform(0, 2 * np.pi)
        return cls(a, lam, main + rng.normal(0.0, 0.5, count), rng.uniform(0, 2 * np.pi, count))

    def placed(self, origin, yaw: float, drift) -> "Waves":
        from dataclasses import replace

        return replace(self, origin=(float(origin[0]), float(origin[1])), yaw=float(yaw),
                       drift=(float(drift[0]), float(drift[1])))

    @property
    def max_height(self) -> float:
        return float(np.sum(np.abs(self.amplitude)))

    def pattern(self, px, py) -> np.ndarray:
        """Height of the pattern at ``(px, py)`` in its own frame (any broadcastable shapes)."""
        px, py = np.asarray(px, dtype=np.float64), np.asarray(py, dtype=np.float64)
        out = np.zeros(np.broadcast(px, py).shape)
        for a, lam, d, p in zip(self.amplitude, self.wavelength, self.direction, self.phase):
            k = 2 * np.pi / lam
            out += a * np.sin(k * (np.cos(d) * px + np.sin(d) * py) + p)
        return out

    def frame_origin(self, t: float) -> np.ndarray:
        return np.asarray(self.origin) + np.asarray(self.drift) * t

    def height(self, x, y, t: float) -> np.ndarray:
        """Water height above the mean level at world ``(x, y)`` (broadcastable) at time ``t``."""
        if len(self.amplitude) == 0:
            return np.zeros(np.broadcast(np.asarray(x), np.asarray(y)).shape)
        ox, oy = self.origin[0] + self.drift[0] * t, self.origin[1] + self.drift[1] * t
        dx, dy = np.asarray(x, dtype=np.float64) - ox, np.asarray(y, dtype=np.float64) - oy
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return self.pattern(c * dx + s * dy, -s * dx + c * dy)


@dataclass(frozen=True)
class Hydro:
    """Water around the robot: level, waves and drag coefficients.

    Attributes:
        water_level: z of the mean surface (m).
        waves: surface waves (none by default).
        c_lin: linear drag, N s/m; c_d: quadratic drag coefficient of the sphere.
        c_heave: extra linear damping of vertical motion while the hull pierces
            the surface (the energy its bobbing radiates as waves), N s/m, about
            0.3 of critical for the 6 kg robot.
        k_lin: angular linear drag, N m s/rad; k_quad: angular quadratic, N m s^2/rad^2.
    """

    water_level: float = 0.0
    waves: Waves = field(default_factory=Waves)
    c_lin: float = 4.0
    c_d: float = 0.6
    c_heave: float = 40.0
    k_lin: float = 0.08
    k_quad: float = 0.02

    def water_height(self, x, y, t: float):
        return self.water_level + self.waves.height(x, y, t)

    def wrench(self, centre: np.ndarray, com: np.ndarray, vel: np.ndarray, omega: np.ndarray, t: float):
        """Force and torque (world, about ``com``) on the hull: buoyancy plus drag.

        Args:
            centre: (3,) the sphere's centre; com: (3,) the hull body's centre of mass;
            vel: (3,) linear velocity of the centre; omega: (3,) angular velocity; t: time (s).

        Returns:
            ``(force (3,), torque (3,), submerged fraction)``. Scalar arithmetic: this runs every step.
        """
        R = HULL_RADIUS
        eta = self.water_level + (float(self.waves.height(centre[0], centre[1], t)) if len(self.waves.amplitude) else 0.0)
        h = min(max(eta - (float(centre[2]) - R), 0.0), 2.0 * R)
        vol = math.pi * h * h * (3.0 * R - h) / 3.0
        frac = vol / HULL_VOLUME
        fx, fy, fz = 0.0, 0.0, RHO_WATER * GRAVITY * vol
        vx, vy, vz = float(vel[0]), float(vel[1]), float(vel[2])
        if frac > 0:
            speed = math.sqrt(vx * vx + vy * vy + vz * vz)
            k = frac * (self.c_lin + 0.5 * RHO_WATER * self.c_d * math.pi * R * R * speed)
            fx, fy, fz = fx - k * vx, fy - k * vy, fz - k * vz
            if frac < 1.0:
                fz -= self.c_heave * vz
        rx, ry, rz = (float(centre[i] - com[i]) for i in range(3))
        tx, ty, tz = ry * fz - rz * fy, rz * fx - rx * fz, rx * fy - ry * fx
        if frac > 0:
            wx, wy, wz = float(omega[0]), float(omega[1]), float(omega[2])
            k = frac * (self.k_lin + self.k_quad * math.sqrt(wx * wx + wy * wy + wz * wz))
            tx, ty, tz = tx - k * wx, ty - k * wy, tz - k * wz
        return np.array([fx, fy, fz]), np.array([tx, ty, tz]), frac


class RobotHandles:
    """Indices of the robot's parts in a compiled model (see ``assets/robot``)."""

    def __init__(self, model, prefix: str = ""):
        import mujoco

        def idx(kind, name):
            i = mujoco.mj_name2id(model, kind, prefix + name)
            if i < 0:
                raise KeyError(f"robot model has no {prefix + name}")
            return i

        obj = mujoco.mjtObj
        self.hull = idx(obj.mjOBJ_BODY, "hull")
        self.centre_site = idx(obj.mjOBJ_SITE, "centre")
        self.camera = idx(obj.mjOBJ_CAMERA, "eye")
        jid = idx(obj.mjOBJ_JOINT, "root")
        self.qpos = int(model.jnt_qposadr[jid])
        self.qvel = int(model.jnt_dofadr[jid])
        self.servos = np.array(
            [idx(obj.mjOBJ_ACTUATOR, f"servo_{part}_{leg}") for leg in LEGS for part in ("hip", "knee")]
        )
        self.servo_qpos = np.array(
            [model.jnt_qposadr[idx(obj.mjOBJ_JOINT, f"{part}_{leg}")] for leg in LEGS for part in ("hip", "knee")]
        )
        self.jets = np.array([idx(obj.mjOBJ_ACTUATOR, f"jet_{leg}") for leg in LEGS])
        self.jet_sites = np.array([idx(obj.mjOBJ_SITE, f"jet_{leg}") for leg in LEGS])
        self.max_thrust = float(model.actuator_ctrlrange[self.jets[0], 1])
        self.mass = float(model.body_subtreemass[self.hull])


# --- controllers -------------------------------------------------------------------------


@dataclass(frozen=True)
class Gait:
    """Diagonal trot: frequency (Hz), hip sweep amplitude and knee lift (radians)."""

    frequency: float = 1.0
    hip_amplitude: float = np.radians(25.0)
    knee_lift: float = np.radians(35.0)
    duty: float = 0.5


def gait_targets(t: float, gait: Gait = Gait()) -> np.ndarray:
    """Servo targets (8,) ``[hip_fl, knee_fl, hip_rl, knee_rl, ...]`` at time ``t`` for walking forwards."""
    out = np.empty(8)
    for i, (side, offset) in enumerate(zip(LEG_SIDE, LEG_PHASE)):
        p = (t * gait.frequency + offset) % 1.0
        if p < gait.duty:  # stance: the foot sweeps from front to back, on the ground
            s = p / gait.duty
            sweep, lift = -1.0 + 2.0 * s, 0.0
        else:  # swing: lifted, back to the front
            s = (p - gait.duty) / (1.0 - gait.duty)
            sweep, lift = 1.0 - 2.0 * (0.5 - 0.5 * np.cos(np.pi * s)), np.sin(np.pi * s)
        out[2 * i] = side * gait.hip_amplitude * sweep
        out[2 * i + 1] = gait.knee_lift * lift
    return out


def posture(knee: float) -> np.ndarray:
    """Servo targets (8,) with the hips straight and every knee at ``knee`` radians."""
    out = np.zeros(8)
    out[1::2] = knee
    return out


def jet_directions(data, handles: RobotHandles) -> np.ndarray:
    """(3, 4) world directions of the force each jet exerts on the robot (per newton of thrust)."""
    return -data.site_xmat[handles.jet_sites].reshape(4, 3, 3)[:, :, 2].T


def allocate_thrust(directions: np.ndarray, force: np.ndarray, max_thrust: float, sweeps: int = 20) -> np.ndarray:
    """Thrusts (4,) in ``[0, max_thrust]`` whose resultant ``directions @ t`` is closest to ``force`` (3,).

    Bounded least squares by projected coordinate descent (20 sweeps are plenty
    for 4 jets), started from the least-norm solution so that of the many
    combinations giving the same push (four jets, three dimensions) the even
    one is taken.
    """
    A = np.asarray(directions, dtype=np.float64)
    b = np.asarray(force, dtype=np.float64)
    G = A.T @ A
    c = A.T @ b
    t = np.clip(np.linalg.pinv(A) @ b, 0.0, max_thrust)  # from the least-norm (even) solution
    for _ in range(sweeps):
        for i in range(len(t)):
            if G[i, i] <= 1e-12:
                continue
            t[i] = min(max(t[i] + (c[i] - G[i] @ t) / G[i, i], 0.0), max_thrust)
    return t


def allocate_along(directions: np.ndarray, force: np.ndarray, max_thrust: float, max_skew: float = 0.05) -> np.ndarray:
    """Like :func:`allocate_thrust`, but keeps the direction when ``force`` is out of reach.

    Non-negative thrusts ``t`` with ``directions @ t = force`` (no upper bound) are scaled by
    ``min(1, max_thrust / max(t))``: the largest force along the wanted direction that this
    combination of jets gives, rather than a skewed nearest one. When the jets cannot push that
    way at all (the resultant misses by more than ``max_skew`` of the asked force), the nearest
    bounded resultant of :func:`allocate_thrust`.
    """
    force = np.asarray(force, dtype=np.float64)
    norm = float(np.linalg.norm(force))
    if norm == 0.0:
        return np.zeros(np.shape(directions)[1])
    t = allocate_thrust(directions, force, np.inf)
    if float(np.linalg.norm(directions @ t - force)) > max_skew * norm:
        return allocate_thrust(directions, force, max_thrust)
    peak = float(t.max())
    return t if peak <= max_thrust else t * (max_thrust / peak)


# --- behaviours ---------------------------------------------------------------------------


@dataclass
class Command:
    """What the robot does during a simulation.

    Attributes:
        behaviour: ``"walk"``, ``"float"``, ``"dive"`` or ``"idle"``.
        direction: (3,) wanted direction of motion in the world (``float``/``dive``).
        effort: fraction of the jets' combined thrust to ask for, [0, 1].
        gait: the trot for ``walk``.
    """

    behaviour: str = "idle"
    direction: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    effort: float = 0.8
    gait: Gait = field(default_factory=Gait)


def simulate(model, data, handles: RobotHandles, command: Command, duration: float, hydro: Hydro | None,
             t0: float = 0.0, realloc_every: int = 25) -> None:
    """Advance ``data`` by ``duration`` seconds under ``command`` (water forces when ``hydro``).

    The gait's clock starts at ``t0``; the thrust allocation is refreshed every
    ``realloc_every`` steps (the jets' geometry changes slowly).
    """
    import mujoco

    dt = float(model.opt.timestep)
    steps = int(round(duration / dt))
    thrust = np.zeros(4)
    d = np.asarray(command.direction, dtype=np.float64)
    d = d / max(np.linalg.norm(d), 1e-9)
    wanted = d * command.effort * handles.max_thrust * 2.0  # two jets' worth: what the layout can always give
    if command.behaviour == "dive":  # cancel the net buoyancy of the submerged hull
        wanted = wanted - np.array([0.0, 0.0, (RHO_WATER * HULL_VOLUME - handles.mass) * GRAVITY])
    if command.behaviour == "float":
        data.ctrl[handles.servos] = posture(KNEE_CRUISE)
    elif command.behaviour == "dive":
        data.ctrl[handles.servos] = posture(swim_knee(wanted))
    elif command.behaviour == "idle":
        data.ctrl[handles.servos] = posture(0.0)
    for k in range(steps):
        t = t0 + k * dt
        if command.behaviour == "walk":
            data.ctrl[handles.servos] = gait_targets(t, command.gait)
        elif command.behaviour in ("float", "dive") and k % realloc_every == 0:
            A = jet_directions(data, handles)
            if command.behaviour == "float":  # afloat, only the horizontal push matters (buoyancy holds it up)
                A = A * np.array([[1.0], [1.0], [0.0]])
            thrust = allocate_along(A, wanted, handles.max_thrust)
        data.ctrl[handles.jets] = thrust
        if hydro is not None:
            apply_water(data, handles, hydro, data.time)
        mujoco.mj_step(model, data)
    if hydro is not None:
        data.xfrc_applied[handles.hull] = 0.0
    data.ctrl[handles.jets] = 0.0


def apply_water(data, handles: RobotHandles, hydro: Hydro, t: float) -> float:
    """Set the hull's ``xfrc_applied`` to the water's wrench; returns the submerged fraction."""
    centre = data.xpos[handles.hull]
    com = data.xipos[handles.hull]
    vel = data.qvel[handles.qvel : handles.qvel + 3]
    omega = data.qvel[handles.qvel + 3 : handles.qvel + 6]  # a free joint's angular velocity is in the body frame
    R = data.xmat[handles.hull].reshape(3, 3)
    force, torque, frac = hydro.wrench(centre, com, vel, R @ omega, t)
    data.xfrc_applied[handles.hull, :3] = force
    data.xfrc_applied[handles.hull, 3:] = torque
    return frac
