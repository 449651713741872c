"""Backgrounds behind the rendered objects.

Procedural textures by default (value noise, stripes, checkers, gradients, in
random colours), or the user's own images (``--backgrounds DIR``: a random
crop, resized to the image size). Every draw takes an ``np.random.Generator``.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np

from pvbench.errors import PvbenchError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


def _colour(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(0, 255, 3)


def value_noise(rng: np.random.Generator, width: int, height: int, octaves: int = 4) -> np.ndarray:
    """(H, W) float32 in [0, 1]: sum of upsampled random grids (fractal value noise)."""
    out = np.zeros((height, width), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 2 ** (o + 2)
        grid = rng.random((cells * height // width + 2, cells + 2)).astype(np.float32)
        out += amp * cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
    out /= total
    return np.clip(out, 0, 1)


def texture(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A procedural RGB texture (H, W, 3) uint8 of a randomly chosen kind."""
    kind = int(rng.integers(4))
    c0, c1 = _colour(rng), _colour(rng)
    # pixel coordinates as a row and a column that broadcast (no (H, W) grids)
    ys = np.arange(height, dtype=np.float32)[:, None]
    xs = np.arange(width, dtype=np.float32)[None, :]
    if kind == 0:  # two-colour fractal noise
        t = value_noise(rng, width, height)
    elif kind == 1:  # stripes at a random angle and frequency
        ang, freq = rng.uniform(0, np.pi), rng.uniform(0.02, 0.2)
        t = 0.5 + 0.5 * np.sin((xs * np.cos(ang) + ys * np.sin(ang)) * freq)
    elif kind == 2:  # checkerboard
        cell = int(rng.integers(6, 60))
        xi, yi = np.arange(width)[None, :] // cell, np.arange(height)[:, None] // cell
        t = ((xi + yi) % 2).astype(np.float32)
    else:  # gradient with noise
        ang = rng.uniform(0, 2 * np.pi)
        g = xs * np.cos(ang) + ys * np.sin(ang)
        g = (g - g.min()) / max(float(np.ptp(g)), 1e-6)
        t = 0.7 * g + 0.3 * value_noise(rng, width, height)
    # c0 + (c1 - c0) * t + grain, clipped, per channel on (H, W) planes (a
    # trailing axis of 3 makes numpy's broadcasting loops several times slower;
    # the float32 operations per pixel are the same, so are the bytes)
    t = t.astype(np.float32)
    c0f, df = c0.astype(np.float32), (c1 - c0).astype(np.float32)
    grain = rng.standard_normal((height, width), dtype=np.float32)  # sensor-like grain
    grain *= np.float32(4.0)
    img = np.empty((height, width, 3), np.uint8)
    plane = np.empty((height, width), np.float32)
    for c in range(3):
        np.multiply(t, df[c], out=plane)
        plane += c0f[c]
        plane += grain
        np.clip(plane, 0, 255, out=plane)
        img[..., c] = plane  # truncates, as astype(np.uint8)
    return img


class ProceduralBackgrounds:
    """Procedural textures (the default)."""

    name = "procedural"

    def draw(self, rng: np.random.Generator, width: int, height: int) -> np.ndarray:
        return texture(rng, width, height)


class FolderBackgrounds:
    """Random crops of the images in a folder (searched recursively)."""

    def __init__(self, folder: str | Path, cache_size: int = 32):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise PvbenchError(f"--backgrounds {self.folder}: folder not found")
        self.files = sorted(p for p in self.folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        if not self.files:
            raise PvbenchError(
                f"--backgrounds {self.folder}: no images found (expected files ending in {', '.join(IMAGE_SUFFIXES)})"
            )
        self.name = f"folder:{self.folder}"
        self._cache: OrderedDict[Path, np.ndarray] = OrderedDict()
        self._cache_size = cache_size

    def _load(self, path: Path) -> np.ndarray:
        if path in self._cache:
            self._cache.move_to_end(path)
            return self._cache[path]
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise PvbenchError(f"--backgrounds: cannot decode image {path}")
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        self._cache[path] = img
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return img

    def draw(self, rng: np.random.Generator, width: int, height: int) -> np.ndarray:
        img = self._load(self.files[int(rng.integers(len(self.files)))])
        h, w = img.shape[:2]
        scale = rng.uniform(0.5, 1.0)
        cw, ch = max(8, int(w * scale)), max(8, int(h * scale))
        ch = min(h, max(8, int(cw * height / width)))
        x0 = int(rng.integers(0, w - cw + 1)) if w > cw else 0
        y0 = int(rng.integers(0, h - ch + 1)) if h > ch else 0
        crop = img[y0 : y0 + ch, x0 : x0 + cw]
        if rng.random() < 0.5:
            crop = crop[:, ::-1]
        return cv2.resize(np.ascontiguousarray(crop), (width, height), interpolation=cv2.INTER_AREA)


def make_backgrounds(folder: str | Path | None):
    """The background source for ``--backgrounds`` (None: procedural)."""
    return ProceduralBackgrounds() if folder is None else FolderBackgrounds(folder)
