r"""Object-centric crops: the object at a fixed scale in a small network input.

Two-stage pose estimators first find the object in the whole image and then
run on a crop in which the object always has the same size. pvbench's crop is
*one* similarity map from image pixels to crop pixels, applied to the image
(bilinear, after an area pre-shrink so that a large object does not alias), to
label maps (nearest) and to points (exactly):

.. math::

    x_{crop} = s\,R(a)\,(x - c) + \tfrac{S - 1}{2} + d,
    \qquad s = m\,\frac{f\,S}{e}

* ``c``: the object's centre in the image (the projection of its model
  origin, keypoint 0);
* ``e``: its *projected diameter* in image pixels, ``f_px * diameter / z``
  with ``z`` its distance along the optical axis and ``f_px`` the mean focal
  length: unlike the box of its silhouette it does not depend on the
  viewpoint, so a view of the object always has the same size in the crop;
* ``S``: the crop side, ``f``: the fraction of it the diameter spans
  (:class:`CropSpec`), ``m``, ``a``, ``d``: a training sample's scale jitter,
  in-plane rotation and shift (1, 0, 0 at inference).

Training draws ``c`` and ``e`` from the ground truth; inference from a first
pass over the whole image (:mod:`pvbench.pvnet.predict`). Pixel conventions are
those of :mod:`pvbench.pvnet.data` (integer coordinates are pixel centres).

Example:
    >>> spec = CropSpec(size=64, object_fraction=0.5)
    >>> m, s = crop_affine(np.array([320.0, 240.0]), 64.0, spec)
    >>> apply_affine(np.array([[320.0, 240.0], [352.0, 240.0]]), m).tolist()
    [[31.5, 31.5], [47.5, 31.5]]
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np

from pvbench.errors import PvbenchError

__all__ = [
    "CropSpec",
    "apply_affine",
    "crop_affine",
    "first_pass_scale",
    "invert_affine",
    "projected_diameter",
    "warp_image",
    "warp_labels",
]


@dataclass(frozen=True)
class CropSpec:
    """Size of an object-centric crop and of the object in it.

    Attributes:
        size: crop side ``S`` in pixels (a multiple of 8).
        object_fraction: the object's projected diameter spans this fraction of ``S``.
    """

    size: int = 96
    object_fraction: float = 0.6

    def __post_init__(self) -> None:
        if not isinstance(self.size, int) or self.size < 16 or self.size % 8:
            raise PvbenchError(f"crop size must be an integer multiple of 8 of at least 16, got {self.size!r}")
        if not 0.05 <= self.object_fraction <= 2.0:
            raise PvbenchError(f"crop object_fraction must be in [0.05, 2], got {self.object_fraction!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any]) -> CropSpec:
        return cls(size=int(raw["size"]), object_fraction=float(raw["object_fraction"]))


def projected_diameter(K: np.ndarray, diameter: float, z: float) -> float:
    """The object's diameter in image pixels at distance ``z`` (same unit as ``diameter``)."""
    f = 0.5 * (float(K[0, 0]) + float(K[1, 1]))
    return f * float(diameter) / max(float(z), 1e-9)


def first_pass_scale(spec: CropSpec, diameters: np.ndarray) -> float:
    """The whole-image scale at which objects of the median ``diameters`` (image pixels) get their crop size.

    Rounded to 4 decimals and clipped to [0.05, 2]; 0.5 when there is no diameter.
    """
    d = np.asarray(diameters, np.float64)
    d = d[np.isfinite(d) & (d > 0)]
    if len(d) == 0:
        return 0.5
    return float(np.clip(round(spec.object_fraction * spec.size / float(np.median(d)), 4), 0.05, 2.0))


def crop_affine(
    centre: np.ndarray,
    extent: float,
    spec: CropSpec,
    scale_mult: float = 1.0,
    angle_deg: float = 0.0,
    shift: np.ndarray | tuple[float, float] = (0.0, 0.0),
) -> tuple[np.ndarray, float]:
    """The 2x3 map from image pixels to crop pixels, and its scale ``s``.

    Args:
        centre: ``(x, y)`` object centre in the image.
        extent: projected diameter in image pixels (:func:`projected_diameter`).
        spec: :class:`CropSpec`.
        scale_mult, angle_deg, shift: training jitter (``m``, ``a`` in degrees, ``d`` in crop pixels).
    """
    if not (math.isfinite(extent) and extent > 0):
        raise PvbenchError(f"object extent must be a positive number of pixels, got {extent!r}")
    s = spec.object_fraction * spec.size * float(scale_mult) / float(extent)
    a = math.radians(angle_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]) * s
    half = (spec.size - 1) / 2.0
    t = np.array([half, half]) + np.asarray(shift, np.float64) - rot @ np.asarray(centre, np.float64)
    return np.concatenate([rot, t[:, None]], axis=1), s


def apply_affine(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``(..., 2)`` points through a 2x3 affine map."""
    return np.asarray(points, np.float64) @ m[:, :2].T + m[:, 2]


def invert_affine(m: np.ndarray) -> np.ndarray:
    """The inverse 2x3 map (crop pixels -> image pixels)."""
    return cv2.invertAffineTransform(np.asarray(m, np.float64))


def warp_image(rgb: np.ndarray, m: np.ndarray, s: float, size: int, fill_rgb: tuple[float, float, float]) -> np.ndarray:
    """The crop of an ``(H, W, 3)`` image, float32 in 0..255.

    A map that shrinks by more than 0.8 first shrinks the image with
    ``cv2.INTER_AREA`` (box filtering) so the bilinear warp does not alias.
    """
    flags = dict(flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=tuple(float(v) for v in fill_rgb))
    if s < 0.8:
        small = cv2.resize(rgb, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        # image pixel x -> small pixel (x + 0.5) s' - 0.5, with the actual per-axis factors
        fx = small.shape[1] / rgb.shape[1]
        fy = small.shape[0] / rgb.shape[0]
        pre = np.array([[fx, 0.0, 0.5 * fx - 0.5], [0.0, fy, 0.5 * fy - 0.5], [0.0, 0.0, 1.0]])
        m = (np.vstack([m, [0.0, 0.0, 1.0]]) @ np.linalg.inv(pre))[:2]
        rgb = small
    return cv2.warpAffine(rgb, m, (size, size), **flags).astype(np.float32)


def warp_labels(labels: np.ndarray, m: np.ndarray, size: int, fill: float = 0,
                size_wh: tuple[int, int] | None = None) -> np.ndarray:
    """The crop of a label map (nearest neighbour; ``fill`` outside the image).

    ``size_wh`` gives another output size than ``size x size`` (a crop's map warped back into its image).
    """
    return cv2.warpAffine(labels, np.asarray(m, np.float64), size_wh or (size, size), flags=cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=fill)
