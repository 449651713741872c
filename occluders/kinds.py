"""Occluder kinds, registered by name.

* ``objects``: other models of the object set (never a target of the same image).
* ``primitives``: boxes, spheres, cylinders, capsules, cones and tori with
  vertex-colour textures (stripes, blotches) and a random colour tint per use.
* ``patches``: 2D cut-outs (ellipses, polygons, noise blobs) with a procedural
  texture, pasted over the rendered image in front of the target.

3D kinds return an :class:`Occluder3D` (which node to show, its rotation and
tint; the renderer fixes scale and position); the 2D kind returns a
:class:`Patch` (mask and texture). Kinds live in :data:`OCCLUDER_KINDS`, a
:class:`~pvbench.registry.Registry`; register a new one with
:func:`register_kind`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from pvbench.errors import PvbenchError
from pvbench.geometry.rotations import random_rotation
from pvbench.mesh import Mesh, mesh_from_arrays
from pvbench.registry import Registry


@dataclass
class Occluder3D:
    """A 3D occluder to place: ``key`` of a renderer node, its size and look."""

    key: str
    diameter: float  # metres, of the unscaled mesh
    R: np.ndarray  # (3, 3) rotation in the camera frame
    tint: np.ndarray | None = None  # RGBA in [0, 1], for primitives


@dataclass
class Patch:
    """A 2D cut-out: ``mask`` (h, w) bool and its ``rgb`` (h, w, 3) uint8."""

    mask: np.ndarray
    rgb: np.ndarray


@dataclass
class OccluderContext:
    """What kinds may draw from: node keys with their unscaled diameters (metres)."""

    object_keys: dict[str, float]
    primitive_keys: dict[str, float]
    texture: Callable[[np.random.Generator, int, int], np.ndarray]


@dataclass(frozen=True)
class OccluderKind:
    """A registered occluder kind.

    ``make`` is ``make(rng, ctx) -> Occluder3D | None`` for a 3D kind and
    ``make(rng, ctx, width, height) -> Patch`` (sizes in pixels) for a 2D one.
    """

    name: str
    is_3d: bool
    make: Callable


#: Every occluder kind, by name, in registration order.
OCCLUDER_KINDS: Registry[OccluderKind] = Registry("occluder kind")


def register_kind(name: str, is_3d: bool) -> Callable[[Callable], Callable]:
    """Decorator: ``@register_kind("patches", is_3d=False)`` registers a factory as a kind."""
    return OCCLUDER_KINDS.decorator(name, make=lambda fn: OccluderKind(name, is_3d, fn))


def parse_kinds(text: str) -> tuple[str, ...]:
    """``"objects,primitives,patches"`` -> names, each checked against the registry.

    Raises:
        PvbenchError: for no name or an unknown one, listing the known kinds.
    """
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in OCCLUDER_KINDS]
    if not names or unknown:
        raise PvbenchError(
            f"--occluders '{text}': unknown kind {', '.join(unknown) or '(none given)'}; "
            f"known kinds: {', '.join(OCCLUDER_KINDS)}"
        )
    return names


@register_kind("objects", is_3d=True)
def make_object_occluder(rng: np.random.Generator, ctx: OccluderContext) -> Occluder3D | None:
    if not ctx.object_keys:
        return None
    keys = sorted(ctx.object_keys)
    key = keys[int(rng.integers(len(keys)))]
    return Occluder3D(key, ctx.object_keys[key], random_rotation(rng))


@register_kind("primitives", is_3d=True)
def make_primitive_occluder(rng: np.random.Generator, ctx: OccluderContext) -> Occluder3D | None:
    if not ctx.primitive_keys:
        return None
    keys = sorted(ctx.primitive_keys)
    key = keys[int(rng.integers(len(keys)))]
    tint = np.append(rng.uniform(0.25, 1.0, 3), 1.0)
    return Occluder3D(key, ctx.primitive_keys[key], random_rotation(rng), tint)


@register_kind("patches", is_3d=False)
def make_patch(rng: np.random.Generator, ctx: OccluderContext, width: int, height: int) -> Patch:
    """A cut-out of about ``width`` x ``height`` pixels."""
    width, height = max(4, int(width)), max(4, int(height))
    shape = int(rng.integers(3))
    mask = np.zeros((height, width), np.uint8)
    if shape == 0:  # ellipse
        cv2.ellipse(mask, (width // 2, height // 2), (width // 2, height // 2), 0, 0, 360, 1, -1)
    elif shape == 1:  # random convex polygon
        n = int(rng.integers(3, 9))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        pts = np.stack([(0.5 + 0.5 * np.cos(ang)) * (width - 1), (0.5 + 0.5 * np.sin(ang)) * (height - 1)], 1)
        cv2.fillConvexPoly(mask, np.round(pts).astype(np.int32), 1)
    else:  # smooth noise blob inside an ellipse
        noise = cv2.resize(rng.random((6, 6)).astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC)
        yy, xx = np.mgrid[0:height, 0:width]
        r = ((xx - width / 2) / (width / 2)) ** 2 + ((yy - height / 2) / (height / 2)) ** 2
        mask = ((noise * 0.8 + (1 - r)) > 0.6).astype(np.uint8)
    if mask.sum() == 0:
        mask[height // 2, width // 2] = 1
    return Patch(mask.astype(bool), ctx.texture(rng, width, height))


# --- the primitive pool --------------------------------------------------------

_POOL_SEED = 20240611


def _shapes() -> dict:
    import trimesh

    return {
        "box": lambda: trimesh.creation.box(extents=(0.8, 0.5, 0.35)).subdivide().subdivide().subdivide(),
        "sphere": lambda: trimesh.creation.icosphere(subdivisions=3, radius=0.45),
        "cylinder": lambda: trimesh.creation.cylinder(radius=0.25, height=0.85, sections=32).subdivide(),
        "capsule": lambda: trimesh.creation.capsule(height=0.6, radius=0.2, count=[24, 24]),
        "cone": lambda: trimesh.creation.cone(radius=0.35, height=0.8, sections=32).subdivide(),
        "torus": lambda: trimesh.creation.torus(major_radius=0.35, minor_radius=0.12, major_sections=32, minor_sections=16),
    }


def box_uv(vertices: np.ndarray, faces: np.ndarray, repeats: float = 1.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Texture coordinates by box projection: ``(vertices (3F, 3), faces (F, 3), uv (3F, 2))``.

    Each face gets its own three vertices, mapped by the two coordinates
    across its normal's largest component (``repeats`` texture widths per
    model unit), so a texture wraps a primitive without stretching much.
    """
    tri = vertices[faces]  # (F, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    axis = np.abs(normal).argmax(axis=1)
    others = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # (F, 2)
    uv = np.take_along_axis(tri, np.repeat(others[:, None, :], 3, axis=1), axis=2) * repeats
    n = len(faces)
    return tri.reshape(-1, 3), np.arange(3 * n).reshape(n, 3), uv.reshape(-1, 2)


def textured_primitive_meshes() -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, float]]:
    """The primitive shapes with texture coordinates (:func:`box_uv`): ``(key, vertices, faces, uv, diameter)``.

    The surface comes from a texture set per use (``--textures``), so each shape is here once.
    """
    from pvbench.geometry.bbox import diameter

    out = []
    for name, build in _shapes().items():
        tm = build()
        V = np.asarray(tm.vertices, dtype=np.float64)
        verts, faces, uv = box_uv(V, np.asarray(tm.faces))
        out.append((f"tprim-{name}", verts, faces, uv, float(diameter(V))))
    return out


def primitive_meshes(patterns: int = 2) -> list[tuple[str, Mesh]]:
    """The primitive pool: each shape in ``patterns`` vertex-colour textures.

    Meshes are about 1 m across (the renderer scales them); deterministic.
    """
    rng = np.random.default_rng(_POOL_SEED)
    out = []
    for name, build in _shapes().items():
        tm = build()
        V = np.asarray(tm.vertices, dtype=np.float64)
        for p in range(patterns):
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            freq = rng.uniform(8, 25)
            t = 0.5 + 0.5 * np.sin(V @ axis * freq)
            blotch = 0.5 + 0.5 * np.sin(V @ rng.normal(size=3) * 6 + rng.uniform(0, 6))
            c0, c1 = rng.uniform(60, 255, 3), rng.uniform(0, 200, 3)
            colors = (c0 * (1 - t[:, None]) + c1 * t[:, None]) * (0.7 + 0.3 * blotch[:, None])
            out.append((f"prim-{name}-{p}", mesh_from_arrays(V, tm.faces, np.clip(colors, 0, 255), f"{name}-{p}")))
    return out
