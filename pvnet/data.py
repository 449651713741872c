r"""Training data for the PVNet variants: a torch Dataset over a BOP / pvbench split.

Conventions (the same as :mod:`pvbench.pvnet.losses`):

* Pixel ``(row i, column j)`` sits at ``(x, y) = (j, i)``; integer coordinates
  are pixel centres (OpenCV). Keypoints are ``(x, y)`` = (column, row).
* The vector label of keypoint ``k`` of object ``c`` at an object pixel ``p``
  is the unit vector ``(k - p) / |k - p|`` in channels
  ``(2K c + 2k, 2K c + 2k + 1)``; zero outside the object's mask (and at a
  pixel that is exactly the keypoint).
* ``K`` counts every keypoint: the centre (row 0 of
  :meth:`~pvbench.dataset.reader.BopDataset.keypoints_2d`) plus the FPS ones,
  9 by default, as :class:`~pvbench.pvnet.networks.NetConfig`'s ``num_keypoints``.

Scale (one rule for training and inference)
-------------------------------------------
A model is trained and run at an *input scale* ``s`` (:class:`InputSpec`): an
``W x H`` image becomes ``round(W s) x round(H s)`` (:func:`resize_image`,
``cv2.INTER_AREA`` when shrinking), and a point maps as ``u' = (u + 0.5) s - 0.5``
per axis (:func:`to_input_pixels`; :meth:`pvbench.geometry.camera.Camera.resized`
maps ``K`` the same way). Training takes fixed-size crops of that resized image
(:class:`PoseDataset`); inference runs the fully convolutional network on the
whole resized image, padded at the bottom / right to a multiple of 8
(:func:`prepare_input`), and maps predicted pixels back with
:meth:`PreparedInput.to_original`. Objects have the same pixel size in both.

The image normalisation (``(rgb / 255 - mean) / std``, ImageNet's statistics by
default) is part of :class:`InputSpec` and is stored in every checkpoint.
Padding and the area a crop takes from outside the image are zero after
normalisation (the mean colour).

Augmentation (rotation, rescale and crop, blur, colour; seeded per sample) is
:mod:`pvbench.pvnet.augment`.

Objects per model
-----------------
The default is one target object per model, as PVNet trains (``mask`` a bool
``(H, W)`` map, ``keypoints_2d`` ``(K, 2)``). Several objects in one model
(CoS-PVNet's ``K x 2 x C`` output) are supported: ``mask`` is then an int64
label map (0 background, ``c + 1`` object ``c`` in the order given),
``vertex`` ``(2KC, H, W)`` and ``keypoints_2d`` ``(C, K, 2)`` (zeros for an
object absent from the image, whose mask is empty so no loss sees them); the
crop is anchored on one of the present objects chosen at random. Per object,
the instance with the most visible pixels is the target; further instances of
the same object in an image are labelled background (LINEMOD / LM-O have one
instance per object).

Example:
    >>> spec = InputSpec(input_scale=0.25)
    >>> resized_size(640, 480, spec)
    (160, 120)
    >>> to_input_pixels(np.array([[325.2611, 242.04899]]), (480, 640), (120, 160)).round(3).tolist()
    [[80.94, 60.137]]
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from pvbench.dataset.reader import BopDataset
from pvbench.errors import PvbenchError
from pvbench.geometry.camera import Camera

from .augment import NO_AUGMENT, AugmentConfig, augment_object_crop, augment_sample
from .crops import CropSpec, projected_diameter, warp_labels

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "AugmentConfig",
    "InputSpec",
    "PoseDataset",
    "PreparedInput",
    "augment_sample",
    "batch_vector_field",
    "describe_items",
    "normalize_image",
    "prepare_input",
    "resize_image",
    "resize_bit_masks",
    "resize_label_map",
    "resized_size",
    "to_input_pixels",
    "to_original_pixels",
    "vector_field",
]

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)
#: The network's output stride: inputs are padded to a multiple of it.
PAD_MULTIPLE = 8
#: Objects per model whose amodal masks a sample can hold (one bit each of a uint8 map).
AMODAL_MAX_OBJECTS = 8


# --- scale and normalisation ---------------------------------------------------------


@dataclass(frozen=True)
class InputSpec:
    """How an image becomes a network input; stored in the checkpoint.

    Attributes:
        input_scale: ``s``, the factor images are resized by (0.25: 640x480 -> 160x120).
        mean, std: per-channel RGB statistics in [0, 1] units.
        pad_multiple: inference inputs are padded to a multiple of this.
    """

    input_scale: float = 1.0
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    pad_multiple: int = PAD_MULTIPLE

    def __post_init__(self) -> None:
        if not (isinstance(self.input_scale, (int, float)) and 0 < self.input_scale <= 4):
            raise PvbenchError(f"input scale must be in (0, 4], got {self.input_scale!r}")
        if len(self.mean) != 3 or len(self.std) != 3 or not all(s > 0 for s in self.std):
            raise PvbenchError(f"normalisation needs 3 means and 3 positive stds, got {self.mean}, {self.std}")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON values."""
        return {"input_scale": float(self.input_scale), "mean": list(map(float, self.mean)),
                "std": list(map(float, self.std)), "pad_multiple": int(self.pad_multiple)}

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any]) -> InputSpec:
        """Inverse of :meth:`to_dict`."""
        return cls(float(raw["input_scale"]), tuple(float(v) for v in raw["mean"]),  # type: ignore[arg-type]
                   tuple(float(v) for v in raw["std"]), int(raw.get("pad_multiple", PAD_MULTIPLE)))  # type: ignore[arg-type]

    def fill_rgb(self) -> tuple[float, float, float]:
        """The uint8-range RGB colour that normalises to zero (padding / outside the image)."""
        return tuple(255.0 * m for m in self.mean)  # type: ignore[return-value]


def resized_size(width: int, height: int, spec: InputSpec | float) -> tuple[int, int]:
    """``(width', height')`` of an image resized by ``spec.input_scale`` (at least 1)."""
    s = spec.input_scale if isinstance(spec, InputSpec) else float(spec)
    return max(1, int(round(width * s))), max(1, int(round(height * s)))


def resize_image(rgb: np.ndarray, spec: InputSpec | float) -> np.ndarray:
    """``(H, W, 3)`` uint8 -> ``(round(H s), round(W s), 3)`` uint8 (area filter when shrinking)."""
    h, w = rgb.shape[:2]
    w2, h2 = resized_size(w, h, spec)
    if (w2, h2) == (w, h):
        return rgb
    interp = cv2.INTER_AREA if w2 < w else cv2.INTER_LINEAR
    return cv2.resize(rgb, (w2, h2), interpolation=interp)


def resize_label_map(labels: np.ndarray, size_wh: tuple[int, int], num_classes: int) -> np.ndarray:
    """Resize an integer label map ``(H, W)`` (0 = background, ``1..C`` objects) to ``size_wh``.

    Each class's indicator is area-resized and a pixel takes the class covering
    most of it when that covers at least half of it, else background.
    """
    h, w = labels.shape
    if (w, h) == tuple(size_wh):
        return labels.astype(np.uint8)
    interp = cv2.INTER_AREA if size_wh[0] < w else cv2.INTER_LINEAR
    best = np.zeros((size_wh[1], size_wh[0]), np.float32)
    out = np.zeros((size_wh[1], size_wh[0]), np.uint8)
    for c in range(1, num_classes + 1):
        frac = cv2.resize((labels == c).astype(np.float32), tuple(size_wh), interpolation=interp)
        take = (frac >= 0.5) & (frac > best)
        out[take] = c
        best = np.maximum(best, frac)
    return out


def resize_bit_masks(bits: np.ndarray, size_wh: tuple[int, int], num_classes: int) -> np.ndarray:
    """Resize masks kept as bits of a ``(H, W)`` uint8 map (bit ``c``: object ``c``; they may overlap) to
    ``size_wh``: each bit's mask is area-resized and kept where it covers at least half of a pixel."""
    h, w = bits.shape
    if (w, h) == tuple(size_wh):
        return bits.astype(np.uint8)
    interp = cv2.INTER_AREA if size_wh[0] < w else cv2.INTER_LINEAR
    out = np.zeros((size_wh[1], size_wh[0]), np.uint8)
    for c in range(num_classes):
        frac = cv2.resize(((bits >> c) & 1).astype(np.float32), tuple(size_wh), interpolation=interp)
        out[frac >= 0.5] |= np.uint8(1 << c)
    return out


def to_input_pixels(points: np.ndarray, original_hw: tuple[int, int], input_hw: tuple[int, int]) -> np.ndarray:
    """Original-image pixels ``(..., 2)`` ``(x, y)`` -> network-input pixels: ``u' = (u + 0.5) s - 0.5``."""
    sx, sy = input_hw[1] / original_hw[1], input_hw[0] / original_hw[0]
    pts = np.asarray(points, dtype=np.float64)
    return np.stack([(pts[..., 0] + 0.5) * sx - 0.5, (pts[..., 1] + 0.5) * sy - 0.5], axis=-1)


def to_original_pixels(points: np.ndarray, original_hw: tuple[int, int], input_hw: tuple[int, int]) -> np.ndarray:
    """Inverse of :func:`to_input_pixels`: ``u = (u' + 0.5) / s - 0.5``."""
    sx, sy = input_hw[1] / original_hw[1], input_hw[0] / original_hw[0]
    pts = np.asarray(points, dtype=np.float64)
    return np.stack([(pts[..., 0] + 0.5) / sx - 0.5, (pts[..., 1] + 0.5) / sy - 0.5], axis=-1)


def normalize_image(rgb: np.ndarray, spec: InputSpec) -> Tensor:
    """``(H, W, 3)`` uint8 (or float in 0..255) RGB -> ``(3, H, W)`` float32 ``(rgb/255 - mean) / std``."""
    x = torch.from_numpy(np.ascontiguousarray(rgb, dtype=np.float32)).permute(2, 0, 1) / 255.0
    mean = torch.tensor(spec.mean, dtype=torch.float32).view(3, 1, 1)
    std = torch.tensor(spec.std, dtype=torch.float32).view(3, 1, 1)
    return (x - mean) / std


def _pad_amount(size: int, multiple: int) -> int:
    return -size % multiple


@dataclass(frozen=True)
class PreparedInput:
    """A network input made from a full image by :func:`prepare_input`.

    Attributes:
        image: ``(1, 3, Hp, Wp)`` float32, ``Hp``, ``Wp`` multiples of ``spec.pad_multiple``.
        original_hw: ``(H, W)`` of the source image.
        input_hw: ``(h, w)`` after resizing, before padding (the valid region
            is ``image[..., :h, :w]``).
        spec: the :class:`InputSpec` used.
    """

    image: Tensor
    original_hw: tuple[int, int]
    input_hw: tuple[int, int]
    spec: InputSpec

    def to_original(self, points: np.ndarray | Tensor) -> np.ndarray:
        """Network-input pixels ``(..., 2)`` ``(x, y)`` -> original-image pixels (float64 numpy)."""
        if isinstance(points, Tensor):
            points = points.detach().cpu().double().numpy()
        return to_original_pixels(points, self.original_hw, self.input_hw)

    def to_input(self, points: np.ndarray) -> np.ndarray:
        """Original-image pixels ``(..., 2)`` -> network-input pixels."""
        return to_input_pixels(points, self.original_hw, self.input_hw)

    def camera(self, camera: Camera) -> Camera:
        """The camera of the network input (``camera.resized`` to ``input_hw``)."""
        return camera.resized(self.input_hw[1], self.input_hw[0])

    def unpad(self, t: Tensor) -> Tensor:
        """``(..., Hp, Wp)`` -> ``(..., h, w)``: drop the padding of an output map."""
        return t[..., : self.input_hw[0], : self.input_hw[1]]


def prepare_input(rgb: np.ndarray, spec: InputSpec, device: torch.device | str | None = None) -> PreparedInput:
    """The inference input of a whole image: resize by ``s``, normalise, pad to a multiple of 8.

    The same resize and normalisation as training (:class:`PoseDataset`); the
    padding (bottom and right, zero = the mean colour) moves no pixel.

    Args:
        rgb: ``(H, W, 3)`` uint8 RGB, e.g. ``Sample.rgb``.
        spec: the checkpoint's :class:`InputSpec`.

    Example:
        >>> p = prepare_input(np.zeros((480, 640, 3), np.uint8), InputSpec(0.25))
        >>> tuple(p.image.shape), p.input_hw
        ((1, 3, 120, 160), (120, 160))
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise PvbenchError(f"expected an (H, W, 3) RGB image, got shape {rgb.shape}")
    small = resize_image(rgb, spec)
    x = normalize_image(small, spec)
    h, w = small.shape[:2]
    ph, pw = _pad_amount(h, spec.pad_multiple), _pad_amount(w, spec.pad_multiple)
    if ph or pw:
        x = torch.nn.functional.pad(x, (0, pw, 0, ph))
    x = x.unsqueeze(0)
    if device is not None:
        x = x.to(device)
    return PreparedInput(x, (rgb.shape[0], rgb.shape[1]), (h, w), spec)


# --- vector-field labels ---------------------------------------------------------------


def vector_field(mask: Tensor, keypoints_2d: Tensor) -> Tensor:
    """Unit vectors from every mask pixel to every keypoint.

    Args:
        mask: ``(..., H, W)`` bool (or 0/1) object pixels.
        keypoints_2d: ``(..., K, 2)`` keypoints ``(x, y)`` in the same pixels,
            with the same leading dimensions as ``mask``.

    Returns:
        ``(..., 2K, H, W)`` float32 (or the keypoints' floating dtype):
        channels ``(2k, 2k + 1)`` = ``(x, y)`` of ``(k - p) / |k - p|``; zero
        outside the mask and where ``p = k``.

    Example:
        >>> m = torch.zeros(3, 4, dtype=torch.bool); m[1, 0] = True
        >>> vector_field(m, torch.tensor([[3.0, 1.0]]))[:, 1, 0].tolist()
        [1.0, 0.0]
    """
    h, w = mask.shape[-2:]
    dtype = keypoints_2d.dtype if keypoints_2d.is_floating_point() else torch.float32
    ys, xs = torch.meshgrid(
        torch.arange(h, device=mask.device, dtype=dtype),
        torch.arange(w, device=mask.device, dtype=dtype),
        indexing="ij",
    )
    kp = keypoints_2d.to(device=mask.device, dtype=dtype)
    dx = kp[..., :, 0, None, None] - xs  # (..., K, H, W)
    dy = kp[..., :, 1, None, None] - ys
    # at p = k, dx = dy = 0 and the clamped inverse gives the zero vector
    scale = torch.sqrt(dx * dx + dy * dy).clamp_min_(1e-12).reciprocal_()
    scale *= mask.to(dtype).unsqueeze(-3)  # (..., K, H, W): 1 / |k - p| on the mask, 0 elsewhere
    field = torch.stack([dx * scale, dy * scale], dim=-3)  # (..., K, 2, H, W)
    return field.flatten(-4, -3)


def batch_vector_field(mask: Tensor, keypoints_2d: Tensor, num_classes: int) -> Tensor:
    """The ``vertex`` label of a batch from its ``mask`` and ``keypoints_2d``.

    Args:
        mask: ``(B, H, W)`` bool (``C = 1``) or an integer label map (``C > 1``).
        keypoints_2d: ``(B, K, 2)`` (``C = 1``) or ``(B, C, K, 2)``.
        num_classes: ``C``.

    Returns:
        ``(B, 2KC, H, W)`` float32, object-major channels as the network's ``vertex``.
    """
    if num_classes == 1:
        m = mask if mask.dtype == torch.bool else mask == 1
        return vector_field(m, keypoints_2d.float())
    ids = torch.arange(1, num_classes + 1, device=mask.device).view(1, num_classes, 1, 1)
    per_object = mask.long().unsqueeze(1) == ids  # (B, C, H, W)
    field = vector_field(per_object, keypoints_2d.float())  # (B, C, 2K, H, W)
    return field.flatten(1, 2)


# --- the dataset ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Item:
    """One training image: its label index and, per object, the target's gt_id (or -1)."""

    label_index: int
    gt_ids: tuple[int, ...]


class PoseDataset(Dataset):
    """Images of one (or several) objects from a BOP / pvbench split, with PVNet labels.

    Args:
        source: a :class:`~pvbench.dataset.reader.BopDataset`.
        obj_ids: the objects the model predicts (one by default; ``C`` in order).
        spec: :class:`InputSpec` (scale and normalisation).
        crop_hw: training crop ``(h, w)`` at the input scale; None = the whole
            resized image padded to a multiple of 8 (evaluation-style).
        augment: :class:`AugmentConfig`, or None for none.
        num_keypoints: ``K`` including the centre (9 = centre + 8 FPS points).
        seed: base seed of the per-sample generators.
        with_vertex: add the ``vertex`` label (the trainer leaves it out and
            computes it on the device with :func:`batch_vector_field`).
        cache: keep the decoded, resized images in memory.
        min_visible_pixels: an image counts for an object when its visible mask
            has at least this many pixels at full resolution.
        object_crop: :class:`~pvbench.pvnet.crops.CropSpec`: train on
            object-centric crops (the object at a fixed size whatever its
            distance; ``spec``'s scale then plays no part and ``crop_hw`` must
            be the crop's square); None: crops of the image at ``spec``'s scale.
        amodal: add the ``amodal`` label, each object's whole silhouette
            (BOP's ``mask``, hidden parts included), warped as the image is.

    ``dataset[i]`` is a dict: ``image`` ``(3, h, w)`` float32; ``mask``
    ``(h, w)`` bool (``C = 1``) or int64 label map; ``keypoints_2d`` ``(K, 2)``
    or ``(C, K, 2)`` float32 (input pixels); ``vertex`` ``(2KC, h, w)``
    float32 (with ``with_vertex``); ``amodal`` ``(C, h, w)`` bool (with
    ``amodal``); ``index`` int.

    Raises:
        PvbenchError: when no image shows any of the objects.
    """

    def __init__(
        self,
        source: BopDataset,
        obj_ids: Sequence[int],
        spec: InputSpec,
        crop_hw: tuple[int, int] | None = None,
        augment: AugmentConfig | None = None,
        *,
        num_keypoints: int = 9,
        seed: int = 0,
        with_vertex: bool = True,
        cache: bool = False,
        min_visible_pixels: int = 20,
        object_crop: CropSpec | None = None,
        amodal: bool = False,
    ) -> None:
        if not obj_ids:
            raise PvbenchError("no objects to train on")
        if len(set(obj_ids)) != len(obj_ids):
            raise PvbenchError(f"objects listed twice: {list(obj_ids)}")
        if num_keypoints < 2:
            raise PvbenchError(f"num_keypoints counts the centre and at least one FPS point, got {num_keypoints}")
        self.source = source
        self.obj_ids = tuple(int(i) for i in obj_ids)
        self.spec = spec
        self.crop_hw = None if crop_hw is None else (int(crop_hw[0]), int(crop_hw[1]))
        self.augment = augment or NO_AUGMENT
        self.num_keypoints = int(num_keypoints)
        self.seed = int(seed)
        self.with_vertex = with_vertex
        self.cache = cache
        self.min_visible_pixels = int(min_visible_pixels)
        self.object_crop = object_crop
        self.amodal = bool(amodal)
        if self.amodal and len(self.obj_ids) > AMODAL_MAX_OBJECTS:
            raise PvbenchError(f"amodal masks are kept for at most {AMODAL_MAX_OBJECTS} objects per model, "
                               f"got {len(self.obj_ids)}")
        if object_crop is not None:
            if self.crop_hw is None:
                self.crop_hw = (object_crop.size, object_crop.size)
            if self.crop_hw != (object_crop.size, object_crop.size):
                raise PvbenchError(f"object-centric crops are {object_crop.size}x{object_crop.size}, "
                                   f"but the training crop is {self.crop_hw[0]}x{self.crop_hw[1]}")
        self.epoch = 0
        self._cache: dict[int, tuple] = {}
        self.items = self._select_items()
        if not self.items:
            names = ", ".join(f"'{source.models.info(i).name}' (id {i})" if i in source.models else f"id {i}"
                              for i in self.obj_ids)
            have = ", ".join(
                f"{source.models.info(i).name} ({i})" if i in source.models else str(i) for i in source.object_ids()
            ) or "none"
            raise PvbenchError(
                f"{source.root} split '{source.split}': no image of {names} with at least "
                f"{self.min_visible_pixels} visible pixels ({len(source)} images; objects annotated: {have})"
            )

    @property
    def num_classes(self) -> int:
        return len(self.obj_ids)

    def _select_items(self) -> list[_Item]:
        items = []
        for li, lab in enumerate(self.source.labels):
            gt_ids = []
            for obj in self.obj_ids:
                best, best_px = -1, -1
                for g, t in enumerate(lab.targets):
                    if t.obj_id != obj:
                        continue
                    # px_count_all == 0: no scene_gt_info.json (plain BOP), so count on load.
                    px = t.px_count_visib if t.px_count_all > 0 else self.min_visible_pixels
                    if px >= self.min_visible_pixels and px > best_px:
                        best, best_px = g, px
                gt_ids.append(best)
            if any(g >= 0 for g in gt_ids):
                items.append(_Item(li, tuple(gt_ids)))
        return items

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch's augmentation draws (call before iterating)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def projected_diameters(self) -> np.ndarray:
        """Every target's projected diameter in full-resolution pixels (from the labels, no image read)."""
        out = []
        for item in self.items:
            lab = self.source.labels[item.label_index]
            for g in item.gt_ids:
                if g >= 0:
                    t = lab.targets[g]
                    out.append(projected_diameter(lab.camera.K, self.source.models.info(t.obj_id).diameter,
                                                  t.T_m2c[2, 3]))
        return np.array(out)

    def _decoded(self, index: int) -> tuple:
        """``rgb`` (h, w, 3) uint8, label map (h, w) uint8, keypoints (C, K, 2) float64,
        projected diameters (C,) (0 for an absent object) and the amodal masks as bits
        (h, w) uint8 (bit ``c``: object ``c``; None without ``amodal``): resized to the
        input scale, or at full resolution for object-centric crops."""
        if index in self._cache:
            return self._cache[index]
        item = self.items[index]
        lab = self.source.labels[item.label_index]
        sample = self.source.load(lab, depth=False)
        h, w = sample.rgb.shape[:2]
        labels = np.zeros((h, w), np.uint8)
        kps = np.zeros((self.num_classes, self.num_keypoints, 2))
        extents = np.zeros(self.num_classes)
        bits = np.zeros((h, w), np.uint8) if self.amodal else None
        for c, g in enumerate(item.gt_ids):
            if g < 0:
                continue
            labels[sample.masks_visib[g] & (labels == 0)] = c + 1
            if bits is not None:
                bits[sample.masks[g]] |= np.uint8(1 << c)
            kps[c] = self.source.keypoints_2d(lab, g, self.num_keypoints - 1)
            t = lab.targets[g]
            extents[c] = projected_diameter(lab.camera.K, self.source.models.info(t.obj_id).diameter, t.T_m2c[2, 3])
        rgb = sample.rgb
        if self.object_crop is None:
            rgb = resize_image(sample.rgb, self.spec)
            h2, w2 = rgb.shape[:2]
            labels = resize_label_map(labels, (w2, h2), self.num_classes)
            kps = to_input_pixels(kps, (h, w), (h2, w2))
            if bits is not None:
                bits = resize_bit_masks(bits, (w2, h2), self.num_classes)
        out = (rgb, labels, kps, extents, bits)
        if self.cache:
            self._cache[index] = out
        return out

    def rng(self, index: int, epoch: int | None = None) -> np.random.Generator:
        """The generator of sample ``index`` in ``epoch`` (default: the current epoch)."""
        epoch = self.epoch if epoch is None else int(epoch)
        return np.random.default_rng(np.random.SeedSequence([self.seed, epoch, int(index)]))

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Tensor]:
        """Sample ``key``: an index (drawn for the current epoch) or ``(epoch, index)``.

        The pair lets a data-loading worker, which holds its own copy of the
        dataset, draw any epoch's augmentation without :meth:`set_epoch`.
        """
        epoch, index = (int(key[0]), int(key[1])) if isinstance(key, tuple) else (None, int(key))
        rgb, labels, kps, extents, bits = self._decoded(index)
        rng = self.rng(index, epoch)
        present = [c for c, g in enumerate(self.items[index].gt_ids) if g >= 0]
        anchor = present[int(rng.integers(len(present)))] if len(present) > 1 else present[0]
        if self.object_crop is not None:
            img, lab_out, kp_out, m = augment_object_crop(
                rgb, labels, kps, kps[anchor, 0], float(extents[anchor]), self.object_crop, self.augment, rng,
                self.spec.fill_rgb())
            bits_out = None if bits is None else warp_labels(bits, m, self.object_crop.size)
            return self._pack(index, img, lab_out, kp_out, bits_out)
        crop = self.crop_hw
        if crop is None:
            h, w = labels.shape
            crop = (h + _pad_amount(h, self.spec.pad_multiple), w + _pad_amount(w, self.spec.pad_multiple))
            if not self.augment.enabled:  # whole image, padded bottom / right: no warp at all
                img = np.full((*crop, 3), self.spec.fill_rgb(), np.float32)
                img[:h, :w] = rgb
                lab_out = np.zeros(crop, np.uint8)
                lab_out[:h, :w] = labels
                bits_out = None
                if bits is not None:
                    bits_out = np.zeros(crop, np.uint8)
                    bits_out[:h, :w] = bits
                return self._pack(index, img, lab_out, kps, bits_out)
        img, lab_out, kp_out, m = augment_sample(
            rgb, labels, kps, anchor, crop, self.augment, rng, self.spec.fill_rgb()
        )
        bits_out = None if bits is None else warp_labels(bits, m, 0, size_wh=(crop[1], crop[0]))
        return self._pack(index, img, lab_out, kp_out, bits_out)

    def _pack(self, index: int, img: np.ndarray, labels: np.ndarray, kps: np.ndarray,
              bits: np.ndarray | None = None) -> dict[str, Tensor]:
        out: dict[str, Tensor] = {"image": normalize_image(img, self.spec), "index": torch.tensor(index)}
        if bits is not None:
            planes = (bits[None] >> np.arange(self.num_classes, dtype=np.uint8)[:, None, None]) & 1
            out["amodal"] = torch.from_numpy(planes.astype(bool))
        kp = torch.from_numpy(kps.astype(np.float32))
        lab = torch.from_numpy(np.ascontiguousarray(labels))
        if self.num_classes == 1:
            out["mask"] = lab == 1
            out["keypoints_2d"] = kp[0]
        else:
            out["mask"] = lab.long()
            out["keypoints_2d"] = kp
        if self.with_vertex:
            out["vertex"] = batch_vector_field(out["mask"][None], out["keypoints_2d"][None], self.num_classes)[0]
        return out


def describe_items(dataset: PoseDataset) -> dict[str, Any]:
    """Counts for logs: images used, per object."""
    per = {str(o): sum(1 for it in dataset.items if it.gt_ids[c] >= 0) for c, o in enumerate(dataset.obj_ids)}
    return {"images": len(dataset), "per_object": per}

