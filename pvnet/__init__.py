"""pvbench.pvnet.

Networks (:mod:`.networks`), the variants built from them (one entry each in
:data:`.registry.VARIANTS`, the built-ins in :mod:`.variants`), their losses
(:mod:`.losses`), training (:mod:`.train`, :mod:`.profiles`), voting
(:mod:`.voting`, :mod:`.filters`) and PnP (:mod:`.pnp`). Build a network with
``create_model("cos-pvnet", width=0.25)``.
"""

from .losses import LossWeights, total_loss
from .networks import NetConfig, VotingNet
from .registry import VARIANTS, create_model, get_variant, list_variants, register_variant

__all__ = [
    "LossWeights",
    "NetConfig",
    "VARIANTS",
    "VotingNet",
    "create_model",
    "get_variant",
    "list_variants",
    "register_variant",
    "total_loss",
]
