"""3D occluders of the robot scene: physical props placed across the line of sight to a target.

Of the kinds allowed, ``objects`` are the other models, ``primitives`` the
environment's natural shapes (rocks, plants, logs, reeds, weeds, rescaled per
use; drawn three times as often as each other kind, :data:`KIND_WEIGHT`) and
``patches`` 2D cut-outs (:func:`~pvbench.render.occlusion_control.place_patch`).
A 3D occluder stays physical: it stands on the ground or the seabed, or
floats, across the line of sight to the target; an image shift moves it
sideways along its support (turned with the bearing, so the camera sees the
same side) and up or down only as far as it can sink or rise
(:func:`choose_shift_band`); hovering under water, it moves parallel to the
image plane at its depth. Its silhouette comes from a segmentation pass of it
alone, in the image window its bounding sphere covers; it is shifted,
re-measured and corrected up to :data:`FIT_ROUNDS` times.

World frame: z up, metres; image shifts in pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pvbench.dataset.models import ModelSet
from pvbench.geometry.rotations import random_rotation
from pvbench.occluders.kinds import OCCLUDER_KINDS, OccluderContext, Patch
from pvbench.occluders.placement import Placement, choose_shift
from pvbench.render import occlusion_control as oc
from pvbench.render.backgrounds import texture
from pvbench.render.config import RenderConfig
from pvbench.render.robot import model as rm
from pvbench.render.robot.config import MIN_CLEARANCE
from pvbench.render.robot.frame import View, camera_view, kinematics, rotation_between, yaw
from pvbench.render.robot.surroundings import Surroundings, natural_rest, tint
from pvbench.render.robot.targets import Target

FIT_ROUNDS = 4  # silhouettes per 3D occluder: place, then up to 3 corrections
#: How often each occluder kind is drawn, relative to the others.
KIND_WEIGHT = {"primitives": 3.0, "objects": 1.0, "patches": 1.0}


@dataclass
class Placed:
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


@dataclass
class _Rest:
    """How a resting prop sits: its support, reach and top (m), and how far it may sink or rise."""

    support: str
    radius: float
    top: float
    lift_range: tuple[float, float]
    R: np.ndarray | None = None  # objects: their rotation (natural props get theirs once sized)
    size: float = 0.0  # natural props: their height (m)


def choose_shift_band(rng, visible, silhouette, goal: int, tolerance: int, forbidden, dy_band,
                      nearest: bool = False) -> Placement | None:
    """:func:`~pvbench.occluders.placement.choose_shift` with vertical shifts limited to ``dy_band``."""
    return choose_shift(rng, visible, silhouette, goal, tolerance, forbidden, max_shift=None,
                        dy_band=None if dy_band is None else tuple(dy_band), nearest=nearest)


class OccluderPlacer:
    """Places occluders in ``surroundings``'s world, rendering silhouettes with ``engine``."""

    def __init__(self, config: RenderConfig, models: ModelSet, surroundings: Surroundings, engine,
                 camera: int, target_ids: list[int]):
        self.cfg = config
        self.cam = config.camera
        self.models = models
        self.surroundings = surroundings
        self.env = surroundings.env
        self.world = surroundings.world
        self.model, self.data = self.world.model, self.world.data
        self.engine = engine
        self.camera = camera
        self.target_ids = target_ids

    def _kinematics(self) -> None:
        kinematics(self.model, self.data)

    # --- one occluder ---------------------------------------------------------------------

    def place(self, rng: np.random.Generator, t: Target, need: int, others: np.ndarray, used: set[str],
              patches: list[tuple[Patch, int, int]], view: View) -> bool:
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
                # with truncation a target may fill the view: the patch is sized by what it must hide
                size = (oc.patch_size_for_need(rng, need, grow, t.full.shape) if self.cfg.truncation > 0
                        else oc.patch_size(rng, aim.extent, grow))
                patch = OCCLUDER_KINDS.get("patches").make(rng, ctx, *size)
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

    def _context(self, used: set[str]) -> OccluderContext:
        objs = {p.name: self.models.mesh(i).diameter for i, p in self.world.objects.items()
                if i not in self.target_ids and p.name not in used}
        prims = {p.name: 1.0 for ps in self.world.occluders.values() for p in ps if p.name not in used}
        return OccluderContext(objs, prims, texture)

    def _draw_kind(self, rng: np.random.Generator) -> str:
        """An occluder kind of the config; the environment's natural shapes weigh 3 to 1."""
        kinds = list(self.cfg.occluder_kinds)
        weights = np.array([KIND_WEIGHT.get(k, 1.0) for k in kinds])
        return kinds[int(rng.choice(len(kinds), p=weights / weights.sum()))]

    # --- a provisional pose ---------------------------------------------------------------

    def _start_3d(self, rng, t: Target, prop: rm.Prop, cu: float, cv: float, grow: float,
                  view: View) -> Placed | None:
        """A provisional pose for ``prop`` across the line of sight to target ``t``'s visible centroid (cu, cv).

        A resting prop stands on its support under a point Q of the sight line,
        tall enough to cut it; a hovering one (objects under water) sits on it.
        """
        if prop.kind == "object" and self.env == "underwater":  # hovering debris, moved parallel to the image plane
            return self._start_hovering(rng, t, prop, cu, cv, grow, view)
        P = view.c + view.ray(self.cam.K, cu, cv) * float(t.T[2, 3])  # the target's visible centroid, about
        rest = self._object_rest(rng, prop) if prop.kind == "object" else None
        h_t = None if prop.kind == "object" else self._target_height(t)
        z_plane = self.surroundings.plane_z(prop.kind)
        found = self._cut_sight_line(rng, t, prop, P, rest, h_t, grow, z_plane, view)
        if found is None:
            return None
        Q, rest, need_lift = found
        R = rest.R
        if prop.kind != "object":
            w = self.world
            w.set_scale(prop, rest.size)
            w.set_rgba(prop, tint(rng, prop))
            R, _ = natural_rest(rng, prop.kind, rest.size)
            if prop.kind == "log":  # lying across the line of sight
                sight = np.arctan2(*(P[1::-1] - view.c[1::-1]))
                R = yaw(sight + np.pi / 2 + rng.uniform(-0.5, 0.5))
        lift = float(rng.uniform(max(rest.lift_range[0], need_lift), rest.lift_range[1]))
        A = np.array([Q[0], Q[1], z_plane])
        return self._set_placed(Placed(prop, R, rest.support, A, lift, rest.lift_range, 0.5 * rest.top))

    def _start_hovering(self, rng, t: Target, prop: rm.Prop, cu: float, cv: float, grow: float,
                        view: View) -> Placed | None:
        K = self.cam.K
        d_t = self.models.mesh(t.obj_id).diameter
        d_o = self.models.mesh(prop.obj_id).diameter
        z_near = float(t.T[2, 3]) - 0.5 * d_t
        z_o = d_o * t.T[2, 3] / (rng.uniform(0.6, 1.1) * grow * d_t)
        z_o = float(np.clip(z_o, MIN_CLEARANCE + 0.5 * d_o, z_near - 0.5 * d_o - 0.01))
        if z_o - 0.5 * d_o < MIN_CLEARANCE:
            return None
        Q = view.c + view.ray(K, cu, cv) * z_o
        return self._set_placed(Placed(prop, random_rotation(rng), "free", Q))

    def _object_rest(self, rng, prop: rm.Prop) -> _Rest:
        """An object resting at a random heading: afloat on the surface, else on the ground or seabed."""
        R = yaw(rng.uniform(-np.pi, np.pi))
        mesh = self.models.mesh(prop.obj_id)
        zs = (mesh.vertices @ R.T)[:, 2]
        zmin, zmax = float(zs.min()), float(zs.max())
        height = zmax - zmin
        if self.env == "surface":
            support, lift_range = "float", (-zmin - 0.6 * height, -zmin - 0.1 * height)
        else:
            support, lift_range = "ground", (-zmin - 0.3 * height, -zmin)
        return _Rest(support, 0.5 * mesh.diameter, zmax, lift_range, R)

    def _natural_rest_at(self, rng, kind: str, h_t: float, h_q: float, grow: float) -> _Rest | None:
        """A natural prop sized to cut the sight line ``h_q`` m above its support; None when too large."""
        frac = rm.NATURAL_TOP[kind]
        size = max(h_t * rng.uniform(0.8, 1.3) * grow, h_q / frac * rng.uniform(1.15, 1.5))
        if kind in ("reed", "weed"):
            size *= rng.uniform(1.2, 2.0)
        if size > max(4.0 * h_t, 2.0 * h_q / frac):
            return None
        lo, hi = rm.NATURAL_LIFT[kind]
        support = "float" if kind == "log" else "ground"
        return _Rest(support, rm.NATURAL_RADIUS[kind] * size, frac * size, (lo * size, hi * size), size=size)

    def _cut_sight_line(self, rng, t: Target, prop: rm.Prop, P: np.ndarray, rest: _Rest | None,
                        h_t: float | None, grow: float, z_plane: float, view: View):
        """A point Q of the sight line to ``P`` that the prop can stand under and cut: ``(Q, rest, need_lift)``, or None."""
        d_t = self.models.mesh(t.obj_id).diameter
        support = rest.support if rest is not None else ("float" if prop.kind == "log" else "ground")
        for _ in range(8):
            f = float(rng.uniform(0.7, 0.95))
            Q = view.c + f * (P - view.c)
            base = self.surroundings.surface_z(Q[0], Q[1]) if support == "float" else z_plane
            h_q = max(float(Q[2] - base), 0.005)  # how tall the prop must stand to cut the sight line
            fit = rest if prop.kind == "object" else self._natural_rest_at(rng, prop.kind, h_t, h_q, grow)
            if fit is None:
                continue
            need_lift = 1.05 * h_q - fit.top  # the lowest lift at which the prop still cuts the sight line
            if need_lift > fit.lift_range[1]:
                continue
            gap = float(np.hypot(*(P[:2] - Q[:2])))
            if gap < fit.radius + 0.5 * d_t + 0.01 or float(view.to_cam(Q)[2]) - fit.radius < MIN_CLEARANCE:
                continue
            return Q, fit, need_lift
        return None

    def _target_height(self, t: Target) -> float:
        zs = (self.models.mesh(t.obj_id).vertices @ t.R.T)[:, 2]
        return float(zs.max() - zs.min())

    def _set_placed(self, pl: Placed) -> Placed:
        pos = pl.anchor.copy()
        if pl.support == "float":
            pos[2] = self.surroundings.surface_z(pos[0], pos[1])
        pos[2] += pl.lift
        self.world.place(pl.prop, pos, pl.R)
        self._kinematics()
        return pl

    # --- moving it ------------------------------------------------------------------------

    def _shift_scale(self, pl: Placed, view: View) -> tuple[np.ndarray, float, float]:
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

    def _dy_band(self, pl: Placed, view: View) -> tuple[float, float] | None:
        """The vertical shifts (px) a resting prop can make by changing its lift (None: any)."""
        if pl.support == "free":
            return None
        _, per_dy, _ = self._shift_scale(pl, view)
        if per_dy == 0.0:
            return (0.0, 0.0)
        a, b = (pl.lift_range[0] - pl.lift) / per_dy, (pl.lift_range[1] - pl.lift) / per_dy
        return (min(a, b), max(a, b))

    def _move(self, pl: Placed, dx: int, dy: int, view: View) -> bool:
        """Move a placed occluder so that its image moves by about (dx, dy) pixels; False when it cannot."""
        K = self.cam.K
        if pl.support == "free":
            Xc = view.to_cam(pl.anchor)
            new = view.to_world(Xc + np.array([dx * Xc[2] / K[0, 0], dy * Xc[2] / K[1, 1], 0.0]))
            pl.R = rotation_between(pl.anchor - view.c, new - view.c) @ pl.R  # seen from the same side
            pl.anchor = new
        else:
            per_dx, per_dy, _ = self._shift_scale(pl, view)
            anchor = pl.anchor + dx * per_dx
            lift = float(np.clip(pl.lift + dy * per_dy, *pl.lift_range))
            if view.to_cam(anchor)[2] < MIN_CLEARANCE:
                return False
            turn = np.arctan2(*(anchor[1::-1] - view.c[1::-1])) - np.arctan2(*(pl.anchor[1::-1] - view.c[1::-1]))
            pl.R = yaw(turn) @ pl.R  # turned with the bearing: seen from the same side, its outline keeps its shape
            pl.anchor, pl.lift = anchor, lift
        self._set_placed(pl)
        return True

    # --- its silhouette -------------------------------------------------------------------

    def _prop_roi(self, prop: rm.Prop) -> tuple[int, int, int, int] | None:
        """The image window (x, y, w, h) that holds all of ``prop``'s silhouette (its bounding sphere's), or None."""
        d, K, cam = self.data, self.cam.K, self.cam
        R = d.xmat[prop.body].reshape(3, 3)
        if prop.kind == "object":
            centre_b, rho = self._object_sphere(prop.obj_id)
        else:
            centre_b, rho = np.array([0.0, 0.0, 0.5 * prop.scale]), rm.NATURAL_SPHERE[prop.kind] * prop.scale
        Xc = camera_view(d, self.camera).to_cam(d.xpos[prop.body] + R @ centre_b)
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

    def _silhouette(self, prop: rm.Prop) -> np.ndarray:
        """The prop's silhouette (H, W) bool, alone, rendered in the window that holds it."""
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

    def _fit_3d(self, rng, t: Target, pl: Placed, need: int, tol: int, others, view: View) -> bool:
        """Shift, re-measure, correct: True once the occluder hides ``need`` +- ``tol`` pixels (2 tol at the last)."""
        for it in range(FIT_ROUNDS):
            sil = self._silhouette(pl.prop)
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
