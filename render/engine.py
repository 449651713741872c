"""The pyrender offscreen engine: one persistent scene per process.

Every model gets one node, created once and shown or hidden per image, so
meshes are uploaded to the GL context only once. The camera sits at the GL
origin and objects are posed in the camera frame: a node's pose is
``opencv_to_opengl_pose(T_m2c)``.

Pixel centres: pvbench's labels put pixel centres at integer coordinates
(OpenCV). pyrender's ``IntrinsicsCamera`` maps OpenCV coordinate ``u`` to GL
window coordinate ``u``, where GL pixel ``i`` has its centre at ``i + 0.5``.
pyrender renders into a 4x multisampled framebuffer and resolves depth with a
NEAREST blit, which keeps sample 0 instead of the pixel centre (on Mesa
llvmpipe at (0.375, 0.125) of the pixel: +0.38 in x, +0.88 in y in top-down
rows; other drivers put samples elsewhere). So the engine

* renders every pass that labels depend on (depth-only passes, and the depth of
  the final image) into pyrender's single-sample framebuffer, where GL samples
  pixel centres, about 3x faster than the multisampled one here; with
  ``antialias=True`` the colour image alone comes from a multisampled pass
  (and the scene's depth from one more single-sample pass);
* measures where the GL implementation samples (:meth:`Engine.calibrate`: a
  binary search on the edge of a screen-aligned quad, to 1/256 px) and shifts
  the principal point by it, so masks and depth line up with
  :func:`~pvbench.geometry.camera.project_points` on every backend (tested
  against the CPU rasteriser, IoU >= 0.98).

Both are done by replacing two methods of pyrender's (pinned) ``Renderer`` on
the instance (:func:`_configure_viewport`, :func:`_read_framebuffer`); the
read-back linearises depth in the covered pixels' box only, and a silhouette pass
(:meth:`Engine.render_mask`) skips linearising altogether.

Every framebuffer pass is also confined to the shown models' screen box (the
projection of their posed 3D bounding boxes, plus a margin): a scissor
rectangle limits the clear, the rasterisation, the multisample resolve and the
read-back to it, and the rest of the returned image is empty. A model covers a
few percent of a 640x480 image, so this saves most of the per-pixel work
(clears, resolves and read-backs of full frames). A pixel inside the box gets
exactly the value it gets in a full-frame pass (the scissor only discards
fragments; tested bit for bit), so datasets do not change.
"""

from __future__ import annotations

import atexit
import ctypes
import os
import shutil
import tempfile
from dataclasses import dataclass

import numpy as np

from pvbench.errors import PvbenchError
from pvbench.geometry.bbox import bbox_corners
from pvbench.geometry.camera import Camera, opencv_to_opengl_pose
from pvbench.mesh import Mesh
from pvbench.render.calibration import sampling_offset


#: Light kinds of :class:`Light`; at most :data:`MAX_LIGHTS_PER_KIND` of each per image (pyrender's limit).
LIGHT_KINDS = ("directional", "point", "spot")
MAX_LIGHTS_PER_KIND = 4
#: Side of a shadow map, texels (pyrender's default: 2048).
SHADOW_MAP_SIZE = 1024
#: How a fragment reads a shadow map: ``"bilinear"``, one depth comparison with each of the 4 nearest
#: texels, bilinearly weighted (percentage-closer filtering over 2x2 texels, as a GPU's shadow sampler
#: does). pyrender averages 3x3 such lookups (36 comparisons per light and fragment), which on a CPU
#: rasteriser doubles the colour pass of a shadowed scene (docs/rendering.md). Part of a shadowed
#: dataset's identity.
SHADOW_FILTER = "bilinear"
#: pyrender's (pinned) 3x3 filter call in ``shaders/mesh.frag``, and what replaces it.
_PCF_CALL = "float shadow = PCF(shadow_map, textureSize(shadow_map, 0), light_coords.xy, compare);"
_BILINEAR_CALL = ("float shadow = texture2DShadowLerp(shadow_map, textureSize(shadow_map, 0), "
                  "light_coords.xy, compare);")


@dataclass
class Light:
    """A light in the OpenCV camera frame.

    ``direction`` (3,): where a directional or spot light shines (pointing from
    the light); ``position`` (3,), metres: where a point or spot light sits.
    A directional light's radiance is ``intensity``; a point or spot light's
    falls off as ``intensity / distance**2`` (pyrender's convention), and a
    spot's also from its ``cone_deg`` (inner, outer) half-angles to zero.
    """

    direction: np.ndarray
    color: np.ndarray  # (3,) in [0, 1]
    intensity: float
    kind: str = "directional"
    position: np.ndarray | None = None
    cone_deg: tuple[float, float] = (10.0, 30.0)


class Engine:
    """Offscreen renderer with a persistent scene.

    Args:
        camera: intrinsics and image size.
        max_lights: directional light nodes kept in the scene.
        shadows: colour passes (:meth:`render`) cast shadows from the
            directional and spot lights (pyrender's shadow maps; point lights
            cast none, which pyrender does not implement). Only the lights in
            use are then in the scene, as every light node takes a shadow pass.
    """

    def __init__(self, camera: Camera, max_lights: int = 3, antialias: bool = True, shadows: bool = False):
        import pyrender  # imported here: PYOPENGL_PLATFORM must be set first
        import pyrender.light
        import pyrender.renderer

        # shadow maps of SHADOW_MAP_SIZE (pyrender's 2048 costs 4x the fill on a CPU rasteriser, for
        # texels finer than the image's pixels: the shadow cameras are fitted to the shown models)
        pyrender.light.SHADOW_TEX_SZ = pyrender.renderer.SHADOW_TEX_SZ = SHADOW_MAP_SIZE

        self._pr = pyrender
        if os.environ.get("PYOPENGL_PLATFORM") == "osmesa":
            _stable_osmesa_context_ids()
        self.camera = camera
        self.scene = _ordered_light_scene(pyrender, bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.3, 0.3, 0.3])
        self.renderer = pyrender.OffscreenRenderer(camera.width, camera.height)
        platform = self.renderer._platform
        if hasattr(platform, "_egl_display"):  # closing one engine must not end the others' display
            platform.delete_context = _delete_egl_context.__get__(platform)
        inner = self.renderer._renderer
        inner._pvbench_multisample = False
        inner._pvbench_region = None  # (x0, y0, x1, y1) top-down, end exclusive; None: full frame
        inner._configure_forward_pass_viewport = _configure_viewport.__get__(inner)
        inner._read_main_framebuffer = _read_framebuffer.__get__(inner)
        inner._pvbench_shadow_box = None  # (centre (3,), radius) of the shown models, GL camera frame
        inner._configure_shadow_mapping_viewport = _configure_shadow_viewport.__get__(inner)
        inner._get_light_cam_matrices = _light_cam_matrices.__get__(inner)
        self.shadows = shadows
        self._shader_dir = None
        if shadows:  # pyrender's shaders with the one-lookup shadow filter, in a folder of this engine's
            self._shader_dir = _bilinear_shadow_shaders(os.path.join(os.path.dirname(pyrender.__file__), "shaders"))
            inner._program_cache = type(inner._program_cache)(shader_dir=self._shader_dir)
        #: nodes that receive shadows but do not bound the shadow cameras (a support plane metres wide)
        self.shadow_receivers: set[str] = set()
        #: (N, 3) points (OpenCV camera frame) the shadow cameras also frame, where shadows fall on a
        #: receiver (None: none)
        self.shadow_points: np.ndarray | None = None
        self._inner = inner
        # OSMesa has no framebuffer objects: one single-sample pass gives colour and depth
        self.antialias = antialias and self.renderer._platform.supports_framebuffers()
        self._closed = False
        # release the GL context before interpreter shutdown (pyrender's __del__
        # at exit prints import errors once sys.meta_path is gone)
        atexit.register(self.close)
        self._cam_node = self.scene.add(self._make_camera(camera), pose=np.eye(4))
        self._lights = [
            self.scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=0.0), name=f"light-fixed-{i:02d}",
                           pose=np.eye(4))
            for i in range(max_lights)
        ]
        if shadows:  # no shadow pass for an unused light: the nodes join the scene per image
            for node in self._lights:
                self.scene.remove_node(node)
        #: light nodes per kind beyond the fixed directional ones, made on first use, in the scene while used
        self._pool: dict[str, list] = {kind: [] for kind in LIGHT_KINDS}
        self._in_scene: list = []
        self._default_material: dict[str, list[tuple[float, float]]] = {}
        self._nodes: dict[str, object] = {}
        self._materials: dict[str, object] = {}
        self._textured: set[str] = set()
        self._texture_cache: dict[int, tuple] = {}  # id(TextureSet) -> (the set, pyrender textures)
        self._corners: dict[str, np.ndarray] = {}  # (8, 3) model-frame bounding box, metres
        self._placed: dict[str, tuple[np.ndarray, float]] = {}  # key -> (T_m2c, scale)
        #: Confine passes to the shown models' screen box (see the module notes).
        self.scissor = True
        self.pixel_offset = self.calibrate()
        cam = self._cam_node.camera
        cam.cx, cam.cy = camera.cx + self.pixel_offset[0], camera.cy + self.pixel_offset[1]

    @staticmethod
    def _make_camera(camera: Camera):
        import pyrender

        return pyrender.IntrinsicsCamera(camera.fx, camera.fy, camera.cx, camera.cy, znear=0.01, zfar=100.0)

    def calibrate(self, steps: int = 8) -> tuple[float, float]:
        """Measure where the GL implementation samples pixels, in OpenCV coordinates.

        Returns ``(ox, oy)``: GL pixel ``(i, j)`` (top-down rows) is covered
        by a primitive when its edge passes ``(i + ox, j + oy)``, measured with
        an unshifted camera; shifting ``cx, cy`` by it puts sampling at integer
        coordinates, as the labels assume.
        """
        import trimesh

        pr, cam = self._pr, self.camera
        self._cam_node.camera.cx, self._cam_node.camera.cy = cam.cx, cam.cy
        u0, v0 = float(cam.width // 2 - 10), float(cam.height // 2 - 10)

        def quad_node(du: float, dv: float):
            us, vs = np.array([u0 + du, u0 + 20.0]), np.array([v0 + dv, v0 + 20.0])
            X, Y = (us - cam.cx) / cam.fx, (vs - cam.cy) / cam.fy
            V = np.array([[X[0], Y[0], 0], [X[1], Y[0], 0], [X[1], Y[1], 0], [X[0], Y[1], 0]])
            tm = trimesh.Trimesh(V, [[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]], process=False)
            return self.scene.add(pr.Mesh.from_trimesh(tm), pose=_at_z1())

        def first(du: float, dv: float) -> tuple[int, int]:
            node = quad_node(du, dv)
            others = [n for n in self._nodes.values()]
            for n in others:
                n.mesh.is_visible = False
            depth = self.renderer.render(self.scene, flags=pr.RenderFlags.DEPTH_ONLY)
            self.scene.remove_node(node)
            ys, xs = np.nonzero(depth > 0)
            return int(xs.min()), int(ys.min())

        return sampling_offset(first, (u0, v0), steps)

    def gl_info(self) -> dict:
        from OpenGL import GL

        def s(x):
            v = GL.glGetString(x)
            return v.decode() if v else None

        return {"gl_vendor": s(GL.GL_VENDOR), "gl_renderer": s(GL.GL_RENDERER), "gl_version": s(GL.GL_VERSION)}

    # --- scene content ---------------------------------------------------------

    def add_mesh(self, key: str, mesh: Mesh, color_factor: bool = False) -> None:
        """Register a mesh (metres, vertex colours) under ``key``, hidden.

        With ``color_factor`` the mesh gets its own material whose base colour
        can be tinted per image (:meth:`set_tint`).
        """
        pr = self._pr
        tm = mesh.to_trimesh()
        # no material passed: from_trimesh drops the vertex colours of a mesh given
        # one, and keeps a copy of it, so a tint set on ours would change nothing
        pm = pr.Mesh.from_trimesh(tm, smooth=False)
        if color_factor:
            material = pm.primitives[0].material
            material.baseColorFactor = np.ones(4)
            material.metallicFactor, material.roughnessFactor = 0.0, 0.8
            material.alphaMode = "OPAQUE"
            self._materials[key] = material
        pm.is_visible = False
        self._nodes[key] = self.scene.add(pm, pose=np.eye(4))
        self._corners[key] = bbox_corners(mesh.vertices)

    def add_textured_mesh(self, key: str, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray) -> None:
        """Register a mesh with texture coordinates ``uv`` (N, 2) under ``key``, hidden.

        Its surface is a texture set given per image (:meth:`set_texture`),
        its base colour tinted by :meth:`set_tint`.
        """
        import trimesh

        pr = self._pr
        tm = trimesh.Trimesh(vertices, faces, visual=trimesh.visual.TextureVisuals(uv=uv), process=False)
        material = pr.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=0.0,
                                                roughnessFactor=1.0)
        pm = pr.Mesh.from_trimesh(tm, material=material, smooth=False)
        pm.is_visible = False
        self._materials[key] = pm.primitives[0].material  # from_trimesh copies the material
        self._nodes[key] = self.scene.add(pm, pose=np.eye(4))
        self._corners[key] = bbox_corners(np.asarray(vertices, dtype=np.float64))
        self._textured.add(key)

    def set_texture(self, key: str, texture) -> None:
        """Give node ``key`` (registered by :meth:`add_textured_mesh`) a
        :class:`~pvbench.render.textures.TextureSet`'s maps."""
        if key not in self._textured:
            raise PvbenchError(f"{key}: not a textured mesh")
        pr = self._pr
        cached = self._texture_cache.get(id(texture))
        if cached is None:
            rough = np.zeros((*texture.roughness.shape, 3), np.uint8)
            rough[..., 0] = texture.roughness  # pyrender reads roughness from red, metallic from green
            rough[..., 1] = 255
            cached = (texture, pr.Texture(source=texture.base, source_channels="RGB"),
                      pr.Texture(source=rough, source_channels="RGB"),
                      pr.Texture(source=texture.normal, source_channels="RGB"))
            self._texture_cache[id(texture)] = cached
        mat = self._materials[key]
        mat.baseColorTexture, mat.metallicRoughnessTexture, mat.normalTexture = cached[1:]

    def has(self, key: str) -> bool:
        return key in self._nodes

    def tinted_keys(self) -> set[str]:
        """The nodes registered with ``color_factor`` (their colour is set by :meth:`set_tint`)."""
        return set(self._materials)

    def set_tint(self, key: str, rgba) -> None:
        self._materials[key].baseColorFactor = np.asarray(rgba, dtype=np.float64)

    def place(self, key: str, T_m2c: np.ndarray, scale: float = 1.0) -> None:
        """Pose node ``key`` at ``T_m2c`` (OpenCV camera frame), optionally scaled, and show it."""
        M = opencv_to_opengl_pose(T_m2c)
        if scale != 1.0:
            M = M @ np.diag([scale, scale, scale, 1.0])
        node = self._nodes[key]
        self.scene.set_pose(node, M)
        node.mesh.is_visible = True
        self._placed[key] = (np.array(T_m2c, dtype=np.float64), float(scale))

    def hide_all(self) -> None:
        for node in self._nodes.values():
            node.mesh.is_visible = False

    def set_lights(self, lights: list[Light], ambient) -> None:
        """Set the image's lights and the ambient colour (3,).

        Directional lights take the fixed nodes first (at most ``max_lights``
        without shadows); point and spot lights, and directional ones beyond
        those, take nodes that are in the scene only while used. At most
        :data:`MAX_LIGHTS_PER_KIND` of each kind.
        """
        counts = {kind: sum(L.kind == kind for L in lights) for kind in LIGHT_KINDS}
        unknown = sorted({L.kind for L in lights} - set(LIGHT_KINDS))
        if unknown or max(counts.values(), default=0) > MAX_LIGHTS_PER_KIND:
            raise PvbenchError(f"lights: kinds {', '.join(LIGHT_KINDS)}, at most {MAX_LIGHTS_PER_KIND} of each "
                               f"(got {counts}{', unknown ' + ', '.join(unknown) if unknown else ''})")
        self.scene.ambient_light = np.asarray(ambient, dtype=np.float64)
        for node in self._in_scene:
            self.scene.remove_node(node)
        self._in_scene = []
        fixed = [L for L in lights if L.kind == "directional"][: len(self._lights)]
        for i, node in enumerate(self._lights):
            if i < len(fixed):
                L = fixed[i]
                node.light.color = np.asarray(L.color, dtype=np.float64)
                node.light.intensity = float(L.intensity)
                if self.shadows:
                    self.scene.add_node(node)
                    self._in_scene.append(node)
                self.scene.set_pose(node, _light_pose(L.direction))
            else:
                node.light.intensity = 0.0
        used = {kind: 0 for kind in LIGHT_KINDS}
        for L in lights:
            if L.kind == "directional" and any(L is f for f in fixed):
                continue
            pool = self._pool[L.kind]
            if used[L.kind] == len(pool):
                pool.append(self._light_node(L.kind, len(pool)))
            node = pool[used[L.kind]]
            used[L.kind] += 1
            node.light.color = np.asarray(L.color, dtype=np.float64)
            node.light.intensity = float(L.intensity)
            if L.kind == "spot":
                inner, outer = (np.radians(float(a)) for a in L.cone_deg)
                if not 0.0 <= inner < outer <= np.pi / 2:
                    raise PvbenchError(f"spot light cone {L.cone_deg}: expected 0 <= inner < outer <= 90 degrees")
                # pyrender checks each against the other's current value: inner to 0 first
                node.light.innerConeAngle = 0.0
                node.light.outerConeAngle = outer
                node.light.innerConeAngle = inner
            self.scene.add_node(node)
            self._in_scene.append(node)
            self.scene.set_pose(node, _light_pose(L.direction, L.position if L.kind != "directional" else None))

    def _light_node(self, kind: str, index: int):
        """A dark light node of ``kind``, not in the scene (its name orders it: :func:`_ordered_light_scene`)."""
        pr = self._pr
        make = {"point": pr.PointLight, "spot": pr.SpotLight, "directional": pr.DirectionalLight}[kind]
        return pr.Node(name=f"light-{kind}-{index:02d}", light=make(color=np.ones(3), intensity=0.0), matrix=np.eye(4))

    def material(self, key: str) -> tuple[float, float]:
        """``(metallic, roughness)`` of node ``key``'s (first) material now."""
        mat = self._nodes[key].mesh.primitives[0].material
        return float(mat.metallicFactor), float(mat.roughnessFactor)

    def set_material(self, key: str, metallic: float, roughness: float) -> None:
        """Metallic and roughness factors of node ``key``'s materials (until :meth:`reset_materials`)."""
        prims = self._nodes[key].mesh.primitives
        if key not in self._default_material:
            self._default_material[key] = [(p.material.metallicFactor, p.material.roughnessFactor) for p in prims]
        for p in prims:
            p.material.metallicFactor, p.material.roughnessFactor = float(metallic), float(roughness)

    def reset_materials(self) -> None:
        """Every material changed by :meth:`set_material` back to its own factors."""
        for key, values in self._default_material.items():
            for p, (m, r) in zip(self._nodes[key].mesh.primitives, values):
                p.material.metallicFactor, p.material.roughnessFactor = m, r
        self._default_material = {}

    # --- passes ----------------------------------------------------------------

    def render(self, keys: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """Colour (H, W, 4) uint8 RGBA and depth (H, W) float32 metres (0 = nothing) of ``keys``.

        Depth is always centre-sampled; colour is antialiased when the engine is.
        """
        self._show_only(keys)
        F = self._pr.RenderFlags
        flags = F.RGBA
        if self.shadows:
            flags |= F.SHADOWS_DIRECTIONAL | F.SHADOWS_SPOT
            self._inner._pvbench_shadow_box = self._shadow_box(keys)
        try:
            if not self.antialias:
                return self.renderer.render(self.scene, flags=flags)
            self._inner._pvbench_multisample = True
            try:
                color, _ = self.renderer.render(self.scene, flags=flags)
            finally:
                self._inner._pvbench_multisample = False
        finally:
            self._inner._pvbench_shadow_box = None
        return color, self.renderer.render(self.scene, flags=F.DEPTH_ONLY)

    def posed_corners(self, keys) -> np.ndarray:
        """The corners (8 per key, 3) of the posed bounding boxes of the placed ``keys``, OpenCV camera
        frame, metres."""
        pts = [(scale * self._corners[k]) @ T[:3, :3].T + T[:3, 3] for k, (T, scale) in self._placed.items()
               if k in set(keys)]
        return np.concatenate(pts) if pts else np.zeros((0, 3))

    def _shadow_box(self, keys) -> tuple[np.ndarray, float] | None:
        """Centre (GL camera frame) and radius of a sphere around the posed boxes of ``keys``."""
        P = self.posed_corners([k for k in keys if k not in self.shadow_receivers])
        if not len(P):
            return None
        if self.shadow_points is not None:
            P = np.concatenate([P, self.shadow_points])
        P = P * np.array([1.0, -1.0, -1.0])  # OpenCV -> GL camera axes
        lo, hi = P.min(axis=0), P.max(axis=0)
        radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-3)
        if set(keys) & self.shadow_receivers:  # room for the shadows cast onto a receiver around the casters
            radius *= 1.5
        return 0.5 * (lo + hi), radius

    def render_depth(self, keys: list[str], region: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """Depth only (H, W) float32 metres of ``keys`` alone.

        ``region``: ``(x0, y0, x1, y1)`` (top-down rows, ends exclusive), the only pixels wanted
        (when the engine confines its passes, :attr:`scissor`); zero elsewhere. Default: the
        shown models' screen box.
        """
        self._show_only(keys)
        if region is not None and self.scissor:
            self._inner._pvbench_region = tuple(int(v) for v in region)
        return self.renderer.render(self.scene, flags=self._pr.RenderFlags.DEPTH_ONLY)

    def render_mask(self, keys: list[str]) -> np.ndarray:
        """The (H, W) bool silhouette of ``keys`` alone: a depth-only pass without linearising depth.

        Exactly ``render_depth(keys) > 0``, cheaper.
        """
        self._show_only(keys)
        self._inner._pvbench_mask_only = True
        try:
            out = self.renderer.render(self.scene, flags=self._pr.RenderFlags.DEPTH_ONLY)
        finally:
            self._inner._pvbench_mask_only = False
        # OSMesa (no framebuffer objects) reads depth through pyrender's own path
        return out if out.dtype == np.bool_ else out > 0

    def _show_only(self, keys: list[str]) -> None:
        wanted = set(keys)
        for key, node in self._nodes.items():
            node.mesh.is_visible = key in wanted
        self._inner._pvbench_region = self.screen_box(wanted) if self.scissor else None

    #: Pixels added around a screen box (multisample positions, rounding).
    BOX_MARGIN = 2

    def screen_box(self, keys) -> tuple[int, int, int, int] | None:
        """``(x0, y0, x1, y1)`` (top-down rows, ends exclusive) holding every pixel ``keys`` can cover.

        The projection of each posed 3D bounding box (a convex hull of the
        projected corners when every corner lies in front of the camera),
        widened by :attr:`BOX_MARGIN` and clipped to the image; None (the full
        frame) when a corner is not in front of the near plane or a key was
        never placed.
        """
        W, H = self.camera.width, self.camera.height
        cam = self._cam_node.camera
        big = 1 << 30
        x0, y0, x1, y1 = big, big, -big, -big
        for key in keys:
            if key not in self._placed:
                return None
            T, scale = self._placed[key]
            P = (scale * self._corners[key]) @ T[:3, :3].T + T[:3, 3]
            z = P[:, 2]
            if (z <= 2.0 * cam.znear).any():
                return None
            u = cam.fx * P[:, 0] / z + cam.cx
            v = cam.fy * P[:, 1] / z + cam.cy
            x0, x1 = min(x0, int(np.floor(u.min()))), max(x1, int(np.ceil(u.max())) + 1)
            y0, y1 = min(y0, int(np.floor(v.min()))), max(y1, int(np.ceil(v.max())) + 1)
        m = self.BOX_MARGIN
        x0, y0, x1, y1 = max(0, x0 - m), max(0, y0 - m), min(W, x1 + m), min(H, y1 + m)
        if x1 <= x0 or y1 <= y0:
            return (0, 0, 0, 0)  # nothing in view
        return (x0, y0, x1, y1)

    def close(self) -> None:
        """Release the GL context (idempotent; best effort at interpreter exit)."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        try:
            self.renderer.delete()
        except Exception:  # the display may already be gone at exit
            pass
        if self._shader_dir is not None:
            shutil.rmtree(self._shader_dir, ignore_errors=True)


def _delete_egl_context(platform) -> None:
    """pyrender's EGL ``delete_context`` without its ``eglTerminate``.

    Every EGL context of a process is made on the same device display (each
    engine's, MuJoCo's), and ``eglTerminate`` ends the display for all of
    them: after one engine's ``close()`` the next pass of another fails with
    ``EGL_BAD_DISPLAY``. So only this engine's context is destroyed; the
    display lives until the process exits, as MuJoCo keeps its own.
    """
    from OpenGL import EGL

    if platform._egl_display is not None and platform._egl_context is not None:
        if EGL.eglGetCurrentContext() == platform._egl_context:
            EGL.eglMakeCurrent(platform._egl_display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)
        EGL.eglDestroyContext(platform._egl_display, platform._egl_context)
    platform._egl_context = None
    platform._egl_display = None


def _ordered_light_scene(pyrender, **kwargs):
    """A ``pyrender.Scene`` whose ``light_nodes`` come in the order of their names.

    pyrender's are a union of sets, iterated in the order of the nodes' memory
    addresses; that order numbers the shader's lights, and the shader sums their
    light in it. So the same lights could give a pixel one level more or less
    in one renderer than in another (a worker's, a resumed run's), and an
    image's bytes depended on the process that rendered it.
    """

    class OrderedLightScene(pyrender.Scene):
        @property
        def light_nodes(self):
            return sorted(super().light_nodes, key=lambda n: n.name or "")

    return OrderedLightScene(**kwargs)


def _configure_viewport(self, flags) -> None:
    """Replaces ``Renderer._configure_forward_pass_viewport``: single-sample unless asked."""
    from OpenGL import GL
    from pyrender.constants import RenderFlags

    if not flags & RenderFlags.OFFSCREEN:  # OSMesa: no framebuffer objects, the default buffer
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, 0)
        fb = None
    else:
        self._configure_main_framebuffer()
        fb = self._main_fb_ms if self._pvbench_multisample else self._main_fb
    if fb is not None:
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, fb)
    GL.glViewport(0, 0, self.viewport_width, self.viewport_height)
    box = self._pvbench_region if fb is not None else None  # OSMesa reads the full frame itself
    if box is None:
        GL.glDisable(GL.GL_SCISSOR_TEST)
    else:
        x0, y0, x1, y1 = box
        GL.glEnable(GL.GL_SCISSOR_TEST)
        GL.glScissor(x0, self.viewport_height - y1, x1 - x0, y1 - y0)  # GL rows count bottom-up
    GL.glEnable(GL.GL_DEPTH_TEST)
    GL.glDepthMask(GL.GL_TRUE)
    GL.glDepthFunc(GL.GL_LESS)
    GL.glDepthRange(0.0, 1.0)


def _read_framebuffer(self, scene, flags):
    """Replaces ``Renderer._read_main_framebuffer``: ``depth`` or ``(color, depth)``.

    Single-sample passes are read directly; a multisampled (colour) pass is
    resolved with a linear blit and returns ``(color, None)``. Only the pass's
    screen box is resolved and read; the rest of each returned image is empty.
    """
    from OpenGL import GL
    from pyrender.constants import RenderFlags

    width, height = self._main_fb_dims[0], self._main_fb_dims[1]
    fmt, channels = (GL.GL_RGBA, 4) if flags & RenderFlags.RGBA else (GL.GL_RGB, 3)
    x0, y0, x1, y1 = self._pvbench_region or (0, 0, width, height)
    w, h = x1 - x0, y1 - y0
    gy = height - y1  # the box's first GL row (bottom-up)
    box = (slice(y0, y1), slice(x0, x1))
    mask_only = getattr(self, "_pvbench_mask_only", False)

    def read(kind, gl_type, dtype, ch):
        if w == 0 or h == 0:
            return np.zeros((0, 0) + ((ch,) if ch else ()), dtype)
        buf = GL.glReadPixels(x0, gy, w, h, kind, gl_type)
        a = np.frombuffer(buf, dtype=dtype).reshape((h, w, ch) if ch else (h, w))
        return a[::-1]

    def color_image():
        out = np.zeros((height, width, channels), np.uint8)
        out[box] = read(fmt, GL.GL_UNSIGNED_BYTE, np.uint8, channels)
        return out

    if self._pvbench_multisample:
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb_ms)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._main_fb)
        if w and h:
            GL.glBlitFramebuffer(x0, gy, x1, gy + h, x0, gy, x1, gy + h, GL.GL_COLOR_BUFFER_BIT, GL.GL_LINEAR)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb)
        return color_image(), None
    GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb)
    raw = read(GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT, np.float32, 0)
    if mask_only:
        mask = np.zeros((height, width), bool)
        mask[box] = raw < np.float32(1.0)
        return mask
    cam = scene.main_camera_node.camera
    depth = np.zeros((height, width), np.float32)
    depth[box] = _linear_depth(raw, np.float32(cam.znear), np.float32(cam.zfar))
    if flags & RenderFlags.DEPTH_ONLY:
        return depth
    return color_image(), depth


def _linear_depth(raw: np.ndarray, n: np.float32, f: np.float32) -> np.ndarray:
    """Window depth in [0, 1] (1 = nothing) -> metres (0 = nothing), float32.

    The perspective formula is evaluated only in the bounding box of the
    covered pixels (objects take a few percent of an image), with the same
    float32 operations at each pixel as a whole-image expression, so the values
    are the same.
    """
    fg = raw < np.float32(1.0)
    depth = np.zeros(raw.shape, np.float32)
    rows = np.flatnonzero(fg.any(axis=1))
    if rows.size == 0:
        return depth
    cols = np.flatnonzero(fg.any(axis=0))
    box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
    sub = raw[box]
    ndc = sub * np.float32(2.0) - np.float32(1.0)
    depth[box] = np.where(fg[box], (np.float32(2.0) * n * f) / (f + n - ndc * (f - n)), np.float32(0.0))
    return depth


def _stable_osmesa_context_ids() -> None:
    """Make PyOpenGL's ``contextdata.getContext`` return the context's address on OSMesa.

    On OSMesa it returns a new pointer object on every call. pyrender keys its
    shader-program cache on it, so every render compiled and kept a new shader
    program (about 3.4 MB per 640x480 render, and most of OSMesa's slowness).
    The address is stable.
    """
    import OpenGL.contextdata as contextdata

    if getattr(contextdata.getContext, "_pvbench_stable", False):
        return
    original = contextdata.getContext

    def get_context(context=None):
        ctx = original(context)
        try:
            return ctypes.cast(ctx, ctypes.c_void_p).value or ctx
        except (TypeError, ctypes.ArgumentError):
            return ctx

    get_context._pvbench_stable = True
    contextdata.getContext = get_context


def _at_z1() -> np.ndarray:
    """GL pose of a model placed 1 m in front of the camera."""
    T = np.eye(4)
    T[2, 3] = 1.0
    return opencv_to_opengl_pose(T)


def _bilinear_shadow_shaders(source: str) -> str:
    """A temporary copy of pyrender's shader folder ``source`` whose mesh shader filters each shadow
    map with one bilinear 2x2 lookup (:data:`SHADOW_FILTER`); returns its path."""
    frag = os.path.join(source, "mesh.frag")
    with open(frag) as f:
        text = f.read()
    if text.count(_PCF_CALL) != 1:
        raise PvbenchError(f"{frag}: expected pyrender's shadow filter call {_PCF_CALL!r} once; this pyrender "
                           "is not the pinned one (pyproject.toml), whose shader pvbench patches")
    out = tempfile.mkdtemp(prefix="pvbench-shaders-")
    try:
        for name in os.listdir(source):
            if os.path.isfile(os.path.join(source, name)):
                shutil.copyfile(os.path.join(source, name), os.path.join(out, name))
        with open(os.path.join(out, "mesh.frag"), "w") as f:
            f.write(text.replace(_PCF_CALL, _BILINEAR_CALL))
    except OSError:
        shutil.rmtree(out, ignore_errors=True)
        raise
    return out


def _configure_shadow_viewport(self, light, flags) -> None:
    """Replaces ``Renderer._configure_shadow_mapping_viewport``: the scissor rectangle of the previous
    forward pass would otherwise confine the shadow map's clear to it."""
    from OpenGL import GL

    GL.glDisable(GL.GL_SCISSOR_TEST)
    type(self)._configure_shadow_mapping_viewport(self, light, flags)


def _light_cam_matrices(self, scene, light_node, flags):
    """Replaces ``Renderer._get_light_cam_matrices``: shadow cameras fitted to the shown models.

    pyrender fits them to the bounds of every mesh node, hidden ones included,
    which here spread over metres; a directional light's orthographic camera
    then spends its texels on empty space. Fitted to a sphere around the shown
    models' boxes (``_pvbench_shadow_box``), a texel of a 1024x1024 map
    (:data:`SHADOW_MAP_SIZE`) is about 0.2-1 mm, finer than an image pixel at
    the scenes' distances (1-2 mm at 0.5-1 m).
    """
    from pyrender import DirectionalLight, OrthographicCamera, PerspectiveCamera

    box = self._pvbench_shadow_box
    if box is None:
        return type(self)._get_light_cam_matrices(self, scene, light_node, flags)
    centre, radius = box
    light = light_node.light
    pose = scene.get_pose(light_node).copy()
    if isinstance(light, DirectionalLight):
        pose[:3, 3] = centre + pose[:3, 2] * 2.0 * radius  # the light shines along its -z
        camera = OrthographicCamera(xmag=radius, ymag=radius, znear=0.5 * radius, zfar=3.5 * radius)
    else:
        dist = float(np.linalg.norm(centre - pose[:3, 3]))
        camera = PerspectiveCamera(yfov=float(np.clip(2 * light.outerConeAngle + np.pi / 16.0, 0.0, np.pi)),
                                   aspectRatio=1.0, znear=max(0.01, 0.9 * (dist - radius)),
                                   zfar=1.1 * (dist + radius) + 0.01)
    return np.linalg.inv(pose), camera.get_projection_matrix()


def _light_pose(direction: np.ndarray, position: np.ndarray | None = None) -> np.ndarray:
    """GL pose of a light shining along ``direction``, at ``position`` (OpenCV camera frame)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    d_gl = d * np.array([1.0, -1.0, -1.0])  # OpenCV -> GL camera axes
    z = -d_gl  # pyrender lights shine along their -z axis
    up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2] = x, y, z
    if position is not None:
        M[:3, 3] = np.asarray(position, dtype=np.float64) * np.array([1.0, -1.0, -1.0])
    return M
