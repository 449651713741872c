"""MuJoCo offscreen passes with an exact pinhole K: colour, and segmentation with depth.

One GL context (MuJoCo's EGL or OSMesa wrapper, as the process's backend
says: :func:`gl_platform`) and one ``MjrContext`` per process; the passes
call ``mjv_updateScene`` / ``mjr_render`` / ``mjr_readPixels`` directly, so
that one segmentation pass yields both the per-pixel geom ids and the depth,
and a window of the image can be rendered alone.

Intrinsics: a MuJoCo camera has a vertical field of view and a frustum
centred on its axis, so ``fy = H / (2 tan(fovy / 2))``, ``fx = fy`` and the
principal point at the image centre, ``((W - 1) / 2, (H - 1) / 2)`` in OpenCV
coordinates (GL puts pixel centres at half-integers; measured: MuJoCo samples
pixel centres). The robot's camera gets ``fovy = 2 atan(H / (2 fy))`` from the
dataset's K; to honour the rest of any K (LINEMOD's by default has
``fx != fy`` and an off-centre principal point, and robot- and object-scene
datasets should share it), every pass overwrites the frustum of the scene's
camera after ``mjv_updateScene``: with near plane ``n``, ``left = -(cx + ox + 0.5) n / fx``,
``right = (W - cx - ox - 0.5) n / fx``, ``bottom = -(H - cy - oy - 0.5) n / fy``,
``top = (cy + oy + 0.5) n / fy``. ``(ox, oy)`` is where the GL implementation
samples a pixel, measured once (:meth:`MjEngine.calibrate`, a binary search on
the edges of a camera-aligned quad in segmentation passes, to 1/256 px, as
:class:`pvbench.render.engine.Engine` does for pyrender); on Mesa llvmpipe it is
about 0, i.e. MuJoCo samples pixel centres. Masks and depth then agree with
:func:`~pvbench.geometry.camera.project_points` (tested against the CPU
rasteriser, IoU >= 0.98).

All passes are single-sampled (the world is built with ``offsamples = 0``;
the robot scene softens the colour pass's outlines itself, since 4x
multisampling costs 2.5 times the colour pass on llvmpipe). Depth is
MuJoCo's reversed-Z float depth, converted to metres along the camera axis
(z of the OpenCV camera frame); background is 0.
"""

from __future__ import annotations

import numpy as np

from pvbench.render.calibration import sampling_offset
from pvbench.geometry.camera import Camera


class MjEngine:
    """Renders a compiled model's camera ``cam_id`` at ``camera``'s size and intrinsics."""

    def __init__(self, model, camera: Camera, cam_id: int, max_geom: int = 2000):
        import mujoco

        self._mj = mujoco
        self.model = model
        self.camera = camera
        W, H = camera.width, camera.height
        if W > model.vis.global_.offwidth or H > model.vis.global_.offheight:
            raise ValueError(f"{W}x{H} exceeds the model's offscreen buffer")
        self.platform = gl_platform()
        _one_raster_thread_per_worker()
        self._create_context()
        self.scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self.rect = mujoco.MjrRect(0, 0, W, H)
        self.vopt = mujoco.MjvOption()
        self.vopt.sitegroup[:] = 0
        self.vopt.jointgroup[:] = 0
        self.vopt.tendongroup[:] = 0
        self.vopt.actuatorgroup[:] = 0
        self.vopt.flexgroup[:] = 0
        self.vopt.skingroup[:] = 0
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.cam.fixedcamid = int(cam_id)
        self.pixel_offset = (0.0, 0.0)
        self._rgb = np.empty((H, W, 3), np.uint8)
        self._depth = np.empty((H, W), np.float32)
        self._closed = False
        extent = float(model.stat.extent)
        self.znear = float(model.vis.map.znear) * extent
        self.zfar = float(model.vis.map.zfar) * extent

    # --- passes ----------------------------------------------------------------------------

    def _create_context(self) -> None:
        mj = self._mj
        if self.platform == "egl":
            _reinitialize_egl_display()
        self._gl = _gl_context_class(self.platform)(self.camera.width, self.camera.height)
        self._gl.make_current()
        self.ctx = mj.MjrContext(self.model, mj.mjtFontScale.mjFONTSCALE_150.value)
        mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN.value, self.ctx)
        self.ctx.readDepthMap = mj.mjtDepthMap.mjDEPTH_ZEROFAR

    def _make_current(self) -> None:
        """Make the context current; rebuild it if the EGL display was terminated under it.

        pyrender's ``delete()`` calls ``eglTerminate`` on the device display, which
        MuJoCo's contexts share in the same process. pvbench's own engines leave
        the display alone (:func:`pvbench.render.engine._delete_egl_context`); a
        pyrender renderer of another library in the process may not.
        """
        try:
            self._gl.make_current()
        except Exception:
            if self.platform != "egl":
                raise
            self._gl._context = None  # gone with the display: nothing to destroy
            self._create_context()

    def _update(self, data, groups, roi=None) -> None:
        mj = self._mj
        for g in range(6):
            self.vopt.geomgroup[g] = 1 if g in groups else 0
        mj.mjv_updateScene(self.model, data, self.vopt, None, self.cam, mj.mjtCatBit.mjCAT_ALL.value, self.scene)
        self._set_frustum(roi)

    def _set_frustum(self, roi=None) -> None:
        """Impose K on the scene's camera; ``roi`` (x0, y0, w, h) renders that window of the image only."""
        c, (ox, oy) = self.camera, self.pixel_offset
        if roi is None:
            x0, y0, W, H = 0, 0, c.width, c.height
        else:
            x0, y0, W, H = roi
        cx, cy = c.cx - x0, c.cy - y0
        for i in range(2):
            cam = self.scene.camera[i]
            n = float(cam.frustum_near)
            left = -(cx + ox + 0.5) * n / c.fx
            right = (W - cx - ox - 0.5) * n / c.fx
            bottom = -(H - cy - oy - 0.5) * n / c.fy
            top = (cy + oy + 0.5) * n / c.fy
            cam.frustum_center = 0.5 * (left + right)
            cam.frustum_width = 0.5 * (right - left)
            cam.frustum_bottom = bottom
            cam.frustum_top = top

    def color(self, data, groups, flags: dict | None = None) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the geoms in ``groups`` (antialiased)."""
        mj = self._mj
        self._make_current()
        self._update(data, groups)
        saved = self.scene.flags.copy()
        for k, v in (flags or {}).items():
            self.scene.flags[k] = v
        try:
            mj.mjr_render(self.rect, self.scene, self.ctx)
            mj.mjr_readPixels(self._rgb, None, self.rect, self.ctx)
        finally:
            np.copyto(self.scene.flags, saved)
        return np.ascontiguousarray(self._rgb[::-1])

    def segment(self, data, groups, geom_owner: np.ndarray, depth: bool = True, roi=None):
        """Owner index per pixel (H, W) int32 (-1: none) and depth (H, W) float32 metres (0: none).

        Args:
            data: the model's data (kinematics up to date).
            groups: geom groups to draw.
            geom_owner: (ngeom,) maps a geom id to its owner (a prop index, or -1).
            depth: also read the depth (about 10 ms at 640x480 on llvmpipe); else None.
            roi: ``(x0, y0, w, h)``: render only that window (the rest of the
                returned image is -1); much cheaper for silhouettes.
        """
        mj = self._mj
        W, H = self.camera.width, self.camera.height
        x0, y0, w, h = (0, 0, W, H) if roi is None else (int(v) for v in roi)
        self._make_current()
        self._update(data, groups, None if roi is None else (x0, y0, w, h))
        rect = self.rect if roi is None else mj.MjrRect(0, 0, w, h)
        rgb = self._rgb if roi is None else np.empty((h, w, 3), np.uint8)
        dep = (self._depth if roi is None else np.empty((h, w), np.float32)) if depth else None
        saved = self.scene.flags.copy()
        self.scene.flags[mj.mjtRndFlag.mjRND_SEGMENT] = True
        self.scene.flags[mj.mjtRndFlag.mjRND_IDCOLOR] = True
        try:
            mj.mjr_render(rect, self.scene, self.ctx)
            mj.mjr_readPixels(rgb, dep, rect, self.ctx)
        finally:
            np.copyto(self.scene.flags, saved)
        ngeom = int(self.scene.ngeom)
        lut = np.full(max(ngeom + 2, 256), -1, np.int32)
        geom_type = int(mj.mjtObj.mjOBJ_GEOM)
        for g in self.scene.geoms[:ngeom]:
            if g.segid >= 0 and g.objtype == geom_type and 0 <= g.objid < len(geom_owner):
                lut[g.segid + 1] = geom_owner[g.objid]
        img = rgb[::-1]
        if ngeom + 1 < 256:  # segment ids fit in the red channel
            owner_w = lut[img[..., 0]]
        else:
            segid = img[..., 0].astype(np.int32) | (img[..., 1].astype(np.int32) << 8) | (img[..., 2].astype(np.int32) << 16)
            owner_w = lut[np.minimum(segid, len(lut) - 1)]
        depth_w = self._linear_depth(dep[::-1]) if depth else None
        if roi is None:
            return owner_w, depth_w
        owner = np.full((H, W), -1, np.int32)
        owner[y0 : y0 + h, x0 : x0 + w] = owner_w
        depth_full = None
        if depth:
            depth_full = np.zeros((H, W), np.float32)
            depth_full[y0 : y0 + h, x0 : x0 + w] = depth_w
        return owner, depth_full

    def _linear_depth(self, raw: np.ndarray) -> np.ndarray:
        """MuJoCo's reversed-Z depth buffer (ZEROFAR) -> metres; 0 where nothing was drawn.

        ``z = (f n / (f - n)) / (raw + n / (f - n))`` (raw = 1 at the near plane, 0 at the far one).
        """
        f, n = float(self.zfar), float(self.znear)
        a, b = f * n / (f - n), n / (f - n)
        z = np.float32(a) / (raw + np.float32(b))
        z[(raw <= 0) | (z >= np.float32(0.999 * f))] = 0.0
        return z

    # --- calibration -------------------------------------------------------------------------

    def calibrate(self, data, place_quad, owner_index: int, geom_owner: np.ndarray, group: int,
                  steps: int = 8) -> tuple[float, float]:
        """Measure where GL samples pixels (OpenCV coordinates) and correct the frustum by it.

        Args:
            data: the model's data.
            place_quad: ``place_quad(centre, half)`` poses the calibration quad, a
                square of half-side ``half`` (m) parallel to the image plane, with its
                centre at ``centre`` (3,) in the OpenCV camera frame, and updates the
                kinematics.
            owner_index: the quad's owner index in ``geom_owner``.
            group: the quad's geom group.

        Returns:
            ``(ox, oy)``; also stored in :attr:`pixel_offset`.
        """
        cam = self.camera
        self.pixel_offset = (0.0, 0.0)
        u0, v0 = float(cam.width // 2 - 10), float(cam.height // 2 - 10)
        size = 20.0

        def first(du: float, dv: float) -> tuple[int, int]:
            # the quad's top-left corner at pixel (u0 + du, v0 + dv), 1 m in front
            x0, y0 = (u0 + du - cam.cx) / cam.fx, (v0 + dv - cam.cy) / cam.fy
            half = 0.5 * size / cam.fx
            place_quad(np.array([x0 + half, y0 + half, 1.0]), half)
            owner, _ = self.segment(data, {group}, geom_owner, depth=False)
            ys, xs = np.nonzero(owner == owner_index)
            return int(xs.min()), int(ys.min())

        self.pixel_offset = sampling_offset(first, (u0, v0), steps)
        return self.pixel_offset

    def gl_info(self) -> dict:
        from OpenGL import GL

        self._make_current()

        def s(x):
            v = GL.glGetString(x)
            return v.decode() if v else None

        return {"gl_vendor": s(GL.GL_VENDOR), "gl_renderer": s(GL.GL_RENDERER), "gl_version": s(GL.GL_VERSION)}

    def close(self) -> None:
        """Free the MuJoCo and GL contexts (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._make_current()
            self.ctx.free()
            self._gl.free()
        except Exception:  # the display may already be gone at exit
            self._gl._context = None


def _one_raster_thread_per_worker() -> None:
    """In a render worker process, give Mesa's llvmpipe one rasteriser thread (``LP_NUM_THREADS=1``).

    A frame of the robot scene is many small passes, each waiting for the
    rasteriser; N workers with llvmpipe's default N threads each then contend
    for N cores. With one thread per worker, 2 workers measured 8.9 and 11.2
    labelled frames/s (surface, underwater) against 5.2 and 5.6 with the
    default, on this 2-core machine. A value the user set is kept; GPU drivers
    ignore it; the single-process path keeps llvmpipe's threads.
    """
    import multiprocessing
    import os

    if multiprocessing.parent_process() is not None:
        os.environ.setdefault("LP_NUM_THREADS", "1")


def _reinitialize_egl_display() -> None:
    """Initialise MuJoCo's EGL display again if it is set (harmless when it is live, needed after an
    ``eglTerminate`` by another library in the process)."""
    import mujoco.egl as mj_egl

    if mj_egl.EGL_DISPLAY is not None:
        mj_egl.EGL.eglInitialize(mj_egl.EGL_DISPLAY, None, None)


def gl_platform() -> str:
    """The GL platform of this process: ``PYOPENGL_PLATFORM`` (set by :func:`pvbench.render.backends.activate`), else EGL.

    MuJoCo's own choice (``MUJOCO_GL``, read once when ``mujoco`` is first
    imported) is bypassed so that a process that imported MuJoCo for physics
    first still renders on the backend pvbench selected.
    """
    import os

    return (os.environ.get("PYOPENGL_PLATFORM") or os.environ.get("MUJOCO_GL") or "egl").lower()


def _gl_context_class(platform: str):
    if platform == "egl":
        from mujoco.egl import GLContext
    elif platform == "osmesa":
        from mujoco.osmesa import GLContext
    else:
        raise ValueError(f"the robot scene renders with EGL or OSMesa, not '{platform}'")
    return GLContext
