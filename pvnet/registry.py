"""The network variants: one registered entry per variant.

An entry (:class:`VariantEntry`) is everything that differs between variants:

* ``factory``: ``(**cfg) -> nn.Module``, the network;
* ``extra_loss``: the confidence / pixel-weight term ``L_e``, or ``None``,
  called as ``extra_loss(outputs, batch, **options)`` with the single-object
  tensors of :func:`pvbench.pvnet.losses.split_objects` (a scalar tensor);
* ``pixel_filter``: the name of the filter it votes with by default
  (:data:`pvbench.pvnet.filters.PIXEL_FILTERS`);
* ``oracle_conf``: the oracle's ``conf`` for a filter that reads it (the
  variant's training label of a ground-truth field, :mod:`pvbench.pvnet.oracle`);
* ``profiles``: per training profile, the settings it changes, e.g.
  ``{"cpu": {"model_options": {"wsl_rates": (1, 2, 4)}}}``
  (:meth:`pvbench.pvnet.profiles.Profile.for_variant`).

Registering a variant is one decorated factory::

    @register_variant("my-pvnet", extra_loss=my_conf_term, pixel_filter="pvnet-vc",
                      oracle_conf=my_label, profiles={"tiny": {"batch_size": 4}})
    def my_pvnet(**cfg) -> nn.Module:
        return VotingNet(NetConfig.from_kwargs(cfg), conf_activation="sigmoid")

Nothing else needs editing: training, voting, the oracle, evaluation and the
tables (which list the variants in registration order) find it by name. The
built-in variants (``pvnet``, ``pvnet-vc``, ``cos-pvnet``) are registered in
:mod:`pvbench.pvnet.variants`, imported on first use of :data:`VARIANTS`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from torch import Tensor, nn

from pvbench.errors import PvbenchError
from pvbench.registry import Registry

from .filters import PIXEL_FILTERS

__all__ = [
    "ExtraLoss",
    "OracleConf",
    "VARIANTS",
    "VariantEntry",
    "create_model",
    "get_variant",
    "list_variants",
    "register_variant",
]

#: ``(outputs, batch, **options) -> scalar tensor``; ``outputs`` and ``batch`` are
#: the single-object mappings of :func:`pvbench.pvnet.losses.split_objects`.
ExtraLoss = Callable[..., Tensor]

#: ``(vertex (B, 2K, H, W), true_vertex (B, 2K, H, W), keypoints_2d (B, K, 2) px)
#: -> conf (B, K, H, W)``: the label of the predicted field ``vertex`` given the
#: true one (float32).
OracleConf = Callable[[Tensor, Tensor, Tensor], Tensor]


@dataclass(frozen=True)
class VariantEntry:
    """A registered variant (module docstring).

    Attributes:
        name: registry name, e.g. ``"cos-pvnet"``.
        factory: ``(**cfg) -> nn.Module`` building the network.
        extra_loss: the variant's extra loss term ``L_e`` or ``None``.
        pixel_filter: name of the pixel filter it votes with by default.
        oracle_conf: the oracle's confidence label, or ``None``.
        profiles: profile name -> the :class:`~pvbench.pvnet.profiles.Profile`
            fields this variant sets (read-only).
        description: first line of the factory's docstring.
        strategy: how its paper trains it (:mod:`pvbench.pvnet.strategies`):
            ``"full"``, or ``"vc-head"`` for pvnet-vc. A model trained another
            way is labelled ``variant+strategy`` in results (a control).
    """

    name: str
    factory: Callable[..., nn.Module]
    extra_loss: ExtraLoss | None = None
    pixel_filter: str = "plain"
    oracle_conf: OracleConf | None = None
    profiles: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    description: str = ""
    strategy: str = "full"

    def profile_options(self, profile: str) -> dict[str, Any]:
        """The settings this variant sets in profile ``profile`` (empty when none)."""
        return dict(self.profiles.get(profile, {}))


#: Every network variant, by name, in registration order.
VARIANTS: Registry[VariantEntry] = Registry("network variant", builtins=("pvbench.pvnet.variants",))


def register_variant(
    name: str,
    *,
    extra_loss: ExtraLoss | None = None,
    pixel_filter: str = "plain",
    oracle_conf: OracleConf | None = None,
    profiles: Mapping[str, Mapping[str, Any]] | None = None,
    strategy: str = "full",
) -> Callable[[Callable[..., nn.Module]], Callable[..., nn.Module]]:
    """Decorator registering a model factory as the variant ``name`` (module docstring).

    Raises:
        PvbenchError: if ``name`` is already registered or ``pixel_filter`` is unknown.
    """
    PIXEL_FILTERS.get(pixel_filter)  # an unknown filter: error listing the known ones
    options = MappingProxyType({p: MappingProxyType(dict(o)) for p, o in (profiles or {}).items()})

    def make(factory: Callable[..., nn.Module]) -> VariantEntry:
        doc = (factory.__doc__ or "").strip().splitlines()
        return VariantEntry(name, factory, extra_loss, pixel_filter, oracle_conf, options, doc[0] if doc else "",
                            strategy)

    VARIANTS.names()  # loads the built-ins first, so that they keep the first places
    return VARIANTS.decorator(name, make)


def list_variants() -> list[str]:
    """Names of all registered variants, sorted (:data:`VARIANTS` keeps registration order)."""
    return sorted(VARIANTS)


def get_variant(name: str) -> VariantEntry:
    """The registry entry for ``name``.

    Raises:
        PvbenchError: for an unknown name, listing the known ones.
    """
    if name not in VARIANTS:
        raise PvbenchError(f"unknown network variant '{name}'; known variants: {', '.join(list_variants())}")
    return VARIANTS.get(name)


def create_model(name: str, **cfg: Any) -> nn.Module:
    """Build the variant ``name`` with its config, e.g. ``num_keypoints=9, width=0.25``."""
    return get_variant(name).factory(**cfg)
