r"""Training augmentation of the PVNet variants, one seeded affine warp per sample.

Pixel and keypoint conventions are those of :mod:`pvbench.pvnet.data`.

From CoS-PVNet's experiments section: rotation by an angle uniform in
(-30, 30) degrees, "randomly blurring and cropping with a 50% probability",
brightness and contrast each scaled by a factor uniform in (0.9, 1.1); the
spherical-robot paper (sec. V.A, citing PVNet) names cutting, resizing and
rotating. The geometric part is *one* affine map from the resized image to the
crop, applied to the image (bilinear), to the label map (nearest) and to the
keypoints (exactly), and the vector field is computed afterwards from the
warped mask and the warped keypoints, so mask, vectors and keypoints agree by
construction. Choices where the papers are silent:

* the rotation is about the centre of the anchor object's visible mask;
* "cropping" (probability ``crop_prob``) rescales by a factor uniform in
  ``scale_range`` (0.8, 1.2) and places the object uniformly at random in
  the crop so that its whole (rotated, scaled) visible box lies inside the crop
  when it fits, else so that the crop lies inside the box. Without it the
  scale is 1 and, when the crop is the whole image (the ``paper`` profile),
  the object stays where it is; a crop smaller than the image is always placed
  at random as above;
* blur (probability ``blur_prob``): Gaussian with sigma uniform in
  ``blur_sigma`` (0.3, 1.0) pixels of the network input;
* contrast about the image's mean grey, then brightness, clipped to [0, 255];
* object-centric crops only, off by default: a share ``background_crops`` of
  the crops is centred at a point uniform over the image instead of on the
  object, at the object's scale. Object-centric training otherwise never shows
  the network an image region without the object at its centre, while the
  whole-image pass that places the crop looks at all of them; these crops are
  its negatives (their labels are warped like any other: the object where it
  falls, usually nowhere);
* a strong colour jitter, off by default (``colour_prob``, ``pvbench train
  --colour-aug P``): with probability P a sample's saturation is scaled by a
  factor in ``saturation`` (0.5, 1.5) about its grey, each channel is
  multiplied by its own gain in ``colour_gain`` (0.6, 1.4) and shifted by
  its own offset of up to ``colour_offset`` (25) levels, before the
  contrast and brightness. The ranges are those of the colour augmentation
  that GDRNPP (after AAE) trains on synthetic images with, where
  multiplication by 0.6-1.4 and addition of up to 25 levels are two of its
  operations (per channel for some samples; the whole applied to 80% of
  them); here all three act on every chosen sample, per channel: colour
  casts such as a tinted light or water's attenuation of red, which the
  papers' +-10% of brightness and contrast do not cover. At 0 it draws
  nothing, so every other draw stays as it was.

Every sample's random numbers come from
``np.random.SeedSequence([seed, epoch, index])``, so a sample is the same
whatever the number of workers, the batch it is in or a resume.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np

from pvbench.errors import PvbenchError

from .crops import CropSpec, apply_affine, crop_affine, warp_image, warp_labels

__all__ = ["NO_AUGMENT", "AugmentConfig", "augment_object_crop", "augment_sample", "colour_jitter"]


@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentation; see the module docstring for what each does and its source.

    Attributes:
        enabled: False gives the plain (centred or whole-image) crop, no photometry.
        rotation_deg: rotation uniform in ``(-rotation_deg, rotation_deg)`` (CoS-PVNet: 30).
        crop_prob: probability of the random rescale + placement (CoS-PVNet: 0.5).
        scale_range: rescale factor range of a crop (our choice: 0.8 to 1.2).
        blur_prob: probability of a Gaussian blur (CoS-PVNet: 0.5).
        blur_sigma: its sigma range in input pixels (our choice).
        brightness, contrast: factor ranges (CoS-PVNet: 0.9 to 1.1).
        crop_scale_range: object-centric crops only: scale jitter (ours: 0.7
            to 1.4, so one network also serves the first, whole-image pass,
            where objects at 0.5 to 1 m differ in size by 2x).
        crop_shift: object-centric crops only: shift of the object by up to
            this fraction of the crop side per axis (ours: 0.15).
        background_crops: object-centric crops only: the probability that a
            crop is centred at a random point of the image instead of on the
            object (0: never, every profile's default).
        colour_prob: the probability of the strong colour jitter (0: never,
            every profile's default).
        colour_gain: its per-channel gain range.
        colour_offset: its per-channel offset bound, levels of 0..255.
        saturation: its saturation factor range (0: grey, 1: unchanged).
    """

    enabled: bool = True
    rotation_deg: float = 30.0
    crop_prob: float = 0.5
    scale_range: tuple[float, float] = (0.8, 1.2)
    blur_prob: float = 0.5
    blur_sigma: tuple[float, float] = (0.3, 1.0)
    brightness: tuple[float, float] = (0.9, 1.1)
    contrast: tuple[float, float] = (0.9, 1.1)
    crop_scale_range: tuple[float, float] = (0.7, 1.4)
    crop_shift: float = 0.15
    background_crops: float = 0.0
    colour_prob: float = 0.0
    colour_gain: tuple[float, float] = (0.6, 1.4)
    colour_offset: float = 25.0
    saturation: tuple[float, float] = (0.5, 1.5)

    def __post_init__(self) -> None:
        for name in ("crop_prob", "blur_prob", "background_crops", "colour_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise PvbenchError(f"augmentation '{name}' must be in [0, 1], got {getattr(self, name)!r}")
        if not 0.0 <= self.crop_shift <= 0.5:
            raise PvbenchError(f"augmentation 'crop_shift' must be in [0, 0.5], got {self.crop_shift!r}")
        for name in ("scale_range", "blur_sigma", "brightness", "contrast", "crop_scale_range", "colour_gain"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise PvbenchError(f"augmentation '{name}' must be (low, high) with 0 < low <= high, got {(lo, hi)}")
        lo, hi = self.saturation
        if not 0 <= lo <= hi:
            raise PvbenchError(f"augmentation 'saturation' must be (low, high) with 0 <= low <= high, got {(lo, hi)}")
        if not 0 <= self.colour_offset <= 255:
            raise PvbenchError(f"augmentation 'colour_offset' must be in [0, 255] levels, got {self.colour_offset!r}")
        if not 0 <= self.rotation_deg <= 180:
            raise PvbenchError(f"augmentation 'rotation_deg' must be in [0, 180], got {self.rotation_deg!r}")

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any]) -> AugmentConfig:
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in raw.items()})


NO_AUGMENT = AugmentConfig(enabled=False)


def _rotation_scale(angle_deg: float, scale: float, centre: np.ndarray) -> np.ndarray:
    """2x3 affine: rotate by ``angle_deg`` and scale about ``centre`` (x, y)."""
    return cv2.getRotationMatrix2D((float(centre[0]), float(centre[1])), float(angle_deg), float(scale))


def _place_interval(lo: float, hi: float, size: int) -> tuple[float, float]:
    """Range of shifts ``t`` that put ``[lo, hi]`` inside ``[0, size - 1]`` (or ``[0, size-1]`` inside it)."""
    a, b = -lo, size - 1 - hi
    return (a, b) if a <= b else (b, a)


def augment_sample(
    rgb: np.ndarray,
    labels: np.ndarray,
    keypoints: np.ndarray,
    anchor: int,
    crop_hw: tuple[int, int] | None,
    config: AugmentConfig,
    rng: np.random.Generator,
    fill_rgb: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rotate, rescale and crop an image with its label map and keypoints; blur; jitter colours.

    Args:
        rgb: ``(H, W, 3)`` uint8 image (already at the input scale).
        labels: ``(H, W)`` uint8 label map (0 = background, ``c + 1`` = object ``c``).
        keypoints: ``(C, K, 2)`` keypoints ``(x, y)`` in the same pixels.
        anchor: the object ``c`` whose visible mask the rotation and the crop follow.
        crop_hw: output ``(h, w)``; None keeps ``(H, W)``.
        config: :class:`AugmentConfig` (``enabled=False``: centred crop, nothing else).
        rng: the sample's generator.
        fill_rgb: colour for the area outside the image.

    Returns:
        ``(rgb (h, w, 3) float32 in 0..255, labels (h, w) uint8, keypoints (C, K, 2)
        float64, affine (2, 3))`` where ``affine`` maps input pixels to output pixels.
    """
    h_in, w_in = labels.shape
    ch, cw = crop_hw if crop_hw is not None else (h_in, w_in)
    ys, xs = np.nonzero(labels == anchor + 1)
    if len(xs) == 0:  # nothing visible: centre on the image
        xs, ys = np.array([w_in / 2 - 0.5]), np.array([h_in / 2 - 0.5])
    centre = np.array([xs.mean(), ys.mean()])
    pts = np.stack([xs, ys], axis=-1).astype(np.float64)
    whole_image = (ch, cw) == (h_in, w_in)
    if config.enabled:
        angle = rng.uniform(-config.rotation_deg, config.rotation_deg)
        cropping = rng.random() < config.crop_prob
        scale = rng.uniform(*config.scale_range) if cropping else 1.0
    else:
        angle, cropping, scale = 0.0, False, 1.0
    m = _rotation_scale(angle, scale, centre)
    moved = pts @ m[:, :2].T + m[:, 2]
    if whole_image and not cropping:
        shift = np.zeros(2)
    elif config.enabled:
        ix = _place_interval(moved[:, 0].min(), moved[:, 0].max(), cw)
        iy = _place_interval(moved[:, 1].min(), moved[:, 1].max(), ch)
        shift = np.array([rng.uniform(*ix), rng.uniform(*iy)])
    else:  # centre the anchor's box in the crop
        box_c = (moved.min(axis=0) + moved.max(axis=0)) / 2
        shift = np.array([(cw - 1) / 2, (ch - 1) / 2]) - box_c
    m = m.copy()
    m[:, 2] += shift
    out_rgb = cv2.warpAffine(rgb, m, (cw, ch), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=tuple(float(v) for v in fill_rgb))
    out_labels = cv2.warpAffine(labels, m, (cw, ch), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=0)
    out_kp = keypoints @ m[:, :2].T + m[:, 2]
    img = out_rgb.astype(np.float32)
    if config.enabled:
        img = _photometric(img, config, rng)
    return img, out_labels, out_kp, m


def _photometric(img: np.ndarray, config: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Blur (with ``blur_prob``), the strong colour jitter (with ``colour_prob``), then contrast about the mean
    grey and brightness, clipped to 0..255."""
    if rng.random() < config.blur_prob:
        img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(*config.blur_sigma)))
    if config.colour_prob > 0 and rng.random() < config.colour_prob:  # at 0 nothing is drawn
        img = colour_jitter(img, config, rng)
    contrast = rng.uniform(*config.contrast)
    brightness = rng.uniform(*config.brightness)
    img = (img - img.mean()) * contrast + img.mean()
    return np.clip(img * brightness, 0.0, 255.0)


#: luma weights of the grey a saturation change scales about (ITU-R BT.601)
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)


def colour_jitter(img: np.ndarray, config: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """``img`` (h, w, 3) float32 RGB in 0..255: saturation scaled about each pixel's grey by a factor uniform in
    ``config.saturation``, then each channel times its own gain uniform in ``config.colour_gain`` plus its own
    offset uniform in +-``config.colour_offset``, clipped to 0..255."""
    sat = np.float32(rng.uniform(*config.saturation))
    gain = rng.uniform(*config.colour_gain, 3).astype(np.float32)
    offset = rng.uniform(-config.colour_offset, config.colour_offset, 3).astype(np.float32)
    grey = img @ _LUMA
    out = grey[..., None] + (img - grey[..., None]) * sat
    return np.clip(out * gain + offset, 0.0, 255.0)




def augment_object_crop(
    rgb: np.ndarray,
    labels: np.ndarray,
    keypoints: np.ndarray,
    centre: np.ndarray,
    extent: float,
    crop: CropSpec,
    config: AugmentConfig,
    rng: np.random.Generator,
    fill_rgb: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """An object-centric crop (:mod:`pvbench.pvnet.crops`) with jitter, blur and colour.

    The anchor object's centre ``centre`` and projected diameter ``extent``
    (image pixels) fix the crop; with augmentation on, its scale is jittered by
    a factor uniform in ``config.crop_scale_range``, it is rotated by up to
    ``config.rotation_deg`` about the centre and shifted by up to
    ``config.crop_shift`` of the crop side per axis (the error a first pass
    makes in finding the object), or, with probability
    ``config.background_crops``, centred at a random point of the image
    instead (a negative for the whole-image pass), then blurred and colour-jittered as
    :func:`augment_sample` does. Returns the same tuple as :func:`augment_sample`.
    """
    if config.enabled:
        mult = rng.uniform(*config.crop_scale_range)
        angle = rng.uniform(-config.rotation_deg, config.rotation_deg)
        shift = rng.uniform(-config.crop_shift * crop.size, config.crop_shift * crop.size, 2)
        if config.background_crops > 0 and rng.random() < config.background_crops:  # a negative
            h, w = rgb.shape[:2]
            centre = rng.uniform((0.0, 0.0), (w - 1.0, h - 1.0))
    else:
        mult, angle, shift = 1.0, 0.0, np.zeros(2)
    m, s = crop_affine(centre, extent, crop, mult, angle, shift)
    img = warp_image(rgb, m, s, crop.size, fill_rgb)
    out_labels = warp_labels(labels, m, crop.size)
    out_kp = apply_affine(keypoints, m)
    if config.enabled:
        img = _photometric(img, config, rng)
    return img, out_labels, out_kp, m
