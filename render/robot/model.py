"""The MuJoCo world of the robot scene: the robot, an environment, targets and props.

:func:`build_world` loads the robot (``assets/robot/spherical_robot.xml``) into
an ``MjSpec`` and adds, for one environment:

* ``land``: a ground plane (z = 0) with a procedural dirt texture, a sky;
* ``surface``: a water body whose mean surface is z = 0: a height field of a
  frozen wave pattern (:func:`wave_pattern_for`, built once) that the scene
  moves and turns per frame around the robot (:data:`WAVE_FIELD_SIZE`), a flat
  plane just below its troughs beyond it, a sky;
* ``underwater``: a sandy seabed at z = :data:`SEABED_Z`, the surface at z = 0
  above it, a dark-water background (the underwater image model in
  :mod:`pvbench.render.robot.underwater` then fades distant things to the water colour);

then one mocap body ("prop") per object model (the targets, and the other
models as occluders), and pools of natural props: rocks and plants (land),
logs, reeds and rocks (surface), rocks and weeds (under water), both as placed
occluders and as background scatter. Everything but the robot is a mocap body
without collisions, posed per frame by the scene; an unused prop is parked far
below the world, outside the camera's far plane.

Target meshes: MuJoCo meshes carry no vertex colours, so each model is split
into one mesh geom per distinct vertex colour (faces take the colour their
vertices share, else the first vertex's), each with that colour as its rgba;
models without colours get one grey geom. The body frame is the model frame.

Geom groups (the renderer shows a subset per pass): 0 world, 1 scatter,
2 targets, 3 occluders, 4 the robot (hidden from its own camera), 5 the
calibration quad.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pvbench.assets import ASSETS_DIR
from pvbench.dataset.models import ModelSet
from pvbench.errors import PvbenchError
from pvbench.render.robot.parts import (
    PARK_Z, add_material, add_natural, add_object, add_sky, add_texture, noise_texture,
)

ENVIRONMENTS = ("land", "surface", "underwater")
ROBOT_XML = ASSETS_DIR / "robot" / "spherical_robot.xml"
#: Ballast (kg) per environment: flooded under water, so the robot is just positively buoyant (+2.3 N).
BALLAST_KG = {"land": 0.001, "surface": 0.001, "underwater": 7.9}
SEABED_Z = -2.0
WATER_Z = 0.0
#: Side (m) and samples per side of the wave height field that follows the robot, and the
#: largest wave height it can hold (m).
WAVE_FIELD_SIZE = 8.0
WAVE_FIELD_SAMPLES = 121
WAVE_HEADROOM = 0.04

GROUP_WORLD, GROUP_SCATTER, GROUP_TARGET, GROUP_OCCLUDER, GROUP_ROBOT, GROUP_CALIB = range(6)

#: Natural prop kinds per environment (placed occluders and background scatter).
NATURAL_KINDS = {"land": ("rock", "plant"), "surface": ("log", "reed", "rock"), "underwater": ("rock", "weed")}
#: Natural props (unit height at scale 1): top of the shape / its height, horizontal reach / height,
#: radius of a sphere about (0, 0, 0.5) that holds the shape / height, and the range of the origin's
#: height above the support / height (buried, sunk or afloat).
NATURAL_TOP = {"rock": 1.0, "plant": 0.75, "log": 1.0, "reed": 0.95, "weed": 0.9}
NATURAL_RADIUS = {"rock": 0.6, "plant": 0.45, "log": 1.1, "reed": 0.3, "weed": 0.4}
NATURAL_SPHERE = {"rock": 0.62, "plant": 1.05, "log": 1.75, "reed": 0.6, "weed": 0.75}
NATURAL_LIFT = {"rock": (-0.6, -0.05), "plant": (-0.5, 0.0), "log": (-0.45, -0.15), "reed": (-0.5, 0.0),
                "weed": (-0.5, 0.0)}
OCCLUDER_POOL = 4  # props of each natural kind available as placed occluders
SCATTER_POOL = {"rock": 8, "plant": 8, "log": 4, "reed": 6, "weed": 8}


@dataclass
class Prop:
    """A posable body of the world.

    Attributes:
        name: unique name; kind: ``"object"`` (a model of the set), or a natural
            kind (``rock``, ``plant``, ``log``, ``reed``, ``weed``, ``calib``).
        body: body id; mocap: its mocap index; geoms: (n,) its geom ids.
        group: geom group; obj_id: the model id for ``object`` props.
        base_size, base_pos: (n, 3) geom sizes and positions at scale 1 (natural props
            are rescaled per use by scaling both).
        height: height (m) at scale 1 (natural props: the unit shape is 1 m tall).
    """

    name: str
    kind: str
    body: int
    mocap: int
    geoms: np.ndarray
    group: int
    obj_id: int | None = None
    base_size: np.ndarray | None = None
    base_pos: np.ndarray | None = None
    base_rgba: np.ndarray | None = None
    height: float = 1.0
    scale: float = 1.0


@dataclass
class World:
    """A compiled world and where its parts are."""

    env: str
    model: object
    data: object
    objects: dict[int, Prop]
    occluders: dict[str, list[Prop]]
    scatter: list[Prop]
    calib: Prop
    geom_owner: np.ndarray  # (ngeom,) index into ``props`` or -1
    props: list[Prop] = field(default_factory=list)
    wave_hfield: int = -1
    wave_geom: int = -1
    waves: object = None  # the frozen wave pattern (physics.Waves), surface only
    sun_light: int = 0

    def park(self, prop: Prop) -> None:
        self.data.mocap_pos[prop.mocap] = (0.0, 0.0, PARK_Z)
        self.data.mocap_quat[prop.mocap] = (1.0, 0.0, 0.0, 0.0)

    def park_all(self) -> None:
        for p in self.props:
            self.park(p)

    def place(self, prop: Prop, pos: np.ndarray, R: np.ndarray) -> None:
        """Pose ``prop``'s body at ``pos`` (3,) with rotation ``R`` (3, 3), world frame."""
        from pvbench.geometry.rotations import matrix_to_quaternion

        self.data.mocap_pos[prop.mocap] = pos
        self.data.mocap_quat[prop.mocap] = matrix_to_quaternion(R)

    def set_scale(self, prop: Prop, scale: float) -> None:
        """Scale a natural prop (its geoms' sizes and offsets)."""
        if prop.base_size is None:
            raise ValueError(f"{prop.name} cannot be scaled")
        self.model.geom_size[prop.geoms] = prop.base_size * scale
        self.model.geom_pos[prop.geoms] = prop.base_pos * scale
        prop.scale = float(scale)

    def set_rgba(self, prop: Prop, rgba: np.ndarray) -> None:
        self.model.geom_rgba[prop.geoms] = rgba


# --- the world -----------------------------------------------------------------------------


def wave_pattern_for(amplitude: float):
    """The world's frozen wave pattern (fixed seed): total amplitude ``amplitude`` (m, at most :data:`WAVE_HEADROOM`)."""
    from pvbench.render.robot.physics import Waves

    if amplitude <= 0:
        return Waves()
    return Waves.draw(np.random.default_rng(2024), min(float(amplitude), WAVE_HEADROOM * 0.95))


def build_world(env: str, models: ModelSet, target_ids: list[int], width: int, height: int,
                wave_amplitude: float = 0.012, fy: float | None = None) -> World:
    """Compile the world of ``env`` with every model of ``models`` as a prop (``target_ids`` in group 2).

    ``wave_amplitude``: total amplitude (m) of the surface's wave pattern (0: a flat sea).
    ``fy``: focal length (px) of the images; the robot camera's ``fovy`` becomes
    ``2 atan(height / (2 fy))``, so MuJoCo's own view of the model (its viewer,
    a plain ``mujoco.Renderer``) matches the dataset's vertical field of view.
    """
    import mujoco

    if env not in ENVIRONMENTS:
        raise PvbenchError(f"unknown environment '{env}'; expected one of {', '.join(ENVIRONMENTS)}")
    spec = mujoco.MjSpec.from_file(str(ROBOT_XML))
    spec.body("ballast").mass = BALLAST_KG[env]
    if fy is not None:
        spec.camera("eye").fovy = float(np.degrees(2.0 * np.arctan(height / (2.0 * fy))))
    _configure(spec, width, height)
    rng = np.random.default_rng(12345)  # fixed: the prop shapes are part of the world, not of an image
    _add_natural_materials(spec)
    _add_sun(spec)
    wave_pattern = wave_pattern_for(wave_amplitude if env == "surface" else 0.0)
    if env == "land":
        _add_land(spec)
    elif env == "surface":
        _add_surface(spec, wave_pattern)
    else:
        _add_underwater(spec)
    names = _add_props(spec, env, models, target_ids, rng)
    try:
        model = spec.compile()
    except Exception as exc:  # mujoco raises ValueError with the compiler's message
        raise PvbenchError(f"the robot scene's MuJoCo model does not compile: {exc}") from None
    data = mujoco.MjData(model)
    props, owner = _index_props(model, names)
    objects = {p.obj_id: p for p in props if p.kind == "object"}
    occluders: dict[str, list[Prop]] = {}
    for p in props:
        if p.group == GROUP_OCCLUDER and p.kind != "object":
            occluders.setdefault(p.kind, []).append(p)
    scatter = [p for p in props if p.group == GROUP_SCATTER]
    calib = next(p for p in props if p.kind == "calib")
    w = World(env, model, data, objects, occluders, scatter, calib, owner, props)
    if env == "surface":
        _attach_waves(w, wave_pattern)
    w.sun_light = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_LIGHT, "sun")
    w.park_all()
    return w


def _configure(spec, width: int, height: int) -> None:
    """Compiler, offscreen buffer, clipping planes and headlight of the world."""
    import mujoco

    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    vis = spec.visual
    vis.global_.offwidth = max(int(width), 64)
    vis.global_.offheight = max(int(height), 64)
    vis.quality.offsamples = 0  # multisampling costs 2.5x on llvmpipe: the scene softens edges itself
    vis.quality.shadowsize = 0
    vis.map.znear = 0.005
    vis.map.zfar = 60.0
    spec.stat.extent = 2.0  # near plane 0.01 m, far plane 120 m
    spec.stat.center = [0.0, 0.0, 0.0]
    vis.headlight.ambient = [0.25, 0.25, 0.25]
    vis.headlight.diffuse = [0.35, 0.35, 0.35]
    vis.headlight.specular = [0.05, 0.05, 0.05]


def _add_natural_materials(spec) -> None:
    """The textured materials of the natural props (fixed seeds)."""
    add_texture(spec, "rock", noise_texture(1, 128, (95, 90, 85), (165, 160, 150), 14.0))
    add_material(spec, "rock", "rock", (2, 2))
    add_texture(spec, "leaf", noise_texture(2, 64, (40, 95, 30), (90, 150, 50), 8.0))
    add_material(spec, "leaf", "leaf")
    add_texture(spec, "bark", noise_texture(3, 128, (70, 50, 30), (125, 95, 60), 10.0))
    add_material(spec, "bark", "bark", (3, 1))
    add_texture(spec, "reed", noise_texture(4, 64, (110, 120, 60), (160, 160, 90), 6.0))
    add_material(spec, "reed", "reed")
    add_texture(spec, "weed", noise_texture(5, 64, (30, 80, 40), (80, 130, 60), 8.0))
    add_material(spec, "weed", "weed")


def _add_sun(spec) -> None:
    """A directional light named ``sun`` (the scene draws its direction and colour per frame)."""
    import mujoco

    sun = spec.worldbody.add_light()
    sun.name = "sun"
    sun.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    sun.dir = [0.3, 0.2, -1.0]
    sun.pos = [0.0, 0.0, 10.0]
    sun.castshadow = False
    sun.diffuse = [0.7, 0.7, 0.7]
    sun.ambient = [0.15, 0.15, 0.15]
    sun.specular = [0.1, 0.1, 0.1]


def _ground_geom(spec, name: str, z: float, material: str, size: float = 60.0):
    """A ground plane at height ``z`` (m) that the robot's feet collide with."""
    import mujoco

    g = spec.worldbody.add_geom()
    g.name = name
    g.type = mujoco.mjtGeom.mjGEOM_PLANE
    g.size = [size, size, 0.1]
    g.pos = [0.0, 0.0, z]
    g.material = material
    g.group = GROUP_WORLD
    g.contype, g.conaffinity = 1, 2
    g.friction = [1.0, 0.02, 0.001]
    return g


def _add_land(spec) -> None:
    add_sky(spec, (0.45, 0.65, 0.95), (0.85, 0.9, 0.95))
    add_texture(spec, "dirt", noise_texture(6, 512, (95, 75, 50), (150, 135, 95), 12.0, octaves=6))
    add_material(spec, "dirt", "dirt", (0.5, 0.5), texuniform=True)
    _ground_geom(spec, "ground", 0.0, "dirt")


def _add_surface(spec, wave_pattern) -> None:
    """Sky, a flat far sea just below the troughs, and the wave height field (its heights set after compiling)."""
    import mujoco

    add_sky(spec, (0.5, 0.7, 0.95), (0.88, 0.92, 0.96))
    add_texture(spec, "water", noise_texture(7, 256, (20, 70, 90), (50, 105, 120), 5.0))
    add_material(spec, "water", "water", (1.0, 1.0), specular=0.6, texuniform=True)
    far = _ground_geom(spec, "water_far", WATER_Z - wave_pattern.max_height - 0.005, "water")
    far.contype = far.conaffinity = 0
    hf = spec.add_hfield()
    hf.name = "waves"
    hf.nrow = hf.ncol = WAVE_FIELD_SAMPLES
    hf.size = [WAVE_FIELD_SIZE / 2, WAVE_FIELD_SIZE / 2, 2 * WAVE_HEADROOM, WAVE_HEADROOM]
    hf.userdata = [0.5] * (WAVE_FIELD_SAMPLES * WAVE_FIELD_SAMPLES)  # the real heights are set after compiling
    g = spec.worldbody.add_geom()
    g.name = "water"
    g.type = mujoco.mjtGeom.mjGEOM_HFIELD
    g.hfieldname = "waves"
    g.pos = [0.0, 0.0, WATER_Z - WAVE_HEADROOM]
    g.material = "water"
    g.group = GROUP_WORLD
    g.contype = g.conaffinity = 0


def _add_underwater(spec) -> None:
    """Dark-water sky, the sandy seabed, and the surface seen from below."""
    import mujoco

    add_sky(spec, (0.1, 0.3, 0.38), (0.02, 0.1, 0.16))
    add_texture(spec, "sand", noise_texture(8, 512, (150, 135, 100), (205, 190, 150), 10.0, octaves=6))
    add_material(spec, "sand", "sand", (0.6, 0.6), texuniform=True)
    _ground_geom(spec, "seabed", SEABED_Z, "sand")
    top = spec.worldbody.add_geom()
    top.name = "surface_from_below"
    top.type = mujoco.mjtGeom.mjGEOM_BOX
    top.size = [60.0, 60.0, 0.01]
    top.pos = [0.0, 0.0, WATER_Z + 0.01]
    top.rgba = [0.35, 0.6, 0.65, 1.0]
    top.group = GROUP_WORLD
    top.contype = top.conaffinity = 0


def _add_props(spec, env: str, models: ModelSet, target_ids: list[int],
               rng: np.random.Generator) -> list[tuple[str, str, int | None, int]]:
    """Every model, the natural pools of ``env`` and the calibration quad: ``[(name, kind, obj_id, group)]``."""
    names: list[tuple[str, str, int | None, int]] = []
    for obj_id in models.infos:
        group = GROUP_TARGET if obj_id in target_ids else GROUP_OCCLUDER
        add_object(spec, f"obj_{obj_id}", models.mesh(obj_id), group)
        names.append((f"obj_{obj_id}", "object", obj_id, group))
    for kind in NATURAL_KINDS[env]:
        for i in range(OCCLUDER_POOL):
            add_natural(spec, f"occ_{kind}_{i}", kind, GROUP_OCCLUDER, rng)
            names.append((f"occ_{kind}_{i}", kind, None, GROUP_OCCLUDER))
        for i in range(SCATTER_POOL[kind]):
            add_natural(spec, f"scatter_{kind}_{i}", kind, GROUP_SCATTER, rng)
            names.append((f"scatter_{kind}_{i}", kind, None, GROUP_SCATTER))
    add_natural(spec, "calib", "calib", GROUP_CALIB, rng)
    names.append(("calib", "calib", None, GROUP_CALIB))
    return names


def _index_props(model, names: list[tuple[str, str, int | None, int]]) -> tuple[list[Prop], np.ndarray]:
    """The compiled props, and each geom's owner (ngeom,): its index into the props, or -1."""
    import mujoco

    props: list[Prop] = []
    owner = np.full(model.ngeom, -1, np.int32)
    for name, kind, obj_id, group in names:
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        geoms = np.nonzero(model.geom_bodyid == b)[0]
        p = Prop(name, kind, b, int(model.body_mocapid[b]), geoms, group, obj_id)
        if kind not in ("object",):
            p.base_size = model.geom_size[geoms].copy()
            p.base_pos = model.geom_pos[geoms].copy()
        p.base_rgba = model.geom_rgba[geoms].copy()
        owner[geoms] = len(props)
        props.append(p)
    return props, owner


def _attach_waves(w: World, wave_pattern) -> None:
    """Write the frozen wave pattern into the compiled height field; the scene moves and turns its geom."""
    import mujoco

    model = w.model
    w.wave_hfield = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_HFIELD, "waves")
    w.wave_geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "water")
    w.waves = wave_pattern
    model.geom_sameframe[w.wave_geom] = 0  # the scene turns it: its rotation must come from geom_quat
    # elevation e in [0, 1] -> z_geom + 2 h e with z_geom = WATER_Z - h: the mean surface at WATER_Z.
    # Rows run along y. Written after compiling, which would rescale user data to [0, 1]; the
    # renderer uploads it when its context is created.
    xs = np.linspace(-WAVE_FIELD_SIZE / 2, WAVE_FIELD_SIZE / 2, WAVE_FIELD_SAMPLES)
    eta = wave_pattern.pattern(xs[None, :], xs[:, None])
    adr, n = int(model.hfield_adr[w.wave_hfield]), WAVE_FIELD_SAMPLES
    model.hfield_data[adr : adr + n * n] = np.clip((eta + WAVE_HEADROOM) / (2 * WAVE_HEADROOM), 0, 1).reshape(-1)


def physics_world(env: str):
    """The robot alone in ``env`` (ground on land, nothing else in water): ``(model, data)`` for physics tests."""
    import mujoco

    if env not in ENVIRONMENTS:
        raise PvbenchError(f"unknown environment '{env}'; expected one of {', '.join(ENVIRONMENTS)}")
    spec = mujoco.MjSpec.from_file(str(ROBOT_XML))
    spec.body("ballast").mass = BALLAST_KG[env]
    if env == "land":
        g = spec.worldbody.add_geom()
        g.type = mujoco.mjtGeom.mjGEOM_PLANE
        g.size = [20.0, 20.0, 0.1]
        g.contype, g.conaffinity = 1, 2
    model = spec.compile()
    return model, mujoco.MjData(model)
