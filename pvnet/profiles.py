r"""Training profiles: named, frozen sets of training settings.

:data:`PROFILES` holds the registered :class:`Profile` entries; every field
can be overridden for one run (``--epochs``, ``--steps``, ``--batch-size``,
``--lr``, ``--width`` ...), and a variant sets its own fields per profile (its
registry entry's ``profiles``, applied by :meth:`Profile.for_variant`).

========= ========================= ===== ===== =========== =========== ==================
profile   input                     width batch length      lr (Adam)   schedule
========= ========================= ===== ===== =========== =========== ==================
``tiny``  64x64 crops at scale 0.25 0.25  8     200 steps   5e-3        warm-up 10, cosine
``cpu``   96x96 object-centric      0.5   16    7000 steps* 1e-3        warm-up 50, cosine
``paper`` 480x640 (whole image)     1.0   32/20 200/100 ep. 1e-3        x0.5 / 20 epochs
========= ========================= ===== ===== =========== =========== ==================

``paper`` follows the papers: full width, full 640x480 images (the crop *is*
the image, so only rotation / rescale / translation change it); batch 32 and
200 epochs for ``pvnet`` and ``pvnet-vc`` (spherical-robot paper, sec. V.A),
batch 20 and 100 epochs for ``cos-pvnet`` (CoS-PVNet, sec. 4.1.2), Adam with
initial lr 1e-3 (CoS-PVNet; the spherical-robot paper gives 5e-3 only for its
last-layer training, :mod:`pvbench.pvnet.strategies`), halved every 20 epochs
(spherical-robot paper; CoS-PVNet gives no schedule, so it gets the same one).
Augmentation as CoS-PVNet (:class:`~pvbench.pvnet.data.AugmentConfig`).
Neither paper uses weight decay or mixed precision; ``--amp bf16`` is available.

``tiny`` and ``cpu`` are ours: a fixed number of steps, not epochs, so their
time does not grow with the dataset, and bf16 autocast where the CPU computes
it natively (``amp="auto"``: AVX512-BF16 / AMX, about 2x faster training than
fp32 here; fp32 elsewhere). ``tiny`` is the CI run (seconds per variant), on
crops of the image at scale 0.25. ``cpu`` is the recipe found by the
ablations of docs/results.md for a real run on a 2-core CPU, the same for
every variant so that they compare:

* object-centric 96x96 crops (``object_crop``; the object's projected
  diameter spans 0.6 of the crop) and two-stage prediction
  (:mod:`pvbench.pvnet.crops`): every input pixel is the object or its
  surroundings, at one scale whatever the distance;
* the encoder starts from ``geometry``, pretrained once on pvbench's own
  renders (:mod:`pvbench.pvnet.pretrain`; the papers start from ImageNet
  weights, which cannot be had offline): without it 3,000 steps pass the
  2D-projection test for 15% of ``lm`` targets instead of 57.5%;
* Adam at 1e-3 (at 2e-3 the keypoint error was higher), a 50-step
  warm-up and a cosine decay to 2% of it, 7,000 steps of batch 16: the
  30 minutes of a 2-core CPU with native bf16 (AMD EPYC with AVX-512:
  24-26 minutes of the two cores for ``pvnet`` on duck and cat). There
  they lift ``lmo`` over the 50% of the goal, where 3,000 steps (10-12.5
  minutes there) leave it at 43-52% (docs/results.md, "Training
  length"). On a CPU without native bf16 (AVX2, fp32) 3,000 steps are
  its 30 minutes (``--steps 3000``; 7,000 take 70-85 there).
  \* ``cos-pvnet`` computes about 0.8x ``pvnet``'s steps per second on
  the CPU with native bf16 (0.68x on the AVX2 one), so its registry
  entry gives it 5,600: every variant gets about the same time,
  not the same steps, and its models say so (a ``deviations`` note in
  ``model.json`` and the tables' footnotes);
* the object crop's scale jitter narrowed to x0.85-1.2 (the papers'
  augmentation otherwise): two-stage prediction places its second crop at
  the first one's estimated scale, inside that range. At PnP alone it is
  within the seed spread (``lm`` 2D projection 68.3% against 61.7% and
  70.0% for two seeds at x0.7-1.4), and it is the setting on which the
  joint fit and the rotation search (``--refine search``) were tuned and
  measured on five models of duck and cat;
* the vector loss's smooth-L1 transition at 0.1 (``vector_beta``; PVNet's
  is 1, where nearly all errors are quadratic and the few large ones near
  the keypoints dominate), which lowered the keypoint error at equal steps.

Crops much smaller than the paper's images change two things, set per profile:
CoS-PVNet's weight self-learning dilations (set by the variant,
:mod:`pvbench.pvnet.variants`), and the losses (``loss_scale``, default
``"channel-mean"``): ``lambda_vec = 1 / (2K)`` and ``lambda_e = 1 / K``, so the
vector and confidence terms are means over their channels, as PVNet's
reference implementation computes its vector loss. Neither paper gives
coefficients; with the plain sums (every lambda 1, ``loss_scale="sum"``) the
18 vector channels drown the segmentation term, and a short run's CoS-PVNet
predicts no object pixel at all.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from pvbench.errors import PvbenchError
from pvbench.registry import Registry

from .data import AugmentConfig, InputSpec

__all__ = [
    "AMP_MODES",
    "LOSS_SCALES",
    "LR_SCHEDULES",
    "PROFILES",
    "Profile",
    "get_profile",
    "list_profiles",
    "register_profile",
]

AMP_MODES = ("none", "bf16", "auto")
LOSS_SCALES = ("channel-mean", "sum")
LR_SCHEDULES = ("step", "cosine", "constant")
#: Fields that do not change what is trained (left out of :meth:`Profile.to_dict`).
_NOT_TRAINING = ("description", "source", "num_workers", "cache_images", "checkpoint_every")


@dataclass(frozen=True)
class Profile:
    """A named set of training settings.

    Attributes:
        name: registry name.
        description: one line.
        input_scale: images are resized by this (see :mod:`pvbench.pvnet.data`).
        crop: training crop ``(h, w)`` in pixels at the input scale.
        width: network channel multiplier (1.0 = ResNet-18).
        batch_size: images per step.
        epochs: length in epochs, or None when ``steps`` is set.
        steps: length in optimiser steps, or None when ``epochs`` is set.
        lr: initial Adam learning rate.
        weight_decay: Adam's (L2) weight decay.
        lr_schedule: ``"step"`` (x ``lr_gamma`` every ``lr_step_epochs``),
            ``"cosine"`` (to ``lr_final_factor`` x lr at the end) or ``"constant"``.
        lr_step_epochs, lr_gamma: the step schedule.
        lr_final_factor: the cosine schedule's final factor.
        warmup_steps: linear warm-up from lr / warmup_steps.
        augment: :class:`~pvbench.pvnet.data.AugmentConfig`.
        amp: ``"none"`` (fp32), ``"bf16"`` (autocast) or ``"auto"``: bf16
            where the device computes it natively (a CUDA GPU with bf16, a
            CPU with AVX512-BF16 / AMX, where it trains ~2x faster), else fp32
            (emulated bf16 is slower than fp32).
        num_workers: data-loading processes (0: in the training process).
        cache_images: keep decoded, resized images in memory.
        checkpoint_every: save every this many steps (0: every epoch for an
            epoch-based profile, else only at the end).
        model_options: extra ``create_model`` options (stored in the
            checkpoint's model config), e.g. CoS-PVNet's ``wsl_rates``; given
            as a mapping or ``((name, value), ...)``, kept as the latter.
        loss_scale: ``"channel-mean"`` (default): ``lambda_vec = 1 / (2K)`` and
            ``lambda_e = 1 / K``, so the vector and confidence terms are means
            over their channels as PVNet's reference implementation computes
            its vector loss (the papers write the sums and give no
            coefficients); ``"sum"``: every lambda 1.
        e_rampup: fraction of the run over which the confidence / pixel-weight
            term's weight ``lambda_e`` rises linearly from 0 (0: none). Its
            label is built from the predicted vectors (``cos(v_hat, v)``, or
            pvnet-vc's distance score), which are noise until the vectors are
            learned: fitting that noise from the first step competes with the
            segmentation in a short run (``tiny``, 200 steps: cos-pvnet's mean
            mask IoU on ``lm`` 0.00 with the full weight from the start, 0.40
            without the term).
        object_crop: train on object-centric crops of this side
            (:mod:`pvbench.pvnet.crops`; ``crop`` must be its square) and
            predict in two stages (the whole image at the scale that gives the
            training objects' median size, then a crop around each object); 0:
            crops of the image at ``input_scale`` and one whole-image pass.
        object_fraction: the object's projected diameter over the crop side.
        encoder: the encoder the network starts from: ``""`` (random init),
            ``"geometry"`` (the packaged encoder pretrained on pvbench's own
            renders, :mod:`pvbench.pvnet.pretrain`) or a file.
        ema_decay: keep an exponential moving average of the weights (and BN
            statistics) with this decay per step and use it as the model (0: none).
        vector_beta: the smooth-L1 transition point of the vector loss (1:
            PVNet's, where nearly every error is in the quadratic part).
        proxy_weight: weight of the proxy voting loss
            (:func:`pvbench.pvnet.losses.proxy_voting_loss`, per keypoint
            under "channel-mean"; 0: off, as in both papers).
        amodal: the network also predicts each object's amodal mask, its
            hidden parts included (:class:`~pvbench.pvnet.networks.NetConfig`'s
            ``amodal``, learnt from the datasets' ``mask``; the rotation search
            then compares its candidates' silhouettes with it). Neither paper
            has it; off by default.
        amodal_branch: predict the amodal mask by a branch of its own whose
            loss does not train the rest of the network (``NetConfig``'s
            ``amodal_branch``; needs ``amodal``).
        source: where the settings come from.
    """

    name: str
    description: str
    input_scale: float
    crop: tuple[int, int]
    width: float
    batch_size: int
    epochs: int | None
    steps: int | None
    lr: float
    weight_decay: float = 0.0
    lr_schedule: str = "step"
    lr_step_epochs: float = 20.0
    lr_gamma: float = 0.5
    lr_final_factor: float = 0.02
    warmup_steps: int = 0
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    amp: str = "none"
    num_workers: int = 0
    cache_images: bool = True
    checkpoint_every: int = 0
    model_options: tuple[tuple[str, Any], ...] = ()
    loss_scale: str = "channel-mean"
    e_rampup: float = 0.0
    object_crop: int = 0
    object_fraction: float = 0.6
    encoder: str = ""
    ema_decay: float = 0.0
    vector_beta: float = 1.0
    proxy_weight: float = 0.0
    amodal: bool = False
    amodal_branch: bool = False
    source: str = ""

    def __post_init__(self) -> None:
        if isinstance(self.model_options, Mapping):
            object.__setattr__(self, "model_options", tuple((str(k), v) for k, v in self.model_options.items()))
        self._check_length_and_batch()
        self._check_choices()

    def _fail(self, what: str) -> PvbenchError:
        return PvbenchError(f"profile '{self.name}': {what}")

    def _check_length_and_batch(self) -> None:
        if (self.epochs is None) == (self.steps is None):
            raise self._fail("set exactly one of epochs and steps")
        for name in ("epochs", "steps"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or v < 1):
                raise self._fail(f"{name} must be a positive integer, got {v!r}")
        if not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise self._fail(f"batch size must be a positive integer, got {self.batch_size!r}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise self._fail(f"learning rate must be positive, got {self.lr!r}")
        if not self.width > 0:
            raise self._fail(f"width must be positive, got {self.width!r}")
        if len(self.crop) != 2 or any(int(c) < 8 or int(c) % 8 for c in self.crop):
            raise self._fail(f"crop must be HxW, each a multiple of 8 (at least 8), got {self.crop!r}")

    def _check_choices(self) -> None:
        if self.lr_schedule not in LR_SCHEDULES:
            raise self._fail(f"lr schedule must be one of {', '.join(LR_SCHEDULES)}")
        if self.loss_scale not in LOSS_SCALES:
            raise self._fail(f"loss_scale must be one of {', '.join(LOSS_SCALES)}")
        if self.amp not in AMP_MODES:
            raise self._fail(f"amp must be one of {', '.join(AMP_MODES)}, got {self.amp!r}")
        if not 0.0 <= self.e_rampup <= 1.0:
            raise self._fail(f"e_rampup must be a fraction in [0, 1], got {self.e_rampup!r}")
        if self.object_crop:
            from .crops import CropSpec

            CropSpec(self.object_crop, self.object_fraction)  # validates both
            if tuple(int(c) for c in self.crop) != (self.object_crop, self.object_crop):
                raise self._fail(f"object-centric crops are {self.object_crop}x{self.object_crop}; crop must match, got {self.crop!r}")
        if not self.vector_beta > 0:
            raise self._fail(f"vector_beta must be positive, got {self.vector_beta!r}")
        if not (self.proxy_weight >= 0 and math.isfinite(self.proxy_weight)):
            raise self._fail(f"proxy_weight must be >= 0, got {self.proxy_weight!r}")
        if not isinstance(self.amodal, bool):
            raise self._fail(f"amodal must be true or false, got {self.amodal!r}")
        if not isinstance(self.amodal_branch, bool):
            raise self._fail(f"amodal_branch must be true or false, got {self.amodal_branch!r}")
        if self.amodal_branch and not self.amodal:
            raise self._fail("amodal_branch predicts the amodal mask: it needs amodal too")
        if not 0.0 <= self.ema_decay < 1.0:
            raise self._fail(f"ema_decay must be in [0, 1), got {self.ema_decay!r}")
        if self.num_workers < 0 or self.warmup_steps < 0 or self.checkpoint_every < 0:
            raise self._fail("workers, warm-up and checkpoint interval must be >= 0")
        InputSpec(self.input_scale)  # validates the scale

    def for_variant(self, variant: str) -> Profile:
        """This profile with the settings the variant's registry entry sets for it."""
        from .registry import get_variant  # lazy: the variants import the networks

        options = get_variant(variant).profile_options(self.name)
        return dataclasses.replace(self, **options) if options else self

    def with_overrides(self, **overrides: Any) -> Profile:
        """A copy with the non-None ``overrides``; ``epochs`` clears ``steps`` and vice versa."""
        values = {k: v for k, v in overrides.items() if v is not None}
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise PvbenchError(f"unknown profile settings {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        if "epochs" in values and "steps" in values:
            raise PvbenchError("give --epochs or --steps, not both")
        if "epochs" in values:
            values["steps"] = None
        elif "steps" in values:
            values["epochs"] = None
        if "crop" in values:
            values["crop"] = tuple(int(c) for c in values["crop"])
        return dataclasses.replace(self, **values)

    def to_dict(self) -> dict[str, Any]:
        """The settings that define training (no name / description / workers / checkpoint interval)."""
        out = {}
        for f in dataclasses.fields(self):
            if f.name in _NOT_TRAINING:
                continue
            v = getattr(self, f.name)
            out[f.name] = v.to_dict() if isinstance(v, AugmentConfig) else (list(v) if isinstance(v, tuple) else v)
        return out


#: Every training profile, by name, in registration order.
PROFILES: Registry[Profile] = Registry("training profile")


def register_profile(profile: Profile) -> Profile:
    """Add a profile to :data:`PROFILES` (error if the name is taken)."""
    return PROFILES.register(profile.name, profile)


def list_profiles() -> list[str]:
    """Profile names, in registration order."""
    return PROFILES.names()


def get_profile(name: str) -> Profile:
    """The registered profile ``name`` (error listing the known ones)."""
    if name not in PROFILES:
        raise PvbenchError(f"unknown training profile '{name}'; known profiles: {', '.join(PROFILES)}")
    return PROFILES.get(name)


register_profile(Profile(
    name="tiny",
    description="CI smoke run: lowers the loss well below its start in under a minute per variant on 2 CPU cores",
    input_scale=0.25, crop=(64, 64), width=0.25, batch_size=8, epochs=None, steps=200,
    lr=5e-3, lr_schedule="cosine", warmup_steps=10, amp="auto", e_rampup=1.0,
    source="ours (papers' augmentation)",
))
register_profile(Profile(
    name="cpu",
    description="a real CPU run: object-centric crops, the pretrained encoder, 7,000 steps (cos-pvnet 5,600: 30 minutes on 2 cores with native bf16)",
    input_scale=0.5, crop=(96, 96), width=0.5, batch_size=16, epochs=None, steps=7000,
    lr=1e-3, lr_schedule="cosine", warmup_steps=50, checkpoint_every=500, amp="auto",
    object_crop=96, object_fraction=0.6, encoder="geometry", vector_beta=0.1,
    augment=AugmentConfig(crop_scale_range=(0.85, 1.2)),
    source="ours (recipe of docs/results.md; papers' augmentation, optimiser and network)",
))
register_profile(Profile(
    name="paper",
    description="the papers' settings for a GPU: full width, 480x640, batch 32 (CoS-PVNet 20), 200 (100) epochs",
    input_scale=1.0, crop=(480, 640), width=1.0, batch_size=32, epochs=200, steps=None,
    lr=1e-3, lr_schedule="step", lr_step_epochs=20.0, lr_gamma=0.5,
    num_workers=6, cache_images=False,
    source="spherical-robot paper V.A (batch 32, 200 epochs, halve lr every 20 epochs); "
           "CoS-PVNet 4.1.2 (Adam lr 1e-3, batch 20, 100 epochs, augmentation)",
))
