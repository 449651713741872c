r"""Training the PVNet variants: profiles, the training loop, init / freezing strategies.

Entry point: :func:`train` with :class:`TrainOptions` (the CLI
``pvbench train`` fills them in). One run trains one network on one or more
objects of one dataset split and writes a model folder (see
:mod:`pvbench.pvnet.checkpoint`): ``checkpoint.pt``, ``train_log.jsonl`` and
``model.json``.

Profiles (:data:`PROFILES`, frozen :class:`Profile` dataclasses; every field
can be overridden, e.g. ``--epochs``, ``--steps``, ``--batch-size``, ``--lr``,
``--width``):

========= ======= ======= ===== ===== ======================= ============== ============
profile   scale   crop    width batch length                  lr (Adam)      schedule
========= ======= ======= ===== ===== ======================= ============== ============
``tiny``  0.25    64x64   0.25  8     200 steps               5e-3           warm-up 10, cosine
``cpu``   0.5     96x96   0.5   16    7500 steps              2e-3           warm-up 50, cosine
``paper`` 1.0     480x640 1.0   32/20 200/100 epochs          1e-3           x0.5 / 20 epochs
========= ======= ======= ===== ===== ======================= ============== ============

``paper`` follows the papers: full width, full 640x480 images (the crop *is*
the image, so only rotation / rescale / translation change it); batch 32 and
200 epochs for ``pvnet`` and ``pvnet-vc`` (spherical-robot paper, sec. V.A),
batch 20 and 100 epochs for ``cos-pvnet`` (CoS-PVNet, sec. 4.1.2), Adam with
initial lr 1e-3 (CoS-PVNet; the spherical-robot paper gives 5e-3 only for its
last-layer training, see below), halved every 20 epochs (spherical-robot
paper; CoS-PVNet gives no schedule, so it gets the same one). Augmentation
as CoS-PVNet (:class:`~pvbench.pvnet.data.AugmentConfig`). Neither paper
uses weight decay or mixed precision; ``--amp bf16`` is available.

``tiny`` and ``cpu`` are ours: a fixed number of steps, not epochs, so their
time does not grow with the dataset, and bf16 autocast where the CPU computes
it natively (``amp="auto"``: AVX512-BF16 / AMX, about 2x faster training than
fp32 here; fp32 elsewhere). ``tiny`` is the CI run (seconds per variant).
``cpu`` is a real run, the same steps for every variant so they compare:
about 67 images/s for ``pvnet`` (24 min) and 72 for ``cos-pvnet`` (22 min)
on these 2 cores (docs/results.md). With so few steps a short linear warm-up and a cosine decay
to 2% of the initial lr replace the papers' step schedule, which assumes
100-200 epochs, and the initial lr is higher (2e-3; ``tiny`` 5e-3): at 1e-3
the segmentation of a 1,500-step run stayed too weak to survive evaluation.
``cpu`` uses scale 0.5 rather than 0.25: LINEMOD-sized objects (~90 px at
640x480) would be ~22 px at 0.25, under three cells of the stride-8 features.

Crops much smaller than the paper's images change two things, set per profile:
CoS-PVNet's weight self-learning branches use dilations (1, 2, 4) on the
``cpu`` crop's 12x12 stride-8 map and (1, 2, 3) on ``tiny``'s 8x8 one, about
the same share of the map as the paper's (6, 12, 18) of a 60x80 map (at 6,
12, 18 the taps of a 12x12 map fall in the zero padding in training, and on
real features at test time). And the losses (``loss_scale``, default
``"channel-mean"``): ``lambda_vec = 1 / (2K)`` and ``lambda_e = 1 / K``, so the
vector and confidence terms are means over their channels, as PVNet's
reference implementation computes its vector loss. Neither paper gives
coefficients; with the plain sums (every lambda 1, ``loss_scale="sum"``) the
18 vector channels drown the segmentation term, and a short run's CoS-PVNet
predicts no object pixel at all.

Strategies (``strategy``):

``full`` (default)
    Train every layer from the (random or ``--backbone-weights``) init, or
    from ``init_from`` when given.
``vc-head``
    The spherical-robot paper's training of PVNet-VC (sec. V.A): start from a
    trained ``pvnet`` (or ``pvnet-vc``) checkpoint (``init_from``, required),
    freeze every layer but the last (``model.head``: its seg / vector rows
    are copied from the checkpoint, its new confidence rows start fresh) and
    train that one with Adam at 5e-3, halved every 20 epochs in ``paper``
    (the ``tiny`` / ``cpu`` profiles keep their cosine schedule at 5e-3).
    Frozen layers are kept in eval mode, so their BatchNorm statistics do not
    move either: every frozen parameter and buffer stays bit-identical.

Determinism: every random draw is seeded (weights from ``seed`` through a
forked torch RNG, data order from ``SeedSequence([seed, epoch])``,
augmentation from ``SeedSequence([seed, epoch, index])``). With
``deterministic=True`` ``torch.use_deterministic_algorithms`` is on as well:
two CPU runs with the same options give bit-identical weights, and a resumed
run continues exactly where the uninterrupted one would be. On CUDA the
bilinear upsampling backward has no deterministic kernel, so there it runs
with ``warn_only=True`` and bit-identity is not promised.

Losses: :func:`pvbench.pvnet.losses.total_loss` with the profile's weights
(above); ``pvnet-vc``'s ``u_d`` is scaled by ``1 / input_scale`` (it is defined per pixel of the
network input).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import inspect
import json
import math
import os
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, default_collate

from pvbench import __version__
from pvbench.dataset.manifest import config_hash, manifest_hash
from pvbench.dataset.reader import BopDataset, list_splits
from pvbench.errors import PvbenchError
from pvbench.progress import Progress

from .checkpoint import (
    CHECKPOINT_FILE,
    LOG_FILE,
    CheckpointMeta,
    ObjectRef,
    default_model_dir,
    load_checkpoint,
    load_state_checked,
    save_checkpoint,
    write_model_json,
)
from .data import AugmentConfig, InputSpec, PoseDataset, batch_vector_field
from .losses import DEFAULT_U_D, total_loss
from .registry import create_model, get_variant

__all__ = [
    "PROFILES",
    "STRATEGIES",
    "Profile",
    "TrainOptions",
    "TrainResult",
    "config_differences",
    "freeze_all_but",
    "get_profile",
    "learning_rate",
    "list_profiles",
    "register_profile",
    "resolve_device",
    "train",
]

STRATEGIES = ("full", "vc-head")
_AMP = ("none", "bf16", "auto")
_LOSS_SCALES = ("channel-mean", "sum")
_SCHEDULES = ("step", "cosine", "constant")


# --- profiles -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Profile:
    """A named set of training settings.

    Attributes:
        name: registry name.
        description: one line.
        input_scale: images are resized by this (see :mod:`pvbench.pvnet.data`).
        crop: training crop ``(h, w)`` at the input scale.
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
        per_variant: ``((variant, ((field, value), ...)), ...)`` overrides.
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
        model_options: ``((name, value), ...)`` extra ``create_model`` options
            (stored in the checkpoint's model config), e.g. CoS-PVNet's
            ``wsl_rates`` for crops smaller than the paper's images.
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
    per_variant: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()
    model_options: tuple[tuple[str, Any], ...] = ()
    loss_scale: str = "channel-mean"
    e_rampup: float = 0.0
    source: str = ""

    def __post_init__(self) -> None:
        if (self.epochs is None) == (self.steps is None):
            raise PvbenchError(f"profile '{self.name}': set exactly one of epochs and steps")
        for name in ("epochs", "steps"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or v < 1):
                raise PvbenchError(f"profile '{self.name}': {name} must be a positive integer, got {v!r}")
        if not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise PvbenchError(f"profile '{self.name}': batch size must be a positive integer, got {self.batch_size!r}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise PvbenchError(f"profile '{self.name}': learning rate must be positive, got {self.lr!r}")
        if not self.width > 0:
            raise PvbenchError(f"profile '{self.name}': width must be positive, got {self.width!r}")
        if len(self.crop) != 2 or any(int(c) < 8 or int(c) % 8 for c in self.crop):
            raise PvbenchError(
                f"profile '{self.name}': crop must be HxW, each a multiple of 8 (at least 8), got {self.crop!r}"
            )
        if self.lr_schedule not in _SCHEDULES:
            raise PvbenchError(f"profile '{self.name}': lr schedule must be one of {', '.join(_SCHEDULES)}")
        if self.loss_scale not in _LOSS_SCALES:
            raise PvbenchError(f"profile '{self.name}': loss_scale must be one of {', '.join(_LOSS_SCALES)}")
        if self.amp not in _AMP:
            raise PvbenchError(f"profile '{self.name}': amp must be one of {', '.join(_AMP)}, got {self.amp!r}")
        if not 0.0 <= self.e_rampup <= 1.0:
            raise PvbenchError(f"profile '{self.name}': e_rampup must be a fraction in [0, 1], got {self.e_rampup!r}")
        if self.num_workers < 0 or self.warmup_steps < 0 or self.checkpoint_every < 0:
            raise PvbenchError(f"profile '{self.name}': workers, warm-up and checkpoint interval must be >= 0")
        InputSpec(self.input_scale)  # validates the scale

    def for_variant(self, variant: str) -> Profile:
        """This profile with the variant's overrides applied."""
        for name, values in self.per_variant:
            if name == variant:
                return dataclasses.replace(self, **dict(values))
        return self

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
        """The settings that define training (no name / description / per-variant table)."""
        out = {}
        for f in dataclasses.fields(self):
            if f.name in ("description", "per_variant", "source", "num_workers", "cache_images", "checkpoint_every"):
                continue
            v = getattr(self, f.name)
            out[f.name] = v.to_dict() if isinstance(v, AugmentConfig) else (list(v) if isinstance(v, tuple) else v)
        return out


PROFILES: dict[str, Profile] = {}


def register_profile(profile: Profile) -> Profile:
    """Add a profile to :data:`PROFILES` (error if the name is taken)."""
    if profile.name in PROFILES:
        raise PvbenchError(f"training profile '{profile.name}' is already registered")
    PROFILES[profile.name] = profile
    return profile


def list_profiles() -> list[str]:
    return list(PROFILES)


def get_profile(name: str) -> Profile:
    """The registered profile ``name`` (error listing the known ones)."""
    try:
        return PROFILES[name]
    except KeyError:
        raise PvbenchError(f"unknown training profile '{name}'; known profiles: {', '.join(PROFILES)}") from None


register_profile(Profile(
    name="tiny",
    description="CI smoke run: lowers the loss well below its start in under a minute per variant on 2 CPU cores",
    input_scale=0.25, crop=(64, 64), width=0.25, batch_size=8, epochs=None, steps=200,
    lr=5e-3, lr_schedule="cosine", warmup_steps=10, amp="auto", e_rampup=1.0,
    per_variant=(("cos-pvnet", (("model_options", (("wsl_rates", (1, 2, 3)),)),)),),
    source="ours (papers' augmentation)",
))
register_profile(Profile(
    name="cpu",
    description="a real CPU run: 18-27 minutes per variant on 2 cores",
    input_scale=0.5, crop=(96, 96), width=0.5, batch_size=16, epochs=None, steps=7500,
    lr=2e-3, lr_schedule="cosine", warmup_steps=50, checkpoint_every=500, amp="auto",
    per_variant=(("cos-pvnet", (("model_options", (("wsl_rates", (1, 2, 4)),)),)),),
    source="ours (papers' augmentation and optimiser)",
))
register_profile(Profile(
    name="paper",
    description="the papers' settings for a GPU: full width, 480x640, batch 32 (CoS-PVNet 20), 200 (100) epochs",
    input_scale=1.0, crop=(480, 640), width=1.0, batch_size=32, epochs=200, steps=None,
    lr=1e-3, lr_schedule="step", lr_step_epochs=20.0, lr_gamma=0.5,
    num_workers=6, cache_images=False,
    per_variant=(("cos-pvnet", (("batch_size", 20), ("epochs", 100))),),
    source="spherical-robot paper V.A (batch 32, 200 epochs, halve lr every 20 epochs); "
           "CoS-PVNet 4.1.2 (Adam lr 1e-3, batch 20, 100 epochs, augmentation)",
))

#: Settings a strategy changes (before the user's overrides).
_STRATEGY_SETTINGS: dict[str, dict[str, Any]] = {"full": {}, "vc-head": {"lr": 5e-3}}


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` runs bf16 natively (CUDA with bf16; a CPU with oneDNN's bf16 kernels)."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type == "cpu":
        try:
            return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
        except (AttributeError, RuntimeError):  # pragma: no cover - builds without oneDNN
            return False
    return False


def resolve_amp(amp: str, device: torch.device) -> bool:
    """``True`` when training runs under bf16 autocast for the profile's ``amp`` on ``device``."""
    return amp == "bf16" or (amp == "auto" and native_bf16(device))


def loss_weights_for(profile: Profile, num_keypoints: int) -> dict[str, float]:
    """``{"l_vec", "l_sem", "l_e"}`` for the profile's ``loss_scale`` and ``K = num_keypoints``."""
    if profile.loss_scale == "sum":
        return {"l_vec": 1.0, "l_sem": 1.0, "l_e": 1.0}
    return {"l_vec": 1.0 / (2 * num_keypoints), "l_sem": 1.0, "l_e": 1.0 / num_keypoints}


def e_weight_at(weights: Mapping[str, float], profile: Profile, step: int, total_steps: int) -> dict[str, float]:
    """``weights`` with ``l_e`` scaled by the profile's ramp at optimiser step ``step`` (0-based)."""
    out = dict(weights)
    ramp = profile.e_rampup * total_steps
    if ramp > 0 and step < ramp:
        out["l_e"] = out["l_e"] * step / ramp
    return out


def learning_rate(profile: Profile, step: int, steps_per_epoch: int, total_steps: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based)."""
    factor = 1.0
    if profile.lr_schedule == "step":
        epoch = step / max(1, steps_per_epoch)
        factor = profile.lr_gamma ** math.floor(epoch / profile.lr_step_epochs + 1e-9)
    elif profile.lr_schedule == "cosine":
        t = min(1.0, step / max(1, total_steps - 1))
        f = profile.lr_final_factor
        factor = f + (1.0 - f) * 0.5 * (1.0 + math.cos(math.pi * t))
    if profile.warmup_steps and step < profile.warmup_steps:
        factor *= (step + 1) / profile.warmup_steps
    return profile.lr * factor


# --- options and results ----------------------------------------------------------------------


@dataclass(frozen=True)
class TrainOptions:
    """Everything one training run needs.

    Attributes:
        variant: registry name (``pvnet``, ``pvnet-vc``, ``cos-pvnet``, ...).
        objects: object names; one (default use) or several in one model.
        data: dataset folder (BOP layout).
        split: dataset split; None: ``train`` (or BOP's ``train_pbr``) if present, else the only split.
        profile: profile name.
        overrides: profile fields to override (``epochs``, ``steps``,
            ``batch_size``, ``lr``, ``width``, ``input_scale``, ``crop``, ...).
        out: model folder; None: :func:`~pvbench.pvnet.checkpoint.default_model_dir`.
        resume: continue the checkpoint in ``out`` (the settings must match).
        overwrite: replace an existing model folder's checkpoint and log.
        device: ``"auto"`` (CUDA when present), ``"cpu"``, ``"cuda"``, ``"cuda:1"`` ...
        deterministic: deterministic algorithms (bit-identical on CPU).
        seed: seed of weights, data order and augmentation.
        strategy: ``"full"`` or ``"vc-head"`` (see the module docstring).
        init_from: a checkpoint whose weights start this run.
        backbone_weights: a torchvision-layout ResNet-18 state dict for the encoder.
        num_keypoints: K including the centre.
        num_workers, checkpoint_every: override the profile's.
        augment: False disables augmentation.
        progress: a progress bar on a terminal and a summary line otherwise
            (None or True); False: silent.
    """

    variant: str
    objects: tuple[str, ...]
    data: Path
    split: str | None = None
    profile: str = "cpu"
    overrides: Mapping[str, Any] = field(default_factory=dict)
    out: Path | None = None
    resume: bool = False
    overwrite: bool = False
    device: str = "auto"
    deterministic: bool = False
    seed: int = 0
    strategy: str = "full"
    init_from: Path | None = None
    backbone_weights: Path | None = None
    num_keypoints: int = 9
    num_workers: int | None = None
    checkpoint_every: int | None = None
    augment: bool = True
    progress: bool | None = None


@dataclass(frozen=True)
class TrainResult:
    """What a run did.

    Attributes:
        out_dir, checkpoint, log: where it wrote.
        start_step, steps: first step of this run (> 0 after a resume) and the last one.
        initial_losses, final_losses: mean of each loss term over the first /
            last (up to) 5 steps of the whole log.
        wall_s: this run's wall time; images_per_s: its mean throughput.
        device: where it trained.
    """

    out_dir: Path
    checkpoint: Path
    log: Path
    start_step: int
    steps: int
    total_steps: int
    initial_losses: dict[str, float]
    final_losses: dict[str, float]
    wall_s: float
    images_per_s: float
    device: str


# --- helpers -----------------------------------------------------------------------------------


def resolve_device(name: str | None) -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; other names are checked."""
    if name in (None, "", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as exc:
        raise PvbenchError(f"--device {name!r}: not a torch device ({exc})") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise PvbenchError(f"--device {name}: CUDA is not available on this machine (use --device cpu)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise PvbenchError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s)")
    elif device.type != "cpu" and device.type != "mps":
        raise PvbenchError(f"--device {name}: use auto, cpu or cuda[:N]")
    return device


@contextlib.contextmanager
def deterministic_mode(enabled: bool, device: torch.device) -> Iterator[None]:
    """Turn on deterministic algorithms for the block (restoring the previous state)."""
    prev = torch.are_deterministic_algorithms_enabled()
    prev_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    prev_bench, prev_det = torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic
    try:
        if enabled:
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
            torch.use_deterministic_algorithms(True, warn_only=device.type == "cuda")
            torch.backends.cudnn.benchmark = False
            torch.backends.cudnn.deterministic = True
        elif device.type == "cuda":
            torch.backends.cudnn.benchmark = True
        yield
    finally:
        torch.use_deterministic_algorithms(prev, warn_only=prev_warn)
        torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic = prev_bench, prev_det


def _seed_int(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, dtype=np.uint64)[0] >> 1)


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int) -> list[list[int]]:
    """The index batches of an epoch: a seeded permutation, cut into full batches.

    The batch is ``min(batch_size, n)``; a last partial batch is dropped.
    """
    g = torch.Generator().manual_seed(_seed_int(seed, epoch, 0x5EED))
    perm = torch.randperm(n, generator=g).tolist()
    b = min(batch_size, n)
    return [perm[i : i + b] for i in range(0, n - b + 1, b)]


def freeze_all_but(model: nn.Module, trainable: Sequence[str]) -> list[str]:
    """Set ``requires_grad`` to False on every parameter outside the modules ``trainable``.

    Args:
        trainable: module names (``"head"``) whose parameters stay trainable.

    Returns:
        the names of the trainable parameters.
    """
    names = []
    for name, p in model.named_parameters():
        keep = any(name == t or name.startswith(t + ".") for t in trainable)
        p.requires_grad_(keep)
        if keep:
            names.append(name)
    if not names:
        raise PvbenchError(f"no parameters under {', '.join(trainable)} to train")
    return names


def _set_train_mode(model: nn.Module, trainable: Sequence[str] | None) -> None:
    """Train mode; with ``trainable``, only those modules (frozen ones stay in eval: BN stats fixed)."""
    if trainable is None:
        model.train()
        return
    model.eval()
    for name, module in model.named_modules():
        if any(name == t or name.startswith(t + ".") for t in trainable):
            module.train()


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def config_differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """``["lr: 0.001 -> 0.002", ...]`` for every setting that differs (nested keys dotted)."""
    a, b = _flatten(old), _flatten(new)
    return [f"{k}: {a.get(k, '(unset)')} -> {b.get(k, '(unset)')}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def _open_source(data: Path, split: str | None) -> BopDataset:
    data = Path(data).expanduser()
    if not data.exists():
        raise PvbenchError(f"{data}: dataset folder not found (pass --data DIR, a dataset written by pvbench render)")
    if not data.is_dir():
        raise PvbenchError(f"{data}: not a folder (--data takes a dataset folder)")
    if split is None:
        splits = list_splits(data)
        if not splits:
            raise PvbenchError(f"{data}: no images (no <split>/<scene>/scene_gt.json)")
        preferred = [s for s in ("train", "train_pbr") if s in splits]
        split = preferred[0] if preferred else (splits[0] if len(splits) == 1 else None)
        if split is None:
            raise PvbenchError(f"{data} has splits {', '.join(splits)} and none is 'train'; choose one with --split")
    return BopDataset(data, split)


def _loss_options(variant: str, spec: InputSpec) -> dict[str, Any]:
    """Options for the variant's extra loss: ``u_d`` per input pixel scaled by ``1 / s``."""
    extra = get_variant(variant).extra_loss
    if extra is not None and "u_d" in inspect.signature(extra).parameters:
        return {"u_d": DEFAULT_U_D / spec.input_scale}
    return {}


def _init_from(model: nn.Module, path: Path, *, objects: Sequence[str], num_keypoints: int) -> CheckpointMeta:
    """Copy a checkpoint's weights into ``model``; the head's leading rows when it is larger.

    Every tensor but ``head.*`` must match by name and shape; the head's output
    rows are ``[seg | vertex | conf]``, so a ``pvnet`` head's rows are the first
    rows of a ``pvnet-vc`` head and are copied, the rest keep their fresh init.
    """
    loaded = load_checkpoint(path, objects=list(objects), num_classes=len(objects), num_keypoints=num_keypoints)
    own = model.state_dict()
    body = {k: v for k, v in loaded.model_state.items() if not k.startswith("head.")}
    own_body = {k for k in own if not k.startswith("head.")}
    missing = sorted(own_body - set(body))
    wrong = sorted(k for k in own_body & set(body) if own[k].shape != body[k].shape)
    if missing or wrong:
        what = "; ".join(
            f"{label}: {', '.join(names[:4])}{' ...' if len(names) > 4 else ''}"
            for label, names in (("missing", missing), ("wrong shape", wrong)) if names
        )
        raise PvbenchError(
            f"{loaded.path}: its '{loaded.meta.variant}' weights (width {loaded.meta.model_config.get('width')}) "
            f"do not fit this network ({what})"
        )
    with torch.no_grad():
        for k in own_body:
            own[k].copy_(body[k])
        for k in ("head.weight", "head.bias"):
            src, dst = loaded.model_state.get(k), own.get(k)
            if src is None or dst is None or src.shape[1:] != dst.shape[1:]:
                raise PvbenchError(f"{loaded.path}: its head '{k}' does not fit this network")
            rows = min(src.shape[0], dst.shape[0])
            dst[:rows].copy_(src[:rows])
    return loaded.meta


def _read_log(path: Path, up_to: int | None = None) -> list[dict[str, Any]]:
    """The log's records (unreadable lines, e.g. a torn last line, skipped), optionally only ``step <= up_to``."""
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and isinstance(rec.get("step"), int) and (up_to is None or rec["step"] <= up_to):
            out.append(rec)
    return out


def _mean_terms(records: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    keys = [k for k in ("total", "vec", "sem", "e") if records and k in records[0]]
    return {k: float(np.mean([r[k] for r in records])) for k in keys}


# --- the run ---------------------------------------------------------------------------------------


def _resolve_profile(opts: TrainOptions) -> Profile:
    if opts.strategy not in STRATEGIES:
        raise PvbenchError(f"unknown strategy '{opts.strategy}'; known: {', '.join(STRATEGIES)}")
    profile = get_profile(opts.profile).for_variant(opts.variant)
    profile = dataclasses.replace(profile, **_STRATEGY_SETTINGS[opts.strategy])
    overrides = dict(opts.overrides)
    if not opts.augment:
        overrides["augment"] = AugmentConfig(enabled=False)
    if opts.num_workers is not None:
        overrides["num_workers"] = opts.num_workers
    if opts.checkpoint_every is not None:
        overrides["checkpoint_every"] = opts.checkpoint_every
    return profile.with_overrides(**overrides)


def train(opts: TrainOptions) -> TrainResult:
    """Train one model; see the module docstring. Returns a :class:`TrainResult`.

    Raises:
        PvbenchError: for an unknown variant / profile / object, a missing or
            empty dataset, a corrupt or mismatching checkpoint, a resume with
            other settings, a model folder that already holds a checkpoint
            (without ``resume`` or ``overwrite``), or a loss that is not finite.
    """
    get_variant(opts.variant)  # unknown variant: error listing the known ones
    profile = _resolve_profile(opts)
    if opts.strategy == "vc-head" and opts.init_from is None:
        raise PvbenchError("strategy 'vc-head' starts from a trained pvnet checkpoint: pass --init-from CHECKPOINT")
    if opts.resume and opts.overwrite:
        raise PvbenchError("--resume and --overwrite exclude each other")
    if not opts.objects:
        raise PvbenchError("no objects given (e.g. --objects duck)")
    device = resolve_device(opts.device)
    source = _open_source(opts.data, opts.split)
    obj_ids = source.models.resolve(",".join(opts.objects))
    names = [source.models.info(i).name for i in obj_ids]
    spec = InputSpec(profile.input_scale)
    dataset = PoseDataset(
        source, obj_ids, spec, profile.crop, profile.augment, num_keypoints=opts.num_keypoints,
        seed=opts.seed, with_vertex=False, cache=profile.cache_images,
    )
    batch_size = min(profile.batch_size, len(dataset))
    steps_per_epoch = max(1, len(dataset) // batch_size)
    total_steps = profile.steps if profile.steps is not None else profile.epochs * steps_per_epoch
    checkpoint_every = profile.checkpoint_every or (steps_per_epoch if profile.epochs is not None else 0)
    data_info = {"root": str(source.root.resolve()), "split": source.split,
                 "manifest_hash": manifest_hash(source.root), "images": len(dataset)}
    model_config = {"num_keypoints": opts.num_keypoints, "width": profile.width, "num_classes": len(obj_ids),
                    **{k: list(v) if isinstance(v, tuple) else v for k, v in profile.model_options}}
    loss_options = _loss_options(opts.variant, spec)
    loss_weights = loss_weights_for(profile, opts.num_keypoints)
    init_info = None
    if opts.init_from is not None:
        init_path = Path(opts.init_from).expanduser()
        init_info = {"path": str(init_path.resolve()), "sha256": _file_sha256(init_path) if init_path.is_file() else None}
    backbone = None
    if opts.backbone_weights is not None:
        bpath = Path(opts.backbone_weights).expanduser()
        if not bpath.is_file():
            raise PvbenchError(f"{bpath}: backbone weights file not found")
        backbone = {"path": str(bpath.resolve()), "sha256": _file_sha256(bpath)}
    run_config = {
        "variant": opts.variant, "objects": names, "object_ids": obj_ids, "model": model_config,
        "profile": profile.to_dict(), "input": spec.to_dict(), "seed": opts.seed, "strategy": opts.strategy,
        "init_from": init_info, "backbone_weights": backbone, "loss": {"weights": loss_weights, "options": loss_options},
        "data": {k: data_info[k] for k in ("root", "split", "manifest_hash")}, "batch_size_used": batch_size,
    }
    run_config = json.loads(json.dumps(run_config))
    run_hash = config_hash(run_config)

    out = Path(opts.out).expanduser().resolve() if opts.out else default_model_dir(opts.variant, names, profile.name)
    ckpt_path, log_path = out / CHECKPOINT_FILE, out / LOG_FILE
    resume_state = None
    if opts.resume:
        if not ckpt_path.is_file():
            raise PvbenchError(f"--resume: {ckpt_path} not found (nothing to resume; drop --resume to start)")
        resume_state = load_checkpoint(ckpt_path, variant=opts.variant, objects=names,
                                       num_classes=len(obj_ids), num_keypoints=opts.num_keypoints)
        diffs = config_differences(resume_state.meta.train_config, run_config)
        if diffs:
            raise PvbenchError(
                f"--resume: {ckpt_path} was trained with other settings ("
                + "; ".join(diffs[:6]) + (f"; +{len(diffs) - 6} more" if len(diffs) > 6 else "")
                + "); use the same options, or another --out / --overwrite to start again"
            )
    elif ckpt_path.exists() and not opts.overwrite:
        raise PvbenchError(
            f"{out} already holds a checkpoint; pass --resume to continue it, --overwrite to start again, "
            f"or choose another --out"
        )

    trainable = ["head"] if opts.strategy == "vc-head" else None
    with deterministic_mode(opts.deterministic, device):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(_seed_int(opts.seed, 0x1417))
            cfg = dict(model_config)
            if backbone is not None and resume_state is None:
                cfg["backbone_weights"] = backbone["path"]
            model = create_model(opts.variant, **cfg)
        init_meta = None
        if opts.init_from is not None and resume_state is None:
            init_meta = _init_from(model, Path(opts.init_from).expanduser(), objects=names,
                                   num_keypoints=opts.num_keypoints)
        if trainable is not None:
            freeze_all_but(model, trainable)
        model.to(device)
        params = [p for p in model.parameters() if p.requires_grad]
        optimizer = torch.optim.Adam(params, lr=profile.lr, weight_decay=profile.weight_decay)
        start_step, elapsed_before = 0, 0.0
        if resume_state is not None:
            load_state_checked(model, resume_state.model_state, ckpt_path)
            if resume_state.optimizer_state is not None:
                try:
                    optimizer.load_state_dict(resume_state.optimizer_state)
                except (ValueError, KeyError, RuntimeError) as exc:
                    raise PvbenchError(f"{ckpt_path}: optimizer state does not fit: {exc}") from None
            start_step, elapsed_before = resume_state.meta.step, resume_state.meta.elapsed_s
            kept = _read_log(log_path, up_to=start_step)
            _rewrite_log(log_path, kept)
        else:
            out.mkdir(parents=True, exist_ok=True)
            _rewrite_log(log_path, [])

        def meta_at(step: int, elapsed: float) -> CheckpointMeta:
            return CheckpointMeta(
                variant=opts.variant, model_config=model_config,
                objects=tuple(ObjectRef(n, i) for n, i in zip(names, obj_ids)), input=spec,
                train_config=run_config, config_hash=run_hash, data=data_info, step=step,
                total_steps=total_steps, epoch=step // steps_per_epoch, finished=step >= total_steps,
                elapsed_s=elapsed,
                extra={"device": str(device), "pvbench_version": __version__, "torch_version": torch.__version__,
                       "profile": profile.name, "strategy": opts.strategy,
                       "init_from_variant": init_meta.variant if init_meta else None},
            )

        state = _Loop(opts, profile, model, optimizer, dataset, device, batch_size, steps_per_epoch,
                      total_steps, checkpoint_every, loss_options, loss_weights, trainable, log_path,
                      f"train {opts.variant} {'+'.join(names)} ({profile.name})")
        t_start = time.perf_counter()

        def save(step: int) -> None:
            elapsed = elapsed_before + time.perf_counter() - t_start
            meta = meta_at(step, elapsed)
            save_checkpoint(ckpt_path, model, meta, optimizer)
            _write_description(out, meta, profile, log_path, device)

        images = state.run(start_step, save)
        wall = time.perf_counter() - t_start
    records = _read_log(log_path)
    return TrainResult(
        out_dir=out, checkpoint=ckpt_path, log=log_path, start_step=start_step, steps=max(start_step, state.step),
        total_steps=total_steps, initial_losses=_mean_terms(records[:5]), final_losses=_mean_terms(records[-5:]),
        wall_s=wall, images_per_s=images / wall if wall > 0 else 0.0, device=str(device),
    )


def _rewrite_log(path: Path, records: Sequence[Mapping[str, Any]]) -> None:
    from pvbench.dataset.atomic import atomic_write_text

    atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in records))


def _write_description(out: Path, meta: CheckpointMeta, profile: Profile, log_path: Path, device: torch.device) -> None:
    records = _read_log(log_path)
    write_model_json(out, {
        "variant": meta.variant,
        "objects": [{"name": o.name, "id": o.id} for o in meta.objects],
        "object": meta.objects[0].name if len(meta.objects) == 1 else None,
        "object_id": meta.objects[0].id if len(meta.objects) == 1 else None,
        "num_keypoints": meta.num_keypoints,
        "num_classes": meta.num_classes,
        "model_config": meta.model_config,
        "profile": profile.name,
        "input_scale": meta.input.input_scale,
        "input": meta.input.to_dict(),
        "crop": list(profile.crop),
        "data": meta.data,
        "strategy": meta.extra.get("strategy"),
        "initial_losses": _mean_terms(records[:5]),
        "final_losses": _mean_terms(records[-5:]),
        "steps": meta.step,
        "total_steps": meta.total_steps,
        "epoch": meta.epoch,
        "finished": meta.finished,
        "wall_time_s": round(meta.elapsed_s, 3),
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "precision": "bf16 autocast" if resolve_amp(profile.amp, device) else "fp32",
        "checkpoint": CHECKPOINT_FILE,
        "log": LOG_FILE,
        "config_hash": meta.config_hash,
        "pvbench_version": __version__,
        "torch_version": torch.__version__,
    })


class _Loop:
    """The optimisation loop (kept apart from :func:`train`'s set-up)."""

    def __init__(self, opts: TrainOptions, profile: Profile, model: nn.Module, optimizer: torch.optim.Optimizer,
                 dataset: PoseDataset, device: torch.device, batch_size: int, steps_per_epoch: int,
                 total_steps: int, checkpoint_every: int, loss_options: Mapping[str, Any],
                 loss_weights: Mapping[str, float],
                 trainable: Sequence[str] | None, log_path: Path, title: str) -> None:
        self.opts, self.profile, self.model, self.optimizer = opts, profile, model, optimizer
        self.dataset, self.device, self.batch_size = dataset, device, batch_size
        self.steps_per_epoch, self.total_steps, self.checkpoint_every = steps_per_epoch, total_steps, checkpoint_every
        self.loss_options, self.trainable, self.log_path, self.title = dict(loss_options), trainable, log_path, title
        self.loss_weights = dict(loss_weights)
        self.use_bf16 = resolve_amp(profile.amp, device)
        self.step = 0

    def _batches(self, start: int) -> Iterator[tuple[int, dict[str, Tensor]]]:
        step = start
        while step < self.total_steps:
            epoch, offset = divmod(step, self.steps_per_epoch)
            self.dataset.set_epoch(epoch)
            batches = epoch_batches(len(self.dataset), self.batch_size, self.opts.seed, epoch)[offset:]
            batches = batches[: self.total_steps - step]
            loader = DataLoader(self.dataset, batch_sampler=batches, num_workers=self.profile.num_workers,
                                collate_fn=default_collate, pin_memory=self.device.type == "cuda")
            for batch in loader:
                yield epoch, batch
                step += 1

    def _step(self, batch: Mapping[str, Tensor], step: int) -> dict[str, float]:
        dev, nb = self.device, self.device.type == "cuda"
        image = batch["image"].to(dev, non_blocking=nb)
        mask = batch["mask"].to(dev, non_blocking=nb)
        kps = batch["keypoints_2d"].to(dev, non_blocking=nb)
        labels = {"mask": mask, "vertex": batch_vector_field(mask, kps, self.dataset.num_classes), "keypoints_2d": kps}
        lr = learning_rate(self.profile, step, self.steps_per_epoch, self.total_steps)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        _set_train_mode(self.model, self.trainable)
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=self.use_bf16):
            outputs = self.model(image)
        outputs = {k: v.float() for k, v in outputs.items()}
        terms = total_loss(self.opts.variant, outputs, labels, e_weight_at(self.loss_weights, self.profile, step, self.total_steps),
                           **self.loss_options)
        loss = terms["total"]
        if not torch.isfinite(loss):
            raise PvbenchError(f"the loss is not finite at step {step + 1} ({float(loss)}); try a lower --lr")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return {k: float(v.detach()) for k, v in terms.items()} | {"lr": lr}

    def run(self, start: int, save: Any) -> int:
        """Train from step ``start`` to the end; returns the number of images seen."""
        self.step = start
        progress = Progress(self.total_steps, self.title, unit="step", initial=start, enabled=self.opts.progress)
        smooth: dict[str, float] = {}
        images = 0
        t_prev = time.perf_counter()
        t0 = t_prev
        in_update = False
        try:
            with open(self.log_path, "a") as log:
                for epoch, batch in self._batches(start):
                    in_update = True
                    values = self._step(batch, self.step)
                    self.step += 1
                    in_update = False
                    now = time.perf_counter()
                    n = int(batch["image"].shape[0])
                    images += n
                    ips = n / max(now - t_prev, 1e-9)
                    t_prev = now
                    losses = {k: values[k] for k in ("total", "vec", "sem", "e") if k in values}
                    record = {"step": self.step, "epoch": epoch, "lr": values["lr"], **losses,
                              "images_per_s": round(ips, 3), "time_s": round(now - t0, 3)}
                    log.write(json.dumps(record) + "\n")
                    log.flush()
                    smooth = {k: v if k not in smooth else 0.9 * smooth[k] + 0.1 * v
                              for k, v in (losses | {"img/s": ips}).items()}
                    progress.update(1, " ".join(f"{k} {v:.3f}" for k, v in smooth.items() if k != "img/s")
                                    + f" {smooth['img/s']:.0f} img/s")
                    if self.step == self.total_steps or (self.checkpoint_every and self.step % self.checkpoint_every == 0):
                        save(self.step)
        except KeyboardInterrupt:
            progress.close()
            if not in_update and self.step > start:
                save(self.step)  # between two updates: a consistent state to --resume from
            raise
        progress.close()
        return images
