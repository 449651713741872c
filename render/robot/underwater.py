"""Underwater image formation, applied to a rendered colour image with its depth.

The model (the revised underwater image formation model of Akkaynak and
Treibitz, CVPR 2018, with wideband coefficients), per channel ``c`` of the
linear colour, with ``r`` the range from the camera to the surface seen at the
pixel (metres, along the line of sight: ``r = z * |K^-1 (u, v, 1)|``)::

    I_c = J_c * exp(-tau * beta_D_c * r) + B_c * (1 - exp(-tau * beta_B_c * r))

* ``J``: the plain render (optionally brightened by caustics first, below);
* ``beta_D``: attenuation of the direct signal (1/m), red far stronger than
  green and blue; ``beta_B``: backscatter coefficient (1/m); ``B``: the water
  colour at infinity (veiling light);
* ``tau``: turbidity, a dimensionless multiplier of both coefficients. ``tau = 0``
  returns the input unchanged, byte for byte; ``tau = 1`` is clear coastal
  water (:data:`BETA_D`, :data:`BETA_B`); 2 to 4 is murky.

Pixels where nothing was drawn (depth 0: open water) get ``B`` (for ``tau > 0``).
Colours are linearised (gamma 2.2) before and re-encoded after; the whole
per-channel transfer is tabulated once per water (:func:`transfer_table`,
1 cm range steps), so applying it costs three look-ups per pixel.

Options (both off at ``tau = 0``):

* ``caustics``: the focused sunlight dancing on surfaces below waves, a
  procedural pattern of the seen point's world ``(x, y)`` that multiplies ``J`` by
  ``1 + s * pattern * exp(-0.6 * depth below the surface)``;
* ``particles``: marine snow: small bright specks at random ranges in front of
  the scene, attenuated like everything else. They are not geometry: the
  labels (masks, depth, occlusion) ignore them.

Every random draw comes from the caller's generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import functools

import cv2
import numpy as np

#: Attenuation of the direct signal at turbidity 1 (R, G, B), 1/m.
BETA_D = (0.60, 0.14, 0.10)
#: Backscatter coefficient at turbidity 1 (R, G, B), 1/m.
BETA_B = (0.45, 0.22, 0.18)
#: Veiling light (water colour at infinity), RGB in [0, 1] (sRGB).
WATER_COLOUR = (0.06, 0.34, 0.42)


@dataclass(frozen=True)
class WaterOptics:
    """Parameters of the underwater image model (see the module docstring)."""

    turbidity: float = 1.0
    beta_d: tuple[float, float, float] = BETA_D
    beta_b: tuple[float, float, float] = BETA_B
    water_colour: tuple[float, float, float] = WATER_COLOUR
    caustics: float = 0.3
    particles: int = 60

    @classmethod
    def from_extra(cls, extra: dict) -> "WaterOptics":
        """From ``RenderConfig.extra`` keys ``turbidity``, ``caustics``, ``particles``, ``water_colour``."""
        kw = {}
        for k in ("turbidity", "caustics"):
            if k in extra:
                kw[k] = float(extra[k])
        if "particles" in extra:
            kw["particles"] = int(extra["particles"])
        if "water_colour" in extra:
            kw["water_colour"] = tuple(float(v) for v in extra["water_colour"])
        return cls(**kw)

    def problems(self) -> list[str]:
        out = []
        if not np.isfinite(self.turbidity) or self.turbidity < 0:
            out.append(f"turbidity must be >= 0, got {self.turbidity}")
        if self.caustics < 0:
            out.append(f"caustics must be >= 0, got {self.caustics}")
        if self.particles < 0:
            out.append(f"particles must be >= 0, got {self.particles}")
        if len(self.water_colour) != 3 or not all(0 <= c <= 1 for c in self.water_colour):
            out.append(f"water_colour must be three values in [0, 1], got {self.water_colour}")
        return out


def line_of_sight_range(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Range (H, W) float32 metres along each pixel's ray, from z-depth (H, W) and K (3, 3)."""
    H, W = depth.shape
    u = (np.arange(W, dtype=np.float32) - np.float32(K[0, 2])) / np.float32(K[0, 0])
    v = (np.arange(H, dtype=np.float32) - np.float32(K[1, 2])) / np.float32(K[1, 1])
    scale = np.sqrt(u[None, :] ** 2 + v[:, None] ** 2 + np.float32(1.0))
    return depth.astype(np.float32) * scale


def caustic_pattern(x: np.ndarray, y: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A caustic-like web in [0, 1] over world coordinates ``x``, ``y`` (metres), cells of about 0.3 m."""
    acc = np.zeros(np.shape(x), np.float32)
    for k in range(3):
        ang = rng.uniform(0, np.pi) + k * np.pi / 3
        freq = rng.uniform(14.0, 24.0)
        ph = rng.uniform(0, 2 * np.pi)
        warp = np.float32(0.6) * np.sin(np.float32(9.0) * (x * np.float32(np.sin(ang)) - y * np.float32(np.cos(ang))) + np.float32(ph))
        acc += np.sin(np.float32(freq) * (x * np.float32(np.cos(ang)) + y * np.float32(np.sin(ang))) + warp + np.float32(ph))
    return (np.float32(1.0) - np.abs(acc) / np.float32(3.0)) ** np.float32(8.0)


#: Range resolution of the transfer tables: 1 cm, up to 60 m (farther is the water colour).
_RANGE_STEP = 0.01
_RANGE_BINS = 6000


@functools.lru_cache(maxsize=4)
def transfer_table(optics: WaterOptics) -> np.ndarray:
    """(3, 256, bins + 1) uint8: the output byte of channel c for input byte j at range bin k.

    ``I = J exp(-tau beta_D r) + B (1 - exp(-tau beta_B r))`` in linear light, with
    ``r = k * 1 cm``; the last bin is open water (the water colour). Built once per
    optics (about 5 MB), so applying the model is three table look-ups per pixel.
    """
    tau = float(optics.turbidity)
    r = np.arange(_RANGE_BINS, dtype=np.float64) * _RANGE_STEP
    J = (np.arange(256, dtype=np.float64) / 255.0) ** 2.2
    out = np.empty((3, 256, _RANGE_BINS + 1), np.uint8)
    for c in range(3):
        B = float(optics.water_colour[c]) ** 2.2
        direct = np.exp(-tau * optics.beta_d[c] * r)
        veil = B * (1.0 - np.exp(-tau * optics.beta_b[c] * r))
        lin = J[:, None] * direct[None, :] + veil[None, :]
        out[c, :, :-1] = np.rint(np.clip(lin, 0, 1) ** (1 / 2.2) * 255.0)
        out[c, :, -1] = int(round(B ** (1 / 2.2) * 255.0))
    return out


def apply_underwater(
    rgb: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    optics: WaterOptics,
    rng: np.random.Generator,
    world_points: np.ndarray | None = None,
    water_level: float = 0.0,
) -> np.ndarray:
    """The underwater look of a plain render.

    Args:
        rgb: (H, W, 3) uint8 plain render.
        depth: (H, W) float z-depth in metres, 0 where nothing was drawn.
        K: (3, 3) intrinsics.
        optics: the water.
        rng: draws the caustics' phases and the particles.
        world_points: (H, W, 3) world coordinates of the seen points (for the
            caustics; None: no caustics).
        water_level: z of the surface (m), for the caustics' fading with depth.

    Returns:
        (H, W, 3) uint8; ``rgb`` itself (unchanged) when ``optics.turbidity == 0``.
    """
    if optics.turbidity <= 0:
        return rgb
    hit = depth > 0
    img = rgb
    if optics.caustics > 0 and world_points is not None:
        # a soft pattern: computed on a 4x coarser grid of the seen points, then upsampled; a gain g
        # on linear light is g^(1/2.2) on the encoded bytes
        H, W = depth.shape
        sub = world_points[2::4, 2::4].astype(np.float32)
        pat = caustic_pattern(sub[..., 0], sub[..., 1], rng)
        below = np.clip(np.float32(water_level) - sub[..., 2], 0, None)
        gain_small = np.float32(optics.caustics) * pat * np.exp(np.float32(-0.6) * below)
        gain = cv2.resize(gain_small, (W, H), interpolation=cv2.INTER_LINEAR)
        gain = (np.float32(1.0) + np.where(hit, gain, np.float32(0.0))) ** np.float32(1 / 2.2)
        img = np.clip(rgb.astype(np.float32) * gain[..., None] + np.float32(0.5), 0, 255).astype(np.uint8)
    r = line_of_sight_range(depth, K)
    k = np.minimum(np.rint(r * np.float32(1.0 / _RANGE_STEP)), np.float32(_RANGE_BINS - 1)).astype(np.int32)
    k[~hit] = _RANGE_BINS  # open water
    table = transfer_table(optics)
    out = np.empty_like(rgb)
    for c in range(3):
        out[..., c] = table[c].reshape(-1)[img[..., c].astype(np.int32) * (_RANGE_BINS + 1) + k]
    if optics.particles > 0:
        _add_particles(out, depth, K, optics, rng)
    return out


def _add_particles(out: np.ndarray, depth, K, optics: WaterOptics, rng) -> None:
    """Composite ``optics.particles`` specks at ranges of 0.15 to 4 m into ``out`` (uint8, in place), in
    front of the scene only; each speck is attenuated like everything else."""
    H, W = depth.shape
    n = int(optics.particles)
    u = rng.uniform(0, W, n)
    v = rng.uniform(0, H, n)
    z = 0.15 * (4.0 / 0.15) ** rng.random(n)  # log-uniform ranges: more specks near the camera
    radius = np.clip(0.3 / z, 0.5, 1.8) * rng.uniform(0.7, 1.3, n)
    bright = rng.uniform(0.3, 0.7, n)
    table = transfer_table(optics)
    for ui, vi, zi, ri, bi in zip(u, v, z, radius, bright):
        x0, x1 = int(max(0, np.floor(ui - 2 * ri))), int(min(W, np.ceil(ui + 2 * ri) + 1))
        y0, y1 = int(max(0, np.floor(vi - 2 * ri))), int(min(H, np.ceil(vi + 2 * ri) + 1))
        if x1 <= x0 or y1 <= y0:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1]
        a = np.exp(-((xx - ui) ** 2 + (yy - vi) ** 2) / (2 * ri * ri)).astype(np.float32) * np.float32(0.8)
        d = depth[y0:y1, x0:x1]
        a[(d > 0) & (d < zi)] = 0.0  # behind something
        j = int(round(255 * bi ** (1 / 2.2)))
        kz = min(int(round(zi / _RANGE_STEP)), _RANGE_BINS - 1)
        speck = table[:, j, kz].astype(np.float32)
        win = out[y0:y1, x0:x1].astype(np.float32)
        out[y0:y1, x0:x1] = np.rint(win * (1 - a[..., None]) + speck * a[..., None]).astype(np.uint8)
