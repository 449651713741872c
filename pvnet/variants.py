"""The built-in variants: ``pvnet``, ``pvnet-vc`` and ``cos-pvnet``, one entry each.

Each entry (:mod:`pvbench.pvnet.registry`) holds the network factory, the extra
loss, the pixel filter, the oracle's confidence label and the per-profile
settings. Every network is a :class:`~pvbench.pvnet.networks.VotingNet`;
configs of every one: ``num_keypoints`` 9, ``width`` 1.0, ``num_classes`` 1,
``in_channels`` 3, ``backbone_weights`` None.

``pvnet``
    PVNet (Peng et al., CVPR 2019), as described in sec. III.A of the
    spherical-robot paper: ``2 + 2K`` output channels for one object. Votes
    with the ``plain`` filter.
``pvnet-vc``
    Spherical-robot paper, sec. III.A: the same network whose last 1x1 conv has
    ``K`` more channels, the confidence of each pixel's vector; sigmoid, so
    ``conf`` is in (0, 1) like its label ``I_e = (2/pi) arctan(...)`` in (0, 1].
    The paper's training (sec. V.A) starts from a trained PVNet and updates
    only the last layer, which is ``model.head`` (strategy ``vc-head``).
``cos-pvnet``
    CoS-PVNet (Yong et al., Electronics 2024), sec. 3.2-3.3: the weight
    self-learning module replaces PVNet's bottleneck conv on the skip path and
    the global attention module refines the full-resolution decoder features
    before the head (see :mod:`pvbench.pvnet.cos_modules` for every choice).
    ``conf`` is the pixel weight whose label is ``cos(v_hat, v)`` in [-1, 1], so
    the activation is tanh, which spans that range: a sigmoid could never
    predict the negative cosines of vectors pointing away from the keypoint
    and would push saturated logits for them. Extra options: ``wsl_rates``
    (6, 12, 18), ``gam_dilation`` 2, ``gam_reduction`` 4.

    Per profile: the weight self-learning dilations are (1, 2, 3) on ``tiny``'s
    8x8 stride-8 map and (1, 2, 4) on ``cpu``'s 12x12 one, about the same share
    of the map as the paper's (6, 12, 18) of a 60x80 map (at 6, 12, 18 the taps
    of a 12x12 map fall in the zero padding); ``paper`` trains with the
    CoS-PVNet paper's batch 20 for 100 epochs (sec. 4.1.2).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from typing import Any

from torch import Tensor

from .cos_modules import DEFAULT_WSL_RATES, GlobalAttention, WeightSelfLearning
from .losses import cos_weight_label, cos_weight_term, pixel_grid, vc_confidence_label, vc_confidence_term
from .networks import NetConfig, VotingNet
from .registry import register_variant

__all__ = ["cos_pvnet", "pvnet", "pvnet_vc"]


def vc_oracle_conf(vertex: Tensor, true_vertex: Tensor, keypoints_2d: Tensor) -> Tensor:
    """``pvnet-vc``'s label ``I_e`` (:func:`~pvbench.pvnet.losses.vc_confidence_label`) at ``u_d`` = 1 px.

    Args:
        vertex, true_vertex: ``(B, 2K, H, W)`` degraded and true unit vectors.
        keypoints_2d: ``(B, K, 2)`` float32 keypoints ``(x, y)`` in pixels.

    Returns:
        ``(B, K, H, W)`` in (0, 1].
    """
    h, w = vertex.shape[-2:]
    return vc_confidence_label(vertex, true_vertex, pixel_grid(h, w, device=vertex.device), keypoints_2d)


def cos_oracle_conf(vertex: Tensor, true_vertex: Tensor, keypoints_2d: Tensor) -> Tensor:
    """``cos-pvnet``'s label ``cos(v_hat, v)`` (:func:`~pvbench.pvnet.losses.cos_weight_label`), ``(B, K, H, W)``."""
    return cos_weight_label(vertex, true_vertex)


@register_variant("pvnet", pixel_filter="plain")
def pvnet(**cfg: Any) -> VotingNet:
    """PVNet: segmentation logits and keypoint vector fields."""
    return VotingNet(NetConfig.from_kwargs(cfg))


@register_variant("pvnet-vc", extra_loss=vc_confidence_term, pixel_filter="pvnet-vc", oracle_conf=vc_oracle_conf,
                  strategy="vc-head")
def pvnet_vc(**cfg: Any) -> VotingNet:
    """PVNet with a per-keypoint vector-confidence head (sigmoid, in (0, 1))."""
    return VotingNet(NetConfig.from_kwargs(cfg), conf_activation="sigmoid")


@register_variant(
    "cos-pvnet", extra_loss=cos_weight_term, pixel_filter="cos-pvnet", oracle_conf=cos_oracle_conf,
    profiles={
        "tiny": {"model_options": {"wsl_rates": (1, 2, 3)}},
        # the 30-minute budget: cos-pvnet computes about 0.8x pvnet's steps per second on 2 cores with
        # native bf16 (7,500 steps took 32.1 and 34.7 min against pvnet's 25.6 and 27.2), so the cpu profile
        # gives it 0.8x pvnet's steps
        "cpu": {"steps": 5600, "model_options": {"wsl_rates": (1, 2, 4)}},
        "paper": {"batch_size": 20, "epochs": 100},
    },
)
def cos_pvnet(
    *,
    wsl_rates: Sequence[int] = DEFAULT_WSL_RATES,
    gam_dilation: int = 2,
    gam_reduction: int = 4,
    **cfg: Any,
) -> VotingNet:
    """CoS-PVNet: weight self-learning, global attention, pixel-weight head (tanh, in (-1, 1))."""
    return VotingNet(
        NetConfig.from_kwargs(cfg),
        conf_activation="tanh",
        bottleneck=partial(WeightSelfLearning, rates=tuple(wsl_rates)),
        refine=partial(GlobalAttention, dilation=gam_dilation, reduction=gam_reduction),
    )
