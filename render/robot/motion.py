"""The robot's seeded episode before each image: a start state, then 0.4 to 1.0 s of a behaviour.

On ``land`` it walks (a trot of its eight servos at a drawn frequency and
stride), on the ``surface`` it floats and cruises with its jets (buoyancy of
the submerged hull, drag, waves drifting over a drawn origin), ``underwater``
it swims forwards and dives with its jets (:mod:`pvbench.render.robot.physics`).
Every draw comes from the image's generator, in a fixed order. World frame:
z up, metres, seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pvbench.geometry.rotations import axis_angle_to_matrix, matrix_to_quaternion
from pvbench.render.robot import model as rm
from pvbench.render.robot import physics as rp
from pvbench.render.robot.frame import yaw as yaw_matrix


@dataclass
class Episode:
    """What one simulated episode leaves for the image."""

    state: dict  # what the label records (``extra["robot"]``)
    sim_time: float  # seconds simulated (the waves' clock)
    waves: rp.Waves | None = None  # this frame's wave pattern (surface only)


@dataclass
class _Start:
    command: rp.Command
    hydro: rp.Hydro | None
    t0: float = 0.0
    waves: rp.Waves | None = None


def simulate(rng: np.random.Generator, env: str, world: rm.World, handles: rp.RobotHandles) -> Episode:
    """Reset the world, start the robot from a seeded state and run it for a seeded while."""
    import mujoco

    m, d, h = world.model, world.data, handles
    mujoco.mj_resetData(m, d)
    world.park_all()
    yaw = rng.uniform(-np.pi, np.pi)
    x0, y0 = rng.uniform(-2.0, 2.0, 2)
    duration = float(rng.uniform(0.4, 1.0))
    if env == "land":
        start = _start_walk(rng, d, h, yaw, x0, y0)
    elif env == "surface":
        start = _start_float(rng, world, d, h, yaw, x0, y0)
    else:
        start = _start_dive(rng, d, h, yaw, x0, y0)
    mujoco.mj_forward(m, d)
    rp.simulate(m, d, h, start.command, duration, start.hydro, t0=start.t0)
    mujoco.mj_forward(m, d)
    sim_time = float(d.time)
    pos = d.xpos[h.hull].copy()
    frac = 0.0
    if start.hydro is not None:
        depth = float(start.hydro.water_height(pos[0], pos[1], sim_time)) - (pos[2] - rp.HULL_RADIUS)
        frac = float(rp.cap_volume(depth) / rp.HULL_VOLUME)
    state = {
        "behaviour": start.command.behaviour,
        "sim_seconds": round(duration, 4),
        "hull_position_m": [float(v) for v in pos],
        "hull_quat_wxyz": [float(v) for v in d.xquat[h.hull]],
        "submerged_fraction": frac,
    }
    return Episode(state, sim_time, start.waves)


def _quat_of_yaw(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def _start_walk(rng, d, h: rp.RobotHandles, yaw: float, x0: float, y0: float) -> _Start:
    """Standing on the ground at a drawn phase of a drawn trot."""
    gait = rp.Gait(rng.uniform(0.8, 1.2), np.radians(rng.uniform(18, 28)), np.radians(rng.uniform(28, 40)))
    t0 = float(rng.uniform(0, 1.0 / gait.frequency))
    d.qpos[h.servo_qpos] = rp.gait_targets(t0, gait)
    d.qpos[h.qpos : h.qpos + 7] = [x0, y0, 0.206, *_quat_of_yaw(yaw)]
    return _Start(rp.Command("walk", gait=gait), None, t0)


def _start_float(rng, world: rm.World, d, h: rp.RobotHandles, yaw: float, x0: float, y0: float) -> _Start:
    """Afloat at its draught, slightly tilted, on drifting waves; cruising with its jets."""
    drift_dir = rng.uniform(-np.pi, np.pi)
    waves = world.waves.placed((x0 + rng.uniform(-1, 1), y0 + rng.uniform(-1, 1)),
                               rng.uniform(-np.pi, np.pi),
                               rng.uniform(0.2, 0.6) * np.array([np.cos(drift_dir), np.sin(drift_dir)]))
    hydro = rp.Hydro(water_level=rm.WATER_Z, waves=waves)
    z0 = rm.WATER_Z + rp.HULL_RADIUS - rp.floating_depth(h.mass) + rng.uniform(-0.01, 0.01)
    tilt = axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0, np.radians(4)))
    q = matrix_to_quaternion(tilt @ yaw_matrix(yaw))
    d.qpos[h.qpos : h.qpos + 7] = [x0, y0, z0, *q]
    d.qpos[h.servo_qpos] = rp.posture(rp.KNEE_CRUISE)
    heading = yaw + rng.uniform(-0.4, 0.4)
    command = rp.Command("float", direction=np.array([np.cos(heading), np.sin(heading), 0.0]),
                         effort=float(rng.uniform(0.2, 0.9)))
    return _Start(command, hydro, 0.0, waves)


def _start_dive(rng, d, h: rp.RobotHandles, yaw: float, x0: float, y0: float) -> _Start:
    """Under water above the seabed, swimming forwards and down."""
    hydro = rp.Hydro(water_level=rm.WATER_Z)
    z0 = rm.SEABED_Z + rng.uniform(0.45, 0.8)
    d.qpos[h.qpos : h.qpos + 7] = [x0, y0, z0, *_quat_of_yaw(yaw)]
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    direction = fwd + np.array([0.0, 0.0, rng.uniform(-0.6, 0.1)])
    d.qpos[h.servo_qpos] = rp.posture(rp.swim_knee(direction))
    command = rp.Command("dive", direction=direction, effort=float(rng.uniform(0.3, 1.0)))
    return _Start(command, hydro, 0.0)
