"""Camera effects: what a real camera does to an image, applied after the labels are measured.

Each effect is optional (``RenderConfig.effects``, ``pvbench render --effects``)
and, when chosen, applied to an image with probability :data:`APPLY_PROBABILITY`,
its strength drawn per image from the ranges below. The draws come from
their own random stream of the image's seed, so turning effects on changes
no other draw (the scene, the labels) and the same seed gives the same bytes.
The labels describe the scene, not the degraded image: masks, poses and
keypoints are those of the clean render.

In the order a camera applies them:

* ``defocus``: a disc blur of radius 0.5-2.5 px (the lens out of focus);
* ``motion``: a line blur of 3-11 px at any angle (the camera moving during the exposure);
* ``exposure``: a gain of 2^(-0.7 .. +0.7) (over- or under-exposure), clipped like a sensor;
* ``noise``: sensor noise, Poisson-Gaussian: a read noise of 1-5 levels and shot
  noise whose variance is 0-0.05 x the signal (in 0-255 levels);
* ``white-balance``: per-channel gains 0.85-1.15 about their mean (a wrong colour temperature);
* ``jpeg``: JPEG compression at quality 40-95 (OpenCV's libjpeg, decoded again).

The ranges are pvbench's choice: moderate degradations of a consumer
camera, none of which hides the object. They are module constants, so a
study can change them.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from pvbench.errors import PvbenchError

__all__ = ["EFFECTS", "APPLY_PROBABILITY", "apply_effects", "parse_effects"]

#: the effects, in the order they are applied
EFFECTS = ("defocus", "motion", "exposure", "noise", "white-balance", "jpeg")
#: chance that a chosen effect is applied to a given image
APPLY_PROBABILITY = 0.5
DEFOCUS_RADIUS_PX = (0.5, 2.5)
MOTION_LENGTH_PX = (3.0, 11.0)
EXPOSURE_EV = (-0.7, 0.7)
READ_NOISE = (1.0, 5.0)
SHOT_NOISE = (0.0, 0.05)
WHITE_BALANCE = (0.85, 1.15)
JPEG_QUALITY = (40, 95)
#: the effects' own random stream of an image's seed (other draws are unchanged by them)
EFFECTS_STREAM = 0xEFFEC7


def parse_effects(text: str | None) -> tuple[str, ...]:
    """``"all"``, ``"none"`` / empty, or a comma-separated list of :data:`EFFECTS` -> the chosen ones, in order."""
    if text is None or text.strip().lower() in ("", "none"):
        return ()
    if text.strip().lower() == "all":
        return EFFECTS
    names = [n.strip().lower() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in EFFECTS]
    if unknown:
        raise PvbenchError(f"--effects: unknown effect {', '.join(unknown)}; known: {', '.join(EFFECTS)}, all, none")
    return tuple(e for e in EFFECTS if e in names)


def _disc(radius: float) -> np.ndarray:
    r = int(math.ceil(radius))
    y, x = np.mgrid[-r:r + 1, -r:r + 1]
    # pixel coverage of the disc, sampled 4x4 per pixel, so small radii blur a little, not nothing
    sub = (np.arange(4) + 0.5) / 4 - 0.5
    cover = np.zeros(x.shape)
    for dy in sub:
        for dx in sub:
            cover += ((x + dx) ** 2 + (y + dy) ** 2) <= radius * radius
    return (cover / cover.sum()).astype(np.float32)


def _line(length: float, angle: float) -> np.ndarray:
    n = int(math.ceil(length)) | 1
    k = np.zeros((n, n), np.float32)
    c = (n - 1) / 2
    for s in np.linspace(-length / 2, length / 2, 4 * n):
        x, y = c + s * math.cos(angle), c + s * math.sin(angle)
        x0, y0 = int(math.floor(x)), int(math.floor(y))
        fx, fy = x - x0, y - y0
        for xx, yy, w in ((x0, y0, (1 - fx) * (1 - fy)), (x0 + 1, y0, fx * (1 - fy)),
                          (x0, y0 + 1, (1 - fx) * fy), (x0 + 1, y0 + 1, fx * fy)):
            if 0 <= xx < n and 0 <= yy < n:
                k[yy, xx] += w
    return k / k.sum()


def apply_effects(rgb: np.ndarray, effects: tuple[str, ...], seed: int) -> np.ndarray:
    """``rgb`` (H, W, 3) uint8 through the chosen ``effects``, drawn from image ``seed``'s effects stream.

    Returns a new uint8 array (``rgb`` itself when no effect is chosen).
    """
    if not effects:
        return rgb
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), EFFECTS_STREAM]))
    # every effect draws its decision and strengths, applied or not, so the draws of one do not depend on another
    draws = {name: (rng.random() < APPLY_PROBABILITY, rng.random(4)) for name in EFFECTS}
    img = rgb.astype(np.float32)
    for name in EFFECTS:
        on, u = draws[name]
        if name not in effects or not on:
            continue
        if name == "defocus":
            img = cv2.filter2D(img, -1, _disc(_lerp(DEFOCUS_RADIUS_PX, u[0])), borderType=cv2.BORDER_REFLECT)
        elif name == "motion":
            img = cv2.filter2D(img, -1, _line(_lerp(MOTION_LENGTH_PX, u[0]), math.pi * u[1]),
                               borderType=cv2.BORDER_REFLECT)
        elif name == "exposure":
            img = np.clip(img * np.float32(2.0 ** _lerp(EXPOSURE_EV, u[0])), 0, 255)
        elif name == "noise":
            read, shot = _lerp(READ_NOISE, u[0]), _lerp(SHOT_NOISE, u[1])
            sigma = np.sqrt(read * read + shot * np.clip(img, 0, 255)).astype(np.float32)
            noise_rng = np.random.default_rng(np.random.SeedSequence([int(seed), EFFECTS_STREAM, 1]))
            img = img + sigma * noise_rng.standard_normal(img.shape, dtype=np.float32)
        elif name == "white-balance":
            g = np.array([_lerp(WHITE_BALANCE, v) for v in u[:3]], np.float32)
            img = img * (g / g.mean())
        elif name == "jpeg":
            q = int(round(_lerp(JPEG_QUALITY, u[0])))
            out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, q])
            if not ok:  # pragma: no cover - OpenCV's encoder does not fail on a valid image
                raise PvbenchError("JPEG encoding failed")
            img = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _lerp(bounds: tuple[float, float], u: float) -> float:
    return float(bounds[0] + (bounds[1] - bounds[0]) * u)
