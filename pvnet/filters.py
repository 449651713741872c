"""Pixel filters: which pixels vote for each keypoint, and how votes are weighed.

A filter is registered by name in :data:`PIXEL_FILTERS` and chosen by a
variant (its entry's ``pixel_filter``, :mod:`pvbench.pvnet.registry`) or
directly. Its ``select`` function sees the confidences of the voting pool,
``conf (K, M)`` float32 (``K`` keypoints, ``M`` pool pixels; ``None`` for a
filter that does not read them), and the
:class:`~pvbench.pvnet.voting.VotingConfig`, and returns ``keep (K, M)`` bool
or ``None`` (every pixel votes).

Built-in filters (the reasons for each threshold are in ``docs/voting.md``):

* ``plain`` (PVNet): every object pixel votes, every vote weighs 1.
* ``pvnet-vc`` (spherical-robot paper, sec. III.A): pixel ``p`` votes for
  keypoint ``k`` iff ``conf[k, p] >= vc_conf_threshold``, with a floor of
  ``conf_keep_fraction`` of the pixels (:func:`threshold_with_floor`).
* ``cos-pvnet`` (CoS-PVNet, sec. 3.2-3.3): the same with
  ``cos_weight_threshold`` on the predicted pixel weight, and votes weighed by
  the distance filter's kernel (``distance_filter``).

Register another with :func:`register_pixel_filter`::

    @register_pixel_filter("top-half", needs_conf=True)
    def top_half(conf, config):
        return threshold_with_floor(conf, float("inf"), 0.5)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from pvbench.errors import PvbenchError
from pvbench.registry import Registry

if TYPE_CHECKING:
    from .voting import VotingConfig

__all__ = [
    "PIXEL_FILTERS",
    "PixelFilter",
    "SelectFn",
    "get_pixel_filter",
    "register_pixel_filter",
    "threshold_with_floor",
]

#: ``(conf (K, M) float32 | None, config) -> keep (K, M) bool | None`` (``None``: all vote).
SelectFn = Callable[[Tensor | None, "VotingConfig"], Tensor | None]


@dataclass(frozen=True)
class PixelFilter:
    """A pixel selection and vote weighting.

    Attributes:
        name: the name it is registered under.
        select: ``(conf (K, M) | None, config) -> keep (K, M) bool | None``:
            which pool pixels vote for each keypoint (``None``: all).
        needs_conf: whether ``select`` reads ``conf``.
        distance_filter: whether votes are weighed by the distance kernel of
            ``cos-pvnet`` (:mod:`pvbench.pvnet.voting`).
        description: one line, with the paper section.
    """

    name: str
    select: SelectFn
    needs_conf: bool
    distance_filter: bool
    description: str


#: Every pixel filter, by name, in registration order.
PIXEL_FILTERS: Registry[PixelFilter] = Registry("pixel filter")


def register_pixel_filter(
    name: str, *, needs_conf: bool, distance_filter: bool = False
) -> Callable[[SelectFn], SelectFn]:
    """Decorator registering a selection function as the pixel filter ``name``.

    Raises:
        PvbenchError: if ``name`` is already registered.
    """

    def make(fn: SelectFn) -> PixelFilter:
        doc = (fn.__doc__ or "").strip().splitlines()
        return PixelFilter(name, fn, needs_conf, distance_filter, doc[0] if doc else "")

    return PIXEL_FILTERS.decorator(name, make)


def get_pixel_filter(name: str | PixelFilter) -> PixelFilter:
    """The filter of a variant name (its entry's ``pixel_filter``) or of a filter name.

    A :class:`PixelFilter` passes through. A variant name is looked up first,
    so ``"pvnet"`` gives ``plain``.

    Raises:
        PvbenchError: when ``name`` is neither a variant nor a filter.
    """
    if isinstance(name, PixelFilter):
        return name
    # lazy (the variants import the networks), and by the name the built-in variants register under
    from pvbench.pvnet.registry import VARIANTS

    if name in VARIANTS:
        return PIXEL_FILTERS.get(VARIANTS.get(name).pixel_filter)
    if name in PIXEL_FILTERS:
        return PIXEL_FILTERS.get(name)
    raise PvbenchError(
        f"no pixel filter for variant '{name}'; known filters: {', '.join(PIXEL_FILTERS)}; "
        f"known variants: {', '.join(VARIANTS)}"
    )


def threshold_with_floor(conf: Tensor, threshold: float, keep_fraction: float) -> Tensor:
    """``conf (K, M) >= threshold``, lowered per keypoint so that at least
    ``ceil(keep_fraction * M)`` pixels (the most confident) are kept.

    The papers filter by "a set threshold" whose value they do not give; a
    fixed threshold silences a keypoint whose predicted confidences all lie
    below it (a weakly trained network), so the floor keeps the best fraction.

    Returns:
        ``keep (K, M)`` bool.
    """
    keep = conf >= threshold
    m = conf.shape[1]
    n_floor = min(m, math.ceil(keep_fraction * m)) if keep_fraction > 0 else 0
    if n_floor == 0:
        return keep
    short = keep.sum(dim=1) < n_floor
    if bool(short.any()):
        kth = torch.topk(conf[short], n_floor, dim=1).values[:, -1:]
        keep[short] = conf[short] >= kth
    return keep


@register_pixel_filter("plain", needs_conf=False)
def _select_all(conf: Tensor | None, config: VotingConfig) -> Tensor | None:
    """PVNet: every object pixel votes."""
    return None


@register_pixel_filter("pvnet-vc", needs_conf=True)
def _select_confident(conf: Tensor | None, config: VotingConfig) -> Tensor | None:
    """PVNet-VC (spherical-robot paper III.A): keep pixels with conf >= vc_conf_threshold (with a floor)."""
    assert conf is not None
    return threshold_with_floor(conf, config.vc_conf_threshold, config.conf_keep_fraction)


@register_pixel_filter("cos-pvnet", needs_conf=True, distance_filter=True)
def _select_weighted(conf: Tensor | None, config: VotingConfig) -> Tensor | None:
    """CoS-PVNet (3.2 selection, 3.3 distance filter): keep weight >= cos_weight_threshold (with a floor)."""
    assert conf is not None
    return threshold_with_floor(conf, config.cos_weight_threshold, config.conf_keep_fraction)
