"""PBR-like surface textures: procedural wood, stone, fabric and tiles, or a user's own set.

A :class:`TextureSet` is what a metallic-roughness material reads: a base
colour map, a roughness map and a tangent-space normal map, all square.

Procedural sets (:func:`procedural_texture`) are built from a height field
and a colour rule per kind; the normal map is the height field's gradient, so
relief (wood grain, stone cracks, woven threads, tile grout) shades with the
light. They are deterministic for a seed.

A user's set (``--textures DIR``, :func:`load_texture_folder`), for example a
CC0 library such as ambientCG or Poly Haven downloaded beforehand:

* each sub-folder is one material, its maps found by name, case-insensitive:
  base colour ``color``, ``colour``, ``albedo``, ``diffuse``, ``basecolor``
  or ``base_color``; roughness ``rough``; normal ``normal`` (OpenGL
  convention, ``normalgl``, preferred; a ``normaldx`` map has its green
  channel flipped). A material needs a base colour map; the others default
  to roughness 0.8 and a flat normal;
* each image directly in the folder is a material of its own (a base colour).

Maps are resized to :data:`TEXTURE_SIZE` at load (the renderer's textures
stay small: 100 materials take about 30 MB).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pvbench.errors import PvbenchError
from pvbench.render.backgrounds import IMAGE_SUFFIXES, value_noise

TEXTURE_KINDS = ("wood", "stone", "fabric", "tiles")
#: Side of every texture map, pixels.
TEXTURE_SIZE = 256
#: Procedural sets per kind in a scene's bank (:func:`procedural_bank`).
BANK_PER_KIND = 6
_BANK_SEED = 20261218

_BASE_KEYS = ("basecolor", "base_color", "albedo", "diffuse", "colour", "color")


@dataclass(frozen=True)
class TextureSet:
    """Maps of one material: ``base`` (S, S, 3) uint8 RGB, ``roughness`` (S, S) uint8, ``normal`` (S, S, 3)
    uint8 (tangent space, OpenGL convention: +y up)."""

    name: str
    base: np.ndarray
    roughness: np.ndarray
    normal: np.ndarray


def height_to_normal(height: np.ndarray, strength: float) -> np.ndarray:
    """Tangent-space normal map (uint8) of a height field in [0, 1], ``strength`` in texels per unit height."""
    h = height.astype(np.float32) * np.float32(strength)
    gx = cv2.Sobel(h, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REFLECT) / 8.0
    gy = cv2.Sobel(h, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REFLECT) / 8.0
    # image rows grow downwards, texture v upwards: +y of the normal is -d/drow
    n = np.stack([-gx, gy, np.ones_like(h)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return np.clip((n * 0.5 + 0.5) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _mix(t: np.ndarray, c0, c1) -> np.ndarray:
    c0, c1 = np.asarray(c0, np.float32), np.asarray(c1, np.float32)
    return t[..., None].astype(np.float32) * (c1 - c0) + c0


def _wood(rng: np.random.Generator, s: int):
    ys, xs = np.mgrid[0:s, 0:s].astype(np.float32) / s
    warp = value_noise(rng, s, s, octaves=3) - 0.5
    cx, cy = rng.uniform(-1.5, 1.5), rng.uniform(-3.0, -1.0)  # the tree's axis, outside the board
    r = np.sqrt(((xs - cx) * 0.35) ** 2 + (ys - cy) ** 2) + 0.08 * warp
    rings = (r * rng.uniform(12, 28)) % 1.0
    rings = rings ** rng.uniform(1.5, 3.0)  # sharp late-wood edges
    grain = cv2.resize(rng.random((s, max(4, s // 32))).astype(np.float32), (s, s), interpolation=cv2.INTER_LINEAR)
    light = np.array([rng.uniform(150, 220), rng.uniform(100, 160), rng.uniform(50, 100)])
    dark = light * rng.uniform(0.45, 0.7)
    t = np.clip(0.75 * rings + 0.25 * grain, 0, 1)
    base = _mix(t, light, dark)
    rough = 0.55 + 0.35 * t
    return base, rough, 0.6 * rings + 0.4 * grain, 2.0


def _stone(rng: np.random.Generator, s: int):
    n = int(rng.integers(12, 40))
    pts = rng.random((n, 2)).astype(np.float32) * s
    ys, xs = np.mgrid[0:s, 0:s].astype(np.float32)
    d = np.sort(np.stack([np.hypot(xs - px, ys - py) for px, py in pts]), axis=0)
    edge = np.clip((d[1] - d[0]) / rng.uniform(2.0, 6.0), 0, 1)  # 0 on the cracks between cells
    noise = value_noise(rng, s, s, octaves=5)
    grey = rng.uniform(90, 190)
    tint = grey + rng.normal(0, 15, 3)
    base = _mix(noise, tint * 0.7, tint * 1.15) * (0.55 + 0.45 * edge[..., None])
    height = 0.7 * edge + 0.3 * noise
    return base, 0.7 + 0.3 * noise, height, 4.0


def _fabric(rng: np.random.Generator, s: int):
    ys, xs = np.mgrid[0:s, 0:s].astype(np.float32)
    f = 2 * np.pi / rng.uniform(3.0, 8.0)
    warp, weft = 0.5 + 0.5 * np.sin(xs * f), 0.5 + 0.5 * np.sin(ys * f)
    over = (np.floor(xs * f / (2 * np.pi)) + np.floor(ys * f / (2 * np.pi))) % 2  # plain weave
    thread = np.where(over > 0, warp, weft)
    colour = rng.uniform(40, 230, 3)
    fibres = value_noise(rng, s, s, octaves=5)
    base = _mix(0.6 * thread + 0.4 * fibres, colour * 0.6, colour)
    return base, 0.85 + 0.15 * fibres, thread, 1.5


def _tiles(rng: np.random.Generator, s: int):
    n = int(rng.integers(2, 7))
    cell = s / n
    ys, xs = np.mgrid[0:s, 0:s].astype(np.float32)
    row = np.floor(ys / cell)
    offset = (row % 2) * cell * 0.5 if rng.random() < 0.5 else 0.0  # bricks or a grid
    u, v = ((xs + offset) % cell) / cell, (ys % cell) / cell
    grout_w = rng.uniform(0.03, 0.08)
    tile = ((u > grout_w) & (u < 1 - grout_w) & (v > grout_w) & (v < 1 - grout_w)).astype(np.float32)
    tile = cv2.GaussianBlur(tile, (3, 3), 0)
    ids = (np.floor((xs + offset) / cell) + 31 * row).astype(np.int64) % 997
    shade = np.random.default_rng(int(rng.integers(1 << 30))).uniform(0.85, 1.15, 997)[ids]
    colour = rng.uniform(60, 240, 3)
    grout = np.full(3, rng.uniform(60, 200))
    noise = value_noise(rng, s, s, octaves=4)
    face = colour * shade[..., None] * (0.9 + 0.2 * noise[..., None])
    base = tile[..., None] * face + (1 - tile[..., None]) * grout
    rough = tile * rng.uniform(0.15, 0.5) + (1 - tile) * 0.95
    return base, rough, tile, 3.0


_KINDS = {"wood": _wood, "stone": _stone, "fabric": _fabric, "tiles": _tiles}


def procedural_texture(kind: str, rng: np.random.Generator, size: int = TEXTURE_SIZE) -> TextureSet:
    """One procedural set of ``kind`` (:data:`TEXTURE_KINDS`)."""
    if kind not in _KINDS:
        raise PvbenchError(f"texture kind '{kind}': expected one of {', '.join(TEXTURE_KINDS)}")
    base, rough, height, strength = _KINDS[kind](rng, size)
    return TextureSet(
        kind,
        np.clip(base + 0.5, 0, 255).astype(np.uint8),
        np.clip(np.asarray(rough) * 255.0 + 0.5, 0, 255).astype(np.uint8),
        height_to_normal(np.asarray(height, np.float32), strength * size / 64.0),
    )


def procedural_bank(per_kind: int = BANK_PER_KIND) -> list[TextureSet]:
    """``per_kind`` sets of every kind, the same in every process (a fixed seed)."""
    rng = np.random.default_rng(_BANK_SEED)
    return [procedural_texture(kind, rng) for _ in range(per_kind) for kind in TEXTURE_KINDS]


def _read(path: Path, grey: bool = False) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)
    if img is None:
        raise PvbenchError(f"--textures: cannot read {path} as an image")
    img = cv2.resize(img, (TEXTURE_SIZE, TEXTURE_SIZE), interpolation=cv2.INTER_AREA)
    return img if grey else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _material(name: str, files: list[Path]) -> TextureSet | None:
    """The set of one material folder's maps, or None without a base colour map."""
    def find(*keys: str, avoid: tuple[str, ...] = ()) -> Path | None:
        for key in keys:
            for f in files:
                low = f.stem.lower()
                if key in low and not any(a in low for a in avoid):
                    return f
        return None

    base = find(*_BASE_KEYS)
    if base is None:
        return None
    rough = find("rough")
    normal_gl = find("normalgl", "normal_gl", "normal", avoid=("dx",))
    normal_dx = find("normaldx", "normal_dx")
    if normal_gl is not None:
        normal = _read(normal_gl)
    elif normal_dx is not None:
        normal = _read(normal_dx)
        normal[..., 1] = 255 - normal[..., 1]
    else:
        normal = np.full((TEXTURE_SIZE, TEXTURE_SIZE, 3), (128, 128, 255), np.uint8)
    roughness = _read(rough, grey=True) if rough is not None else np.full((TEXTURE_SIZE,) * 2, 204, np.uint8)
    return TextureSet(name, _read(base), roughness, normal)


def load_texture_folder(folder: str | Path) -> list[TextureSet]:
    """The materials of ``folder`` (see the module notes), sorted by name; an error when there are none."""
    root = Path(folder)
    if not root.is_dir():
        raise PvbenchError(f"--textures {folder}: not a folder")
    out = []
    for entry in sorted(root.iterdir()):
        if entry.is_dir():
            files = sorted(f for f in entry.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)
            found = _material(entry.name, files)
            if found is not None:
                out.append(found)
        elif entry.is_file() and entry.suffix.lower() in IMAGE_SUFFIXES:
            flat = np.full((TEXTURE_SIZE, TEXTURE_SIZE, 3), (128, 128, 255), np.uint8)
            out.append(TextureSet(entry.stem, _read(entry), np.full((TEXTURE_SIZE,) * 2, 204, np.uint8), flat))
    if not out:
        raise PvbenchError(f"--textures {folder}: no material in it (images, or sub-folders with a base colour "
                           f"map named {', '.join(_BASE_KEYS)})")
    return out


def texture_bank(spec: str | None) -> list[TextureSet]:
    """``"procedural"``: :func:`procedural_bank`; a folder: :func:`load_texture_folder`; None: none."""
    if spec is None:
        return []
    if spec == "procedural":
        return procedural_bank()
    return load_texture_folder(spec)


def patch_texture(bank: list[TextureSet], rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A random crop of a random set's base colour, resized to ``width`` x ``height`` (2D occluder patches)."""
    tex = bank[int(rng.integers(len(bank)))].base
    s = tex.shape[0]
    side = int(rng.integers(s // 4, s + 1))
    x0, y0 = (int(rng.integers(0, s - side + 1)) for _ in range(2))
    return cv2.resize(tex[y0:y0 + side, x0:x0 + side], (width, height), interpolation=cv2.INTER_LINEAR)
