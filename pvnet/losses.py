r"""Training losses of PVNet, PVNet-VC and CoS-PVNet, as pure functions of tensors.

Notation: ``B`` batch, ``K`` keypoints, ``H x W`` the network input size, ``O``
the object pixels (``mask``), ``n = sum(mask)`` over the whole batch.
Pixel coordinates: ``x`` = column index, ``y`` = row index, in pixels of the
network input (so pixel ``(row i, col j)`` is at ``(x, y) = (j, i)``); vector
fields store ``(x, y)`` of keypoint ``k`` in channels ``(2k, 2k + 1)``.
Masks may be bool or float (a float mask acts as per-pixel weights in the sums
and in ``n``). Every masked loss is 0, never NaN, when ``n = 0``.

Terms (spherical-robot paper sec. III.C eq. 1-7, CoS-PVNet sec. 3.2):

* :func:`vector_loss` (eq. 1-2 of both papers):
  :math:`L_{vec} = \frac1n \sum_{p\in O} \sum_{k} \sum_{d\in\{x,y\}}
  \mathrm{smoothL1}_{\beta=1}(\hat v_k(p)_d - v_k(p)_d)`; summed over the
  2K channels, divided by the object pixel count only (not also by 2K).
* :func:`proxy_voting_loss` (not in either paper; an option of pvbench's
  recipes, off by default): the distance in input pixels from each keypoint
  to the line through each object pixel along its predicted vector,
  :math:`d_k(p) = |\hat v_x (k_y - p_y) - \hat v_y (k_x - p_x)| / \|\hat v\|`,
  smooth-L1 (transition 1 px), summed over the K keypoints and averaged
  over object pixels: the error a pixel's vote makes at the keypoint, so a
  distant pixel's small angular error weighs as much as it moves the vote
  (the differentiable proxy voting loss of Yu et al., 2020).
* :func:`seg_loss` (eq. 3): cross-entropy of the ``C + 1`` logits, mean over
  all ``B H W`` pixels (two-class softmax CE equals the paper's binary CE).
* :func:`vc_confidence_label` (eq. 4-6) and :func:`vc_confidence_loss` (eq. 7):
  :math:`L_{score} = \frac1n \sum_{p\in O}\sum_k (I_e - \hat I_e)^2`.
* :func:`cos_weight_label` and :func:`cos_weight_loss` (CoS-PVNet): label
  :math:`I_e = \cos(\hat v_k(p), v_k(p))`. The paper writes the total loss
  :math:`\lambda_{vec}L_{vec} + \lambda_{sem}L_{sem} + \lambda_e L_e` but gives
  no formula for :math:`L_e` (it spells out only the smooth-L1 :math:`L_{vec}`).
  It reuses the first paper's ``I_e`` / ``L_e`` notation, so the default is that
  paper's L2 with the same normalisation (``norm="l2"``); ``norm="smooth_l1"``
  is the alternative.
* :func:`total_loss`: the weighted sum; the extra term is looked up in the
  variant registry. Neither paper gives values for the weights: all 1.0.

Labels for the confidence terms are computed from the *detached* predicted
vectors: the confidence head learns how good the vectors are, without pulling
the vectors towards whatever makes the confidence easy.

Default ``u_d`` (:data:`DEFAULT_U_D` = 1.0 per pixel): ``I_e = 0.5`` where
``u_d * dis = 1``, i.e. ``dis = 1`` px. Since ``dis = (1 - cos theta) |p - k|``,
a pixel 50 px from its keypoint gets confidence 0.5 at an angular error of
about 11.5 degrees (its ray misses the keypoint by about 10 px), one 100 px away
at about 8 degrees, which is PVNet's voting inlier threshold (cos > 0.99); good
vectors (2-3 degrees) score above 0.9. ``dis`` is in pixels of the network
input, so scale ``u_d`` by ``1 / s`` when the input is resized by ``s``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from pvbench.errors import PvbenchError

from .registry import get_variant

__all__ = [
    "DEFAULT_U_D",
    "LossWeights",
    "cos_weight_label",
    "cos_weight_loss",
    "cos_weight_term",
    "keypoint_cosine",
    "pixel_grid",
    "proxy_voting_loss",
    "seg_loss",
    "split_objects",
    "total_loss",
    "vc_confidence_label",
    "vc_confidence_loss",
    "vc_confidence_term",
    "vector_loss",
]

#: Default coefficient ``u_d`` of eq. 6, in 1 / pixel of the network input.
DEFAULT_U_D = 1.0
_EPS = 1e-12


def pixel_grid(
    height: int, width: int, *, device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Pixel coordinates ``(H, W, 2)``: ``[i, j] = (x, y) = (j, i)``.

    Example:
        >>> pixel_grid(2, 3)[1, 2].tolist()
        [2.0, 1.0]
    """
    ys, xs = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([xs, ys], dim=-1)


def _weights(mask: Tensor, like: Tensor) -> Tensor:
    """Mask ``(B, H, W)`` (bool or float) as float weights of ``like``'s dtype."""
    return mask.to(like.dtype)


#: the pixel count a pixel-averaged loss divides by, from the batch's own; data-parallel training
#: makes it the count over every process's shard (:func:`pvbench.pvnet.distributed.global_pixel_counts`)
PIXEL_COUNT = None


def _masked_pixel_mean(per_pixel: Tensor, mask: Tensor) -> Tensor:
    """``sum(per_pixel * mask) / sum(mask)``, 0 when the mask is empty.

    Args:
        per_pixel: ``(B, H, W)`` per-pixel loss (already summed over channels).
        mask: ``(B, H, W)`` bool or float.
    """
    w = _weights(mask, per_pixel)
    count = w.sum()
    if PIXEL_COUNT is not None:
        count = PIXEL_COUNT(count)
    return (per_pixel * w).sum() / count.clamp_min(_EPS)


def vector_loss(
    pred_vertex: Tensor, gt_vertex: Tensor, mask: Tensor, beta: float = 1.0
) -> Tensor:
    """Smooth-L1 vector-field loss over object pixels (eq. 1-2).

    Args:
        pred_vertex: ``(B, 2K, H, W)`` predicted vectors.
        gt_vertex: ``(B, 2K, H, W)`` unit vectors to the keypoints.
        mask: ``(B, H, W)`` object pixels.
        beta: smooth-L1 transition point (1, as PVNet).

    Returns:
        scalar: sum over object pixels and the 2K channels, divided by the
        number of object pixels; 0 for an empty mask.
    """
    per_elem = F.smooth_l1_loss(pred_vertex, gt_vertex, reduction="none", beta=beta)
    return _masked_pixel_mean(per_elem.sum(dim=1), mask)


def proxy_voting_loss(pred_vertex: Tensor, keypoints_2d: Tensor, mask: Tensor, beta: float = 1.0) -> Tensor:
    """Distance from each keypoint to each object pixel's predicted ray, smooth-L1, over object pixels.

    Args:
        pred_vertex: ``(B, 2K, H, W)`` predicted vectors (any length; only the direction counts).
        keypoints_2d: ``(B, K, 2)`` keypoints ``(x, y)`` in input pixels.
        mask: ``(B, H, W)`` object pixels.
        beta: smooth-L1 transition, in pixels.

    Returns:
        scalar: sum over object pixels and the K keypoints, divided by the
        number of object pixels; 0 for an empty mask.

    Example:
        >>> import torch
        >>> v = torch.zeros(1, 2, 1, 3); v[0, 0] = 1.0   # every pixel points along +x
        >>> kp = torch.tensor([[[5.0, 2.0]]])            # two rows below the pixels' line y = 0
        >>> round(float(proxy_voting_loss(v, kp, torch.ones(1, 1, 3, dtype=torch.bool))), 4)
        1.5
    """
    b, c, h, w = pred_vertex.shape
    v = pred_vertex.reshape(b, c // 2, 2, h, w)
    grid = pixel_grid(h, w, device=pred_vertex.device, dtype=pred_vertex.dtype)
    kp = keypoints_2d.to(pred_vertex.dtype)
    dx = kp[:, :, 0, None, None] - grid[..., 0]  # (B, K, H, W)
    dy = kp[:, :, 1, None, None] - grid[..., 1]
    vx, vy = v[:, :, 0], v[:, :, 1]
    dist = (vx * dy - vy * dx).abs() / (vx * vx + vy * vy + 1e-6).sqrt()
    per_elem = F.smooth_l1_loss(dist, torch.zeros_like(dist), reduction="none", beta=beta)
    return _masked_pixel_mean(per_elem.sum(dim=1), mask)


def seg_loss(seg_logits: Tensor, mask: Tensor) -> Tensor:
    """Cross-entropy averaged over all pixels (eq. 3).

    Args:
        seg_logits: ``(B, C + 1, H, W)`` logits, channel 0 = background.
        mask: ``(B, H, W)``: bool / float object mask (float thresholded at
            0.5) for ``C = 1``, or an integer label map in ``[0, C]``.

    Returns:
        scalar mean over ``B H W`` pixels.
    """
    if mask.is_floating_point():
        target = (mask > 0.5).long()
    else:
        target = mask.long()
    return F.cross_entropy(seg_logits, target)


def amodal_loss(amodal_logits: Tensor, amodal: Tensor) -> Tensor:
    """Binary cross-entropy of each object's amodal-mask logit, averaged over objects and pixels.

    Args:
        amodal_logits: ``(B, C, H, W)`` logits (the network's ``amodal``).
        amodal: ``(B, C, H, W)`` bool: each object's whole silhouette, hidden parts included.
    """
    return F.binary_cross_entropy_with_logits(amodal_logits, amodal.to(amodal_logits.dtype))


def keypoint_cosine(pred_vertex: Tensor, gt_vertex: Tensor) -> Tensor:
    """Cosine between predicted and label vectors per keypoint and pixel.

    Args:
        pred_vertex, gt_vertex: ``(B, 2K, H, W)``.

    Returns:
        ``(B, K, H, W)`` in ``[-1, 1]``; 0 where either vector is zero.
    """
    b, c, h, w = pred_vertex.shape
    p = pred_vertex.reshape(b, c // 2, 2, h, w)
    g = gt_vertex.reshape(b, c // 2, 2, h, w)
    dot = p[:, :, 0] * g[:, :, 0] + p[:, :, 1] * g[:, :, 1]
    # hypot, not .norm(dim=2): the strided 2-element reduction is ~100x slower on CPU
    norms = torch.hypot(p[:, :, 0], p[:, :, 1]) * torch.hypot(g[:, :, 0], g[:, :, 1])
    return (dot / norms.clamp_min(_EPS)).clamp(-1.0, 1.0)


def _keypoint_distance(pixel_xy: Tensor, keypoints_2d: Tensor) -> Tensor:
    """``|p - k|`` ``(B, K, H, W)``.

    ``pixel_xy`` is ``(H, W, 2)`` or ``(B, H, W, 2)``, ``keypoints_2d`` ``(B, K, 2)``.
    """
    if pixel_xy.ndim == 3:
        pixel_xy = pixel_xy.unsqueeze(0)
    diff = pixel_xy[:, None] - keypoints_2d[:, :, None, None, :].to(pixel_xy.dtype)
    return torch.hypot(diff[..., 0], diff[..., 1])


def vc_confidence_label(
    pred_vertex: Tensor,
    gt_vertex: Tensor,
    pixel_xy: Tensor,
    keypoints_2d: Tensor,
    u_d: float = DEFAULT_U_D,
) -> Tensor:
    """Vector-confidence label ``I_e`` of the spherical-robot paper (eq. 4-6).

    ``I_cos = cos(v_hat, v)``, ``dis = sqrt((1 - I_cos)^2 |p - k|^2)``,
    ``I_e = (2 / pi) arctan(1 / (u_d dis))``, which is exactly 1 where
    ``dis = 0`` (the predicted vector points at the keypoint, whatever its
    length, or the pixel is the keypoint). Note ``dis`` is the formula's
    ``(1 - cos) |p - k|``, not the perpendicular distance ``sin * |p - k|`` the
    text describes; a vector pointing away from the keypoint has ``dis = 2|p - k|``.
    Computed without gradient (the predicted vectors are detached).

    Args:
        pred_vertex: ``(B, 2K, H, W)`` predicted vectors.
        gt_vertex: ``(B, 2K, H, W)`` label unit vectors.
        pixel_xy: ``(H, W, 2)`` or ``(B, H, W, 2)`` pixel ``(x, y)``, see :func:`pixel_grid`.
        keypoints_2d: ``(B, K, 2)`` keypoint ``(x, y)`` in the same pixels.
        u_d: coefficient in 1 / pixel (> 0).

    Returns:
        ``(B, K, H, W)`` in ``(0, 1]``, no gradient.
    """
    if not u_d > 0:
        raise PvbenchError(f"u_d must be positive, got {u_d!r}")
    with torch.no_grad():
        cos = keypoint_cosine(pred_vertex.detach(), gt_vertex)
        d2 = _keypoint_distance(pixel_xy, keypoints_2d).to(cos.dtype) ** 2
        dis = torch.sqrt((1.0 - cos) ** 2 * d2)
        # arctan(1 / x) = atan2(1, x) for x >= 0, finite at x = 0.
        label = (2.0 / math.pi) * torch.atan2(torch.ones_like(dis), u_d * dis)
        return torch.where(dis == 0, torch.ones_like(label), label.clamp(0.0, 1.0))


def vc_confidence_loss(pred_conf: Tensor, label: Tensor, mask: Tensor) -> Tensor:
    """Squared error of the vector confidence over object pixels (eq. 7).

    Args:
        pred_conf: ``(B, K, H, W)`` predicted confidence.
        label: ``(B, K, H, W)`` from :func:`vc_confidence_label`.
        mask: ``(B, H, W)`` object pixels.

    Returns:
        scalar: sum over object pixels and K of ``(label - pred)^2``, divided by
        the number of object pixels; 0 for an empty mask.
    """
    return _masked_pixel_mean(((label - pred_conf) ** 2).sum(dim=1), mask)


def cos_weight_label(pred_vertex: Tensor, gt_vertex: Tensor) -> Tensor:
    """CoS-PVNet pixel-weight label ``cos(v_hat_k(p), v_k(p))``, no gradient.

    Args:
        pred_vertex, gt_vertex: ``(B, 2K, H, W)``.

    Returns:
        ``(B, K, H, W)`` in ``[-1, 1]`` (0 where a vector is zero).
    """
    with torch.no_grad():
        return keypoint_cosine(pred_vertex.detach(), gt_vertex)


def cos_weight_loss(
    pred_conf: Tensor, label: Tensor, mask: Tensor, norm: Literal["l2", "smooth_l1"] = "l2"
) -> Tensor:
    """CoS-PVNet pixel-weight loss ``L_e`` over object pixels.

    Args:
        pred_conf: ``(B, K, H, W)`` predicted pixel weights.
        label: ``(B, K, H, W)`` from :func:`cos_weight_label`.
        mask: ``(B, H, W)`` object pixels.
        norm: ``"l2"`` (default, squared error as the first paper's eq. 7; the
            CoS-PVNet paper names ``L_e`` without a formula) or ``"smooth_l1"``
            (beta 1, the norm of its ``L_vec``).

    Returns:
        scalar: sum over object pixels and K, divided by the number of object
        pixels; 0 for an empty mask.
    """
    if norm == "l2":
        per_elem = (label - pred_conf) ** 2
    elif norm == "smooth_l1":
        per_elem = F.smooth_l1_loss(pred_conf, label, reduction="none", beta=1.0)
    else:
        raise PvbenchError(f"cos_weight_loss norm must be 'l2' or 'smooth_l1', got {norm!r}")
    return _masked_pixel_mean(per_elem.sum(dim=1), mask)


def vc_confidence_term(
    outputs: Mapping[str, Tensor], batch: Mapping[str, Tensor], *, u_d: float = DEFAULT_U_D
) -> Tensor:
    """``pvnet-vc`` extra loss: eq. 4-7 on single-object tensors (see :func:`split_objects`)."""
    h, w = outputs["vertex"].shape[-2:]
    pixels = pixel_grid(h, w, device=outputs["vertex"].device, dtype=outputs["vertex"].dtype)
    label = vc_confidence_label(
        outputs["vertex"], batch["vertex"], pixels, batch["keypoints_2d"], u_d
    )
    return vc_confidence_loss(outputs["conf"], label, batch["mask"])


def cos_weight_term(
    outputs: Mapping[str, Tensor],
    batch: Mapping[str, Tensor],
    *,
    norm: Literal["l2", "smooth_l1"] = "l2",
) -> Tensor:
    """``cos-pvnet`` extra loss on single-object tensors (see :func:`split_objects`)."""
    label = cos_weight_label(outputs["vertex"], batch["vertex"])
    return cos_weight_loss(outputs["conf"], label, batch["mask"], norm)


@dataclass(frozen=True)
class LossWeights:
    """Weights ``lambda_vec``, ``lambda_sem``, ``lambda_e`` of the total loss (all 1.0;
    neither paper gives values), and ``l_proxy`` of :func:`proxy_voting_loss` (0: off, as both papers)."""

    l_vec: float = 1.0
    l_sem: float = 1.0
    l_e: float = 1.0
    l_proxy: float = 0.0

    @classmethod
    def coerce(cls, weights: LossWeights | Mapping[str, float] | None) -> LossWeights:
        """Accept ``None`` (defaults), a :class:`LossWeights` or a mapping of its fields."""
        if weights is None or isinstance(weights, LossWeights):
            return weights or cls()
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(weights) - known)
        if unknown:
            raise PvbenchError(
                f"unknown loss weights {', '.join(unknown)}; known: {', '.join(sorted(known))}"
            )
        return cls(**{k: float(v) for k, v in weights.items()})


def _fold(x: Tensor, num_classes: int) -> Tensor:
    """``(B, n C, H, W)`` -> ``(B C, n, H, W)`` (object-major channels)."""
    b, ch, h, w = x.shape
    return x.reshape(b * num_classes, ch // num_classes, h, w)


def split_objects(
    outputs: Mapping[str, Tensor], batch: Mapping[str, Tensor]
) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """Fold ``C`` objects into the batch so every loss sees one object.

    ``C = seg.shape[1] - 1``. For ``C = 1`` nothing changes except that
    ``keypoints_2d`` may be ``(B, K, 2)`` or ``(B, 1, K, 2)``. For ``C > 1``
    ``batch["mask"]`` is an integer label map ``(B, H, W)`` (0 = background,
    ``c + 1`` = object c), ``batch["vertex"]`` ``(B, 2KC, H, W)`` and
    ``batch["keypoints_2d"]`` ``(B, C, K, 2)``.

    Returns:
        ``(outputs, batch)`` with ``vertex`` ``(B C, 2K, H, W)``, ``conf``
        ``(B C, K, H, W)``, ``mask`` ``(B C, H, W)`` and ``keypoints_2d``
        ``(B C, K, 2)``.
    """
    c = outputs["seg"].shape[1] - 1
    mask = batch["mask"]
    if c == 1:
        object_mask = mask
    else:
        ids = torch.arange(1, c + 1, device=mask.device).view(1, c, 1, 1)
        object_mask = (mask.long().unsqueeze(1) == ids).reshape(-1, *mask.shape[-2:])
    kp = batch["keypoints_2d"]
    out = {name: _fold(outputs[name], c) for name in ("vertex", "conf") if name in outputs}
    folded = {
        "mask": object_mask,
        "vertex": _fold(batch["vertex"], c),
        "keypoints_2d": kp.reshape(-1, *kp.shape[-2:]),
    }
    return out, folded


def _check_batch(outputs: Mapping[str, Tensor], batch: Mapping[str, Tensor]) -> None:
    """Raise :class:`PvbenchError` when label shapes do not match the outputs."""
    missing = [k for k in ("mask", "vertex", "keypoints_2d") if k not in batch]
    if missing:
        raise PvbenchError(f"loss batch lacks {', '.join(missing)}")
    seg, vertex = outputs["seg"], outputs["vertex"]
    if batch["vertex"].shape != vertex.shape:
        raise PvbenchError(
            f"batch 'vertex' {tuple(batch['vertex'].shape)} "
            f"!= network 'vertex' {tuple(vertex.shape)}"
        )
    expected_mask = (seg.shape[0], *seg.shape[-2:])
    if tuple(batch["mask"].shape) != expected_mask:
        raise PvbenchError(f"batch 'mask' {tuple(batch['mask'].shape)} != {expected_mask}")
    c = seg.shape[1] - 1
    k = vertex.shape[1] // (2 * c)
    kp = tuple(batch["keypoints_2d"].shape)
    allowed = {(seg.shape[0], c, k, 2)} | ({(seg.shape[0], k, 2)} if c == 1 else set())
    if kp not in allowed:
        raise PvbenchError(f"batch 'keypoints_2d' {kp} is not one of {sorted(allowed)}")


def total_loss(
    variant_name: str,
    outputs: Mapping[str, Tensor],
    batch: Mapping[str, Tensor],
    weights: LossWeights | Mapping[str, float] | None = None,
    vector_beta: float = 1.0,
    **options: Any,
) -> dict[str, Tensor]:
    """``l_vec L_vec + l_sem (L_sem [+ L_amodal]) [+ l_e L_e] [+ l_proxy L_proxy]`` for a registered variant.

    Args:
        variant_name: registry name; its entry's ``extra_loss`` gives ``L_e``.
        outputs: the network's dict: ``seg`` ``(B, C+1, H, W)``, ``vertex``
            ``(B, 2KC, H, W)`` and, for variants with it, ``conf`` ``(B, KC, H, W)``.
        batch: ``mask`` ``(B, H, W)``, ``vertex`` ``(B, 2KC, H, W)`` unit
            vectors (zero outside the object), ``keypoints_2d`` ``(B, K, 2)``
            (``(B, C, K, 2)`` for ``C > 1``) in input pixels; see :func:`split_objects`.
        weights: :class:`LossWeights` or a mapping with ``l_vec``, ``l_sem``, ``l_e``
            (and ``l_proxy``: the proxy voting term, computed only when positive).
        vector_beta: the vector loss's smooth-L1 transition (1: PVNet's).
        **options: passed to the extra loss (``u_d`` for ``pvnet-vc``,
            ``norm`` for ``cos-pvnet``).

    With an ``amodal`` output, ``batch["amodal"]`` ``(B, C, H, W)`` bool is its
    label and ``l_sem`` weighs its term too.

    Returns:
        ``{"vec", "sem", ["amodal",] ["e",] ["proxy",] "total"}`` scalar tensors
        (unweighted terms and the weighted total).
    """
    entry = get_variant(variant_name)
    w = LossWeights.coerce(weights)
    _check_batch(outputs, batch)
    single_out, single_batch = split_objects(outputs, batch)
    terms = {
        "vec": vector_loss(single_out["vertex"], single_batch["vertex"], single_batch["mask"], beta=vector_beta),
        "sem": seg_loss(outputs["seg"], batch["mask"]),
    }
    total = w.l_vec * terms["vec"] + w.l_sem * terms["sem"]
    if w.l_proxy > 0:
        terms["proxy"] = proxy_voting_loss(single_out["vertex"], single_batch["keypoints_2d"], single_batch["mask"])
        total = total + w.l_proxy * terms["proxy"]
    if "amodal" in outputs:  # the amodal mask weighs as the visible one
        if "amodal" not in batch:
            raise PvbenchError("the network predicts amodal masks, but the loss batch lacks 'amodal'")
        if tuple(batch["amodal"].shape) != tuple(outputs["amodal"].shape):
            raise PvbenchError(f"batch 'amodal' {tuple(batch['amodal'].shape)} "
                               f"!= network 'amodal' {tuple(outputs['amodal'].shape)}")
        terms["amodal"] = amodal_loss(outputs["amodal"], batch["amodal"])
        total = total + w.l_sem * terms["amodal"]
    if entry.extra_loss is not None:
        terms["e"] = entry.extra_loss(single_out, single_batch, **options)
        total = total + w.l_e * terms["e"]
    elif options:
        raise PvbenchError(
            f"variant '{variant_name}' has no extra loss taking {', '.join(options)}"
        )
    terms["total"] = total
    return terms
