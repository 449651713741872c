"""The robot's surroundings per frame: sunlight, the waves' shape, natural scatter.

World frame: z up, metres; the water's mean surface at ``z = WATER_Z``, the
seabed at ``z = SEABED_Z`` (:mod:`pvbench.render.robot.model`). Natural
scatter (rocks, plants, logs, reeds, weeds) is strewn over the view before the
occluders are placed; what it hides of a target counts towards that target's
occlusion.
"""

from __future__ import annotations

import numpy as np

from pvbench.dataset.models import ModelSet
from pvbench.geometry.rotations import axis_angle_to_matrix
from pvbench.render.robot import model as rm
from pvbench.render.robot import physics as rp
from pvbench.render.robot.frame import View, yaw

#: Heights (m) natural scatter is drawn from, per kind (grown with the distance from the robot).
SCATTER_SIZE = {"rock": (0.05, 0.2), "plant": (0.1, 0.3), "log": (0.04, 0.1), "reed": (0.25, 0.7),
                "weed": (0.3, 0.9)}


class Surroundings:
    """The environment ``env`` of ``world`` around the robot, and the water's state in this frame.

    ``waves`` and ``sim_time`` are this frame's wave pattern and clock (set
    after the robot's episode); ``hydro.water_level`` is the mean surface.
    """

    def __init__(self, env: str, world: rm.World, models: ModelSet):
        self.env = env
        self.world = world
        self.models = models
        self.hydro = rp.Hydro(water_level=rm.WATER_Z)
        self.waves = rp.Waves()
        self.sim_time = 0.0

    # --- supports ---------------------------------------------------------------------------

    def surface_z(self, x: float, y: float) -> float:
        """Height (m) of the water's surface at world ``(x, y)`` now."""
        return float(self.hydro.water_level + self.waves.height(x, y, self.sim_time))

    def plane_z(self, kind: str) -> float:
        """The plane a natural prop of ``kind`` stands on in this environment."""
        if self.env == "underwater":
            return rm.SEABED_Z
        return 0.0

    # --- light and waves --------------------------------------------------------------------

    def set_light(self, rng: np.random.Generator) -> None:
        """Draw the sun's direction and colour and the headlight's levels."""
        m, w = self.world.model, self.world
        el = rng.uniform(np.radians(35), np.radians(80))
        az = rng.uniform(-np.pi, np.pi)
        m.light_dir[w.sun_light] = [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)]
        k = rng.uniform(0.5, 0.9) if self.env != "underwater" else rng.uniform(0.35, 0.6)
        m.light_diffuse[w.sun_light] = np.clip(k * (1.0 - rng.uniform(0, 0.15, 3)), 0, 1)
        m.vis.headlight.ambient[:] = rng.uniform(0.15, 0.35)
        m.vis.headlight.diffuse[:] = rng.uniform(0.2, 0.45)

    def shape_waves(self) -> None:
        """Put the wave height field where this frame's pattern is (its frame's origin and yaw at ``sim_time``)."""
        w, m = self.world, self.world.model
        o = self.waves.frame_origin(self.sim_time)
        angle = self.waves.yaw
        m.geom_pos[w.wave_geom, :2] = o
        m.geom_quat[w.wave_geom] = [np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)]

    # --- natural props ----------------------------------------------------------------------

    def scatter(self, rng: np.random.Generator, targets: list, view: View, robot_xy: np.ndarray) -> None:
        """Strew the environment's natural props over the view, clear of ``targets`` (some may hide them)."""
        fwd = view.R[:, 2].copy()
        fwd[2] = 0.0
        fwd /= max(np.linalg.norm(fwd), 1e-9)
        heading = np.arctan2(fwd[1], fwd[0])
        for p in self.world.scatter:
            if rng.random() < 0.35:
                continue  # not every piece in every frame
            for _ in range(6):
                dist = 0.35 * (8.0 / 0.35) ** rng.random()
                bearing = heading + rng.uniform(-0.7, 0.7)
                xy = robot_xy + dist * np.array([np.cos(bearing), np.sin(bearing)])
                size = natural_size(rng, p.kind) * (0.6 + 0.3 * dist)
                if any(np.hypot(*(xy - t.pos[:2])) < 0.6 * size + 0.5 * self.models.mesh(t.obj_id).diameter
                       for t in targets):
                    continue
                self.pose_natural(rng, p, xy, size)
                break

    def pose_natural(self, rng: np.random.Generator, p: rm.Prop, xy: np.ndarray, size: float) -> None:
        """Scale, tint and rest natural prop ``p`` on its support at ``xy`` (its height ``size``)."""
        w = self.world
        w.set_scale(p, size)
        w.set_rgba(p, tint(rng, p))
        R, lift = natural_rest(rng, p.kind, size)
        z = self.plane_z(p.kind)
        if p.kind == "log":
            z = self.surface_z(*xy)
        w.place(p, np.array([xy[0], xy[1], z + lift]), R)


def natural_size(rng: np.random.Generator, kind: str) -> float:
    """A scatter prop's height (m) before it grows with its distance."""
    lo, hi = SCATTER_SIZE[kind]
    return float(rng.uniform(lo, hi))


def tint(rng: np.random.Generator, p: rm.Prop) -> np.ndarray:
    """RGBA of natural prop ``p``: its base colour, each channel scaled by 0.75 to 1.2."""
    return np.clip(p.base_rgba * np.append(rng.uniform(0.75, 1.2, 3), 1.0), 0, 1)


def natural_rest(rng: np.random.Generator, kind: str, size: float) -> tuple[np.ndarray, float]:
    """Rotation (3, 3) and origin height (m) above the support of a natural prop of height ``size``."""
    R = yaw(rng.uniform(-np.pi, np.pi))
    if kind == "rock":
        R = axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0, np.radians(20))) @ R
        return R, -size * rng.uniform(0.1, 0.35)  # partly buried
    if kind == "log":
        return R, -0.5 * size * rng.uniform(0.3, 0.7)  # floating, about half under
    if kind == "weed":
        R = axis_angle_to_matrix(rng.normal(size=3) * [1, 1, 0], rng.uniform(0, np.radians(12))) @ R
    return R, -0.02 * size
