"""The object scene: targets on a background, hidden by occluders to a requested fraction.

Per image (all draws from the image's own generator):

1. targets (every object, or one per image) get poses: a view from the upper
   hemisphere or the whole sphere, an in-plane rotation, a distance, and an
   image position such that their projected 3D boxes lie inside the image and
   do not overlap each other (so each target's occlusion is set by its own
   occluders alone);
2. a depth-only pass per target gives its full (amodal) mask;
3. for each target, 1 to 2 occluders (objects of the set that are not targets,
   textured primitives, or 2D cut-out patches) are placed one after the other
   in front of it so that together they hide the requested fraction
   (:mod:`pvbench.occluders.placement`): a 3D occluder's silhouette comes from
   a depth-only pass, is shifted in the image to cover the wanted pixel count
   without touching another target and moved in 3D accordingly; only when it
   ends up within ``CLEARANCE_PX`` of another target is it re-rendered and
   re-measured (perspective changes its shape slightly), otherwise the shifted
   silhouette stands for it; a patch is shifted the same way;
4. one colour + depth pass of the whole scene over a background (4x
   multisampled colour by default, or edges antialiased from depth,
   :mod:`pvbench.render.antialias`); a target's
   visible mask is where the scene's depth equals its own depth, minus the
   patches; the measured occlusion is ``1 - visible / full``.

An image whose targets do not all land within ``tolerance`` of their request
is drawn again (up to ``MAX_ATTEMPTS`` times, then an error), so no target is
silently kept with the wrong occlusion.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pvbench.dataset.labels import ImageLabel, Sample, TargetLabel
from pvbench.dataset.models import ModelSet
from pvbench.dataset.writer import gt_info
from pvbench.errors import PvbenchError
from pvbench.geometry.bbox import bbox_corners
from pvbench.geometry.camera import project_points
from pvbench.geometry.raster import rasterize_silhouette
from pvbench.geometry.rotations import random_view_rotation
from pvbench.geometry.transforms import make_transform
from pvbench.occluders.kinds import OCCLUDER_KINDS, Occluder3D, OccluderContext, Patch, primitive_meshes
from pvbench.occluders.placement import choose_shift, max_cover, paste_region, pixels_to_hide, share_goals
from pvbench.render.antialias import MODES as ANTIALIAS_MODES
from pvbench.render.antialias import antialias_edges
from pvbench.render.backgrounds import make_backgrounds, texture
from pvbench.render.config import SPLITS, RenderConfig
from pvbench.render.engine import Engine, Light

MAX_ATTEMPTS = 40
#: Placement aims this close to the requested occlusion (the acceptance tolerance is wider).
AIM = 0.015
DEPTH_EQ = 1e-4  # metres: "same surface" when comparing depths
#: An occluder moved to its chosen place is re-rendered (not predicted from the
#: shifted silhouette) when it comes this close to another target.
CLEARANCE_PX = 4


def shift_mask(mask: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """``mask`` moved by ``(dx, dy)`` pixels (x right, y down); what leaves the image is dropped."""
    out = np.zeros_like(mask)
    ri, ci, rp, cp = paste_region(mask, dx, dy, mask.shape)
    out[ri, ci] = mask[rp, cp]
    return out


def _grow(mask: np.ndarray, px: int) -> np.ndarray:
    """``mask`` dilated by a ``(2 px + 1)`` square."""
    if not mask.any():
        return mask
    return cv2.dilate(mask.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)) > 0


def image_seed(dataset_seed: int, split: str, index: int) -> int:
    """The per-image seed: from the dataset seed, the split and the image index."""
    ss = np.random.SeedSequence([int(dataset_seed), SPLITS[split], int(index)])
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def target_key(obj_id: int) -> str:
    return f"obj-{obj_id}"


@dataclass
class _Target:
    obj_id: int
    T: np.ndarray
    occ: float
    full: np.ndarray  # (H, W) bool
    depth: np.ndarray  # (H, W) float32, the target alone
    px_all: int
    visible: np.ndarray  # running visible mask while placing occluders


class ObjectScene:
    """Renders images of a :class:`RenderConfig` (one instance per process)."""

    def __init__(self, config: RenderConfig, models: ModelSet):
        if config.antialias not in ANTIALIAS_MODES:
            raise PvbenchError(f"antialias '{config.antialias}': expected one of {', '.join(ANTIALIAS_MODES)}")
        self.cfg = config
        self.models = models
        self.cam = config.camera
        self.target_ids = [models.id_of(n) for n in config.objects]
        self.engine = Engine(self.cam, antialias=config.antialias == "msaa")
        for obj_id in models.infos:
            self.engine.add_mesh(target_key(obj_id), models.mesh(obj_id))
        prim = {}
        for key, mesh in primitive_meshes():
            self.engine.add_mesh(key, mesh, color_factor=True)
            prim[key] = mesh.diameter
        self.primitive_keys = prim
        self.backgrounds = make_backgrounds(config.backgrounds)

    def gl_info(self) -> dict:
        return {**self.engine.gl_info(), "pixel_offset": list(self.engine.pixel_offset)}

    # --- one image ---------------------------------------------------------------

    def render(self, split: str, index: int) -> Sample:
        """Render image ``index`` of ``split`` (deterministic for the config)."""
        seed = image_seed(self.cfg.seed, split, index)
        rng = np.random.default_rng(seed)
        ids = [self.target_ids[index % len(self.target_ids)]] if self.cfg.one_per_image else list(self.target_ids)
        last = ""
        for _ in range(MAX_ATTEMPTS):
            result = self._attempt(rng, ids)
            if isinstance(result, str):
                last = result
                continue
            rgb, depth_raw, targets, masks, visibs = result
            scene_id, im_id = divmod(index, 1000)
            lab = ImageLabel(split, scene_id, im_id, self.cam, self.cfg.depth_scale, targets, "object", seed)
            return Sample(lab, rgb, depth_raw, masks, visibs)
        raise PvbenchError(
            f"image {index} of {split}: no placement reached the requested occlusion within "
            f"{self.cfg.tolerance} after {MAX_ATTEMPTS} draws ({last}); try a wider --occlusion range, "
            "smaller objects in view (a larger distance) or other --occluders"
        )

    def _attempt(self, rng: np.random.Generator, ids: list[int]):
        eng, cam = self.engine, self.cam
        W, H = cam.width, cam.height
        poses = self._place_targets(rng, ids)
        if poses is None:
            return "targets do not fit in the image without overlapping"
        targets = []
        for obj_id, T in zip(ids, poses):
            eng.place(target_key(obj_id), T)
            d = eng.render_depth([target_key(obj_id)])
            full = d > 0
            n_in = int(full.sum())
            if n_in < 30:
                return "a target is too small in the image"
            px_all = n_in + self._pixels_beyond_border(obj_id, T, full)
            targets.append(_Target(obj_id, T, self.cfg.occlusion.draw(rng), full, d, px_all, full.copy()))
        all_full = np.zeros((H, W), bool)
        for t in targets:
            all_full |= t.full
        shown = [target_key(t.obj_id) for t in targets]
        patches: list[tuple[Patch, int, int]] = []
        used_keys = set(shown)
        for t in targets:
            trunc = 1.0 - t.full.sum() / t.px_all
            if trunc > t.occ + AIM:
                return f"a target is truncated by the border beyond its occlusion ({trunc:.2f} > {t.occ:.2f})"
            if t.occ - trunc <= AIM:
                continue
            others = all_full & ~t.full
            for goal_frac in share_goals(rng, trunc, t.occ, self.cfg.occluders_per_target):
                need = pixels_to_hide(goal_frac, int(t.full.sum()), t.px_all, int(t.visible.sum()))
                if need <= 0:
                    continue
                placed = self._place_occluder(rng, t, need, others, used_keys, patches)
                if placed is None:
                    return "no occluder placement covered the wanted share"
                if isinstance(placed, str):
                    shown.append(placed)
                    used_keys.add(placed)
        # the final colour pass
        eng.set_lights(self._lights(rng), np.full(3, rng.uniform(0.15, 0.5)))
        color, depth = eng.render(shown)
        bg = self.backgrounds.draw(rng, W, H)
        rgb = np.where(depth[..., None] > 0, color[..., :3], bg)
        patch_mask = np.zeros((H, W), bool)
        depth_m = depth.astype(np.float64)
        for patch, x, y in patches:
            ri, ci, rp, cp = paste_region(patch.mask, x, y, (H, W))
            m = patch.mask[rp, cp]
            rgb[ri, ci][m] = patch.rgb[rp, cp][m]
            region = depth_m[ri, ci]
            region[m] = 0.0  # filled below with the patch plane's depth
            patch_mask[ri, ci] |= m
        out_targets, masks, visibs = [], [], []
        for t in targets:
            vis = t.full & (np.abs(depth - t.depth) <= DEPTH_EQ) & ~patch_mask
            occ = 1.0 - vis.sum() / t.px_all
            if abs(occ - t.occ) > self.cfg.tolerance:
                return f"measured occlusion {occ:.3f} vs requested {t.occ:.3f}"
            masks.append(t.full)
            visibs.append(vis)
            kp = project_points(cam.K, t.T, self.models.keypoints(t.obj_id))
            out_targets.append(TargetLabel(t.obj_id, t.T, keypoints_2d=kp, occlusion_requested=float(t.occ)))
        # patches are cardboard cut-outs just in front of the nearest target behind them
        if patches:
            z_patch = 0.9 * min(float(t.depth[t.full].min()) for t in targets)
            depth_m[patch_mask] = z_patch
        if self.cfg.antialias == "edges":
            rgb = antialias_edges(rgb, depth_m)
        depth_raw = self._depth_raw(depth_m)
        for lab, full, vis, t in zip(out_targets, masks, visibs, targets):
            info = gt_info(full, vis, depth_raw, t.px_all)
            lab.bbox_obj, lab.bbox_visib = info["bbox_obj"], info["bbox_visib"]
            lab.px_count_all, lab.px_count_valid = info["px_count_all"], info["px_count_valid"]
            lab.px_count_visib, lab.visib_fract = info["px_count_visib"], info["visib_fract"]
            lab.occlusion_measured = 1.0 - info["visib_fract"]
        return np.ascontiguousarray(rgb), depth_raw, out_targets, masks, visibs

    # --- pieces ------------------------------------------------------------------

    def _place_targets(self, rng: np.random.Generator, ids: list[int]) -> list[np.ndarray] | None:
        cam = self.cam
        boxes, poses = [], []
        for obj_id in ids:
            corners = bbox_corners(self.models.mesh(obj_id).vertices)
            for _ in range(50):
                R = random_view_rotation(rng, upper_hemisphere=self.cfg.views == "upper", max_inplane=np.radians(self.cfg.max_inplane_deg))
                z = rng.uniform(*self.cfg.distance)
                u, v = rng.uniform(0, cam.width), rng.uniform(0, cam.height)
                t = np.array([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z])
                T = make_transform(R, t)
                uv = project_points(cam.K, T, corners)
                x0, y0 = uv.min(axis=0)
                x1, y1 = uv.max(axis=0)
                if x0 < 1 or y0 < 1 or x1 > cam.width - 2 or y1 > cam.height - 2:
                    continue
                if any(x0 < b[2] and b[0] < x1 and y0 < b[3] and b[1] < y1 for b in boxes):
                    continue
                boxes.append((x0, y0, x1, y1))
                poses.append(T)
                break
            else:
                return None
        return poses

    def _pixels_beyond_border(self, obj_id: int, T: np.ndarray, full: np.ndarray) -> int:
        """Pixels of the projection outside the image (0 unless the mask touches the border)."""
        if not (full[0].any() or full[-1].any() or full[:, 0].any() or full[:, -1].any()):
            return 0
        mesh = self.models.mesh(obj_id)
        W, H = self.cam.width, self.cam.height
        pad = max(W, H)
        sil = rasterize_silhouette(self.cam.K, T, mesh.vertices, mesh.faces, W, H, pad=pad)
        return int(sil.sum() - sil[pad : pad + H, pad : pad + W].sum())

    def _context(self, used: set[str]) -> OccluderContext:
        objs = {
            target_key(i): self.models.mesh(i).diameter
            for i in self.models.infos
            if i not in self.target_ids and target_key(i) not in used
        }
        prims = {k: d for k, d in self.primitive_keys.items() if k not in used}
        return OccluderContext(objs, prims, texture)

    def _place_occluder(self, rng, t: _Target, need: int, others: np.ndarray, used: set[str], patches: list):
        """Hide ``need`` more pixels of target ``t``; returns the node key, "patch", or None."""
        kinds = list(self.cfg.occluder_kinds)
        tol = max(1, int(AIM * t.px_all))
        import cv2

        mom = cv2.moments(t.visible.astype(np.uint8), binaryImage=True)
        cu, cv = mom["m10"] / mom["m00"], mom["m01"] / mom["m00"]
        _, _, bw, bh = cv2.boundingRect(t.visible.astype(np.uint8))
        extent = float(max(bw, bh))
        for attempt in range(6):
            kind = OCCLUDER_KINDS.get(kinds[int(rng.integers(len(kinds)))])
            ctx = self._context(used)
            grow = 1.35**attempt * max(1.0, np.sqrt(need / max(1, t.visible.sum()) / 0.4))
            if kind.is_3d:
                occ = kind.make(rng, ctx)
                if occ is None:
                    continue
                key = self._place_3d(rng, t, occ, need, tol, others, cu, cv, grow)
                if key is not None:
                    return key
            else:
                size = extent * rng.uniform(0.5, 1.0) * grow
                aspect = rng.uniform(0.5, 2.0)
                patch = kind.make(rng, ctx, size * np.sqrt(aspect), size / np.sqrt(aspect))
                if self._place_patch(rng, t, patch, need, tol, others, cu, cv, patches):
                    return "patch"
        return None

    def _place_3d(self, rng, t: _Target, occ: Occluder3D, need, tol, others, cu, cv, grow) -> str | None:
        eng, cam = self.engine, self.cam
        z_near = float(t.depth[t.full].min())
        d_target = self.models.mesh(t.obj_id).diameter
        z_o = rng.uniform(0.45, 0.8) * z_near
        ratio = rng.uniform(0.6, 1.1) * grow
        radius = 0.5 * ratio * d_target * z_o / t.T[2, 3]
        if z_o + radius > z_near - 0.01:  # must lie wholly in front of the target
            radius = z_near - 0.01 - z_o
        if radius <= 0.005 or z_o - radius < 0.05:
            return None
        scale = 2 * radius / occ.diameter
        # provisional position: on the ray through the target's visible centroid
        centre = np.array([(cu - cam.cx) * z_o / cam.fx, (cv - cam.cy) * z_o / cam.fy, z_o])
        if occ.tint is not None:
            eng.set_tint(occ.key, occ.tint)
        T = make_transform(occ.R, centre)
        for _ in range(2):  # place, then re-measure once with the true silhouette
            eng.place(occ.key, T, scale)
            sil = eng.render_mask([occ.key])
            covered = int((sil & t.visible).sum())
            if abs(covered - need) <= tol and not (sil & others).any():
                t.visible &= ~sil
                return occ.key
            p = choose_shift(rng, t.visible, sil, need, tol, others, max_shift=None)
            if p is None:
                return None
            T = T.copy()
            T[0, 3] += p.dx * T[2, 3] / cam.fx
            T[1, 3] += p.dy * T[2, 3] / cam.fy
            moved = shift_mask(sil, p.dx, p.dy)
            if not others.any() or not (_grow(moved, CLEARANCE_PX) & others).any():
                # Far from every other target, the shifted silhouette stands in for a
                # re-render: a shift parallel to the image plane moves the silhouette
                # almost rigidly (by a pixel or two at its near and far ends), well
                # inside the gap between AIM and the acceptance tolerance; the final
                # pass measures the real occlusion of every target anyway.
                eng.place(occ.key, T, scale)
                t.visible &= ~moved
                return occ.key
        eng.place(occ.key, T, scale)
        sil = eng.render_mask([occ.key])
        covered = int((sil & t.visible).sum())
        if abs(covered - need) <= 2 * tol and not (sil & others).any():
            t.visible &= ~sil
            return occ.key
        eng.hide_all()
        return None

    def _place_patch(self, rng, t: _Target, patch: Patch, need, tol, others, cu, cv, patches) -> bool:
        H, W = t.full.shape
        h, w = patch.mask.shape
        x, y = int(round(cu - w / 2)), int(round(cv - h / 2))
        sil = np.zeros((H, W), bool)
        ri, ci, rp, cp = paste_region(patch.mask, x, y, (H, W))
        sil[ri, ci] = patch.mask[rp, cp]
        if sil.sum() < patch.mask.sum():  # keep the provisional patch wholly in the image
            return False
        if max_cover(t.visible, sil) < need - tol:
            return False
        p = choose_shift(rng, t.visible, sil, need, tol, others, max_shift=None)
        if p is None:
            return False
        x, y = x + p.dx, y + p.dy
        sil = np.zeros((H, W), bool)
        ri, ci, rp, cp = paste_region(patch.mask, x, y, (H, W))
        sil[ri, ci] = patch.mask[rp, cp]
        t.visible &= ~sil
        patches.append((patch, x, y))
        return True

    def _lights(self, rng: np.random.Generator) -> list[Light]:
        lo, hi = self.cfg.lights
        out = []
        for _ in range(int(rng.integers(lo, hi + 1))):
            d = rng.normal(size=3)
            d[2] = abs(d[2]) + 0.3  # shine into the scene, from the camera's side
            colour = np.clip(1.0 - rng.uniform(0, 0.25, 3), 0, 1)
            out.append(Light(d / np.linalg.norm(d), colour, float(rng.uniform(1.5, 5.0))))
        return out

    def _depth_raw(self, depth_m: np.ndarray) -> np.ndarray:
        raw = np.rint(depth_m * (1000.0 / self.cfg.depth_scale))
        raw[(raw > 65535) | (depth_m <= 0)] = 0
        return raw.astype(np.uint16)

    def close(self) -> None:
        self.engine.close()
