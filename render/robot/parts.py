"""Building blocks of the robot scene's MuJoCo world (``MjSpec`` edits): textures, materials, props.

Natural props are built at unit height (1 m tall at scale 1, their base at the
body origin; the scene rescales them per use); object props are the models'
meshes, split by vertex colour. Every prop is a mocap body without
collisions, parked at ``z = PARK_Z`` (below the world, beyond the far plane)
until the scene poses it. Random shapes draw from the caller's generator.
"""

from __future__ import annotations

import numpy as np

PARK_Z = -500.0  # where unused props wait (beyond the far plane)


# --- textures ------------------------------------------------------------------------------


def noise_texture(seed: int, size: int, c0, c1, grain: float, octaves: int = 5) -> np.ndarray:
    """(size, size, 3) uint8: two-colour fractal noise plus grain (fixed seed: the same world every time)."""
    from pvbench.render.backgrounds import value_noise

    rng = np.random.default_rng(seed)
    t = value_noise(rng, size, size, octaves)[..., None]
    img = np.asarray(c0, np.float32) + (np.asarray(c1, np.float32) - np.asarray(c0, np.float32)) * t
    img += grain * rng.standard_normal((size, size, 1)).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def add_texture(spec, name: str, img: np.ndarray) -> None:
    import mujoco

    tex = spec.add_texture()
    tex.name = name
    tex.type = mujoco.mjtTexture.mjTEXTURE_2D
    tex.width, tex.height = int(img.shape[1]), int(img.shape[0])
    tex.nchannel = 3
    tex.data = np.ascontiguousarray(img[::-1]).tobytes()


def add_material(spec, name: str, texture: str | None, repeat=(1.0, 1.0), rgba=(1, 1, 1, 1), specular=0.1,
                  texuniform: bool = False) -> None:
    import mujoco

    mat = spec.add_material()
    mat.name = name
    if texture is not None:
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = texture
    mat.texrepeat = list(repeat)
    mat.texuniform = texuniform
    mat.rgba = list(rgba)
    mat.specular = specular
    mat.shininess = 0.1
    mat.reflectance = 0.0


def add_sky(spec, top, bottom) -> None:
    import mujoco

    tex = spec.add_texture()
    tex.name = "sky"
    tex.type = mujoco.mjtTexture.mjTEXTURE_SKYBOX
    tex.builtin = mujoco.mjtBuiltin.mjBUILTIN_GRADIENT
    tex.rgb1, tex.rgb2 = list(top), list(bottom)
    tex.width = tex.height = 128


# --- props -------------------------------------------------------------------------------


def mocap_body(spec, name: str):
    body = spec.worldbody.add_body()
    body.name = name
    body.mocap = True
    body.pos = [0.0, 0.0, PARK_Z]
    body.mass = 0.1
    body.inertia = [1e-4, 1e-4, 1e-4]
    body.explicitinertial = True
    return body


def geom(body, gtype, size, pos=(0, 0, 0), quat=(1, 0, 0, 0), rgba=(1, 1, 1, 1), group=0, material=None):
    g = body.add_geom()
    g.type = gtype
    g.size = list(size) + [0.0] * (3 - len(size))
    g.pos = list(pos)
    g.quat = list(quat)
    g.rgba = list(rgba)
    g.group = group
    g.contype = 0
    g.conaffinity = 0
    g.mass = 0.0
    if material:
        g.material = material
    return g


def tilt_quat(azimuth: float, tilt: float) -> list[float]:
    """Quaternion turning +z by ``tilt`` towards the horizontal direction ``azimuth``."""
    axis = np.array([-np.sin(azimuth), np.cos(azimuth), 0.0])
    return [float(np.cos(tilt / 2)), *(axis * np.sin(tilt / 2)).tolist()]


def add_natural(spec, name: str, kind: str, group: int, rng: np.random.Generator):
    """A natural prop of unit height (1 m tall at scale 1; its base at the body origin)."""
    import mujoco

    G = mujoco.mjtGeom
    body = mocap_body(spec, name)
    if kind == "rock":  # an ellipsoid, centred: the scene buries it partly
        geom(body, G.mjGEOM_ELLIPSOID, (0.6, 0.5, 0.5), (0, 0, 0.5), group=group, material="rock")
    elif kind == "log":  # a capsule lying along x, half afloat
        geom(body, G.mjGEOM_CAPSULE, (0.5, 1.2), (0, 0, 0.5), tilt_quat(0.0, np.pi / 2), group=group, material="bark")
    elif kind in ("plant", "reed", "weed"):
        n = {"plant": 7, "reed": 9, "weed": 4}[kind]
        for i in range(n):
            az = 2 * np.pi * (i + rng.uniform(-0.3, 0.3)) / n
            if kind == "plant":  # flattened ellipsoid leaves fanning out from the base
                tilt = rng.uniform(0.35, 0.8)
                half = (0.16, 0.08, 0.5)
                mat = "leaf"
            elif kind == "reed":  # tall thin stems
                tilt = rng.uniform(0.0, 0.25)
                half = (0.025, 0.025, 0.5)
                mat = "reed"
            else:  # kelp-like ribbons
                tilt = rng.uniform(0.05, 0.3)
                half = (0.09, 0.012, 0.5)
                mat = "weed"
            q = tilt_quat(az, tilt)
            centre = 0.5 * np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
            gt = G.mjGEOM_ELLIPSOID if kind == "plant" else (G.mjGEOM_CAPSULE if kind == "reed" else G.mjGEOM_BOX)
            size = (half[0], half[2]) if kind == "reed" else half
            geom(body, gt, size, centre, q, group=group, material=mat)
    elif kind == "calib":
        geom(body, G.mjGEOM_BOX, (1.0, 1.0, 1e-4), (0, 0, 1e-4), group=group)
    else:
        raise ValueError(kind)
    return body


def split_by_colour(mesh) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``[(vertices (n, 3), faces (m, 3), rgba (4,))]``: one submesh per distinct vertex colour."""
    V, F = mesh.vertices, mesh.faces
    if mesh.colors is None:
        return [(V, F, np.array([0.7, 0.7, 0.7, 1.0]))]
    C = mesh.colors[F]  # (m, 3, 3)
    same = (C[:, 1] == C[:, 2]).all(axis=1)
    face_col = np.where(same[:, None], C[:, 1], C[:, 0])  # two vertices agree, or the first
    cols, inverse = np.unique(face_col, axis=0, return_inverse=True)
    out = []
    for k, col in enumerate(cols):
        f = F[inverse.reshape(-1) == k]
        used, f_new = np.unique(f, return_inverse=True)
        out.append((V[used], f_new.reshape(-1, 3), np.append(col / 255.0, 1.0)))
    return out


def add_object(spec, name: str, mesh, group: int):
    import mujoco

    body = mocap_body(spec, name)
    for k, (V, F, rgba) in enumerate(split_by_colour(mesh)):
        m = spec.add_mesh()
        m.name = f"{name}_part{k}"
        m.uservert = V.astype(np.float32).reshape(-1).tolist()
        m.userface = F.astype(np.int32).reshape(-1).tolist()
        m.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
        g = geom(body, mujoco.mjtGeom.mjGEOM_MESH, (1, 1, 1), rgba=rgba, group=group)
        g.meshname = m.name
    return body
