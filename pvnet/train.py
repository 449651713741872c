r"""Training a PVNet variant: the entry point and the optimisation loop.

Entry point: :func:`train` with :class:`TrainOptions` (the CLI
``pvbench train`` fills them in). One run trains one network on one or more
objects of one dataset split and writes a model folder (see
:mod:`pvbench.pvnet.checkpoint`): ``checkpoint.pt``, ``train_log.jsonl`` and
``model.json`` (:mod:`pvbench.pvnet.records`).

A run's settings come from its profile (:mod:`pvbench.pvnet.profiles`, with
the settings the variant's registry entry sets for that profile), then its
strategy (:mod:`pvbench.pvnet.strategies`), then the user's overrides. The
learning rate and loss weights per step are in :mod:`pvbench.pvnet.schedule`,
the device and precision in :mod:`pvbench.pvnet.device`.

Determinism: every random draw is seeded (weights from ``seed`` through a
forked torch RNG, data order from ``SeedSequence([seed, epoch])``,
augmentation from ``SeedSequence([seed, epoch, index])``). With
``deterministic=True`` ``torch.use_deterministic_algorithms`` is on as well:
two CPU runs with the same options give bit-identical weights, and a resumed
run continues exactly where the uninterrupted one would be. On CUDA the
bilinear upsampling backward has no deterministic kernel, so there it runs
with ``warn_only=True`` and bit-identity is not promised.

Losses: :func:`pvbench.pvnet.losses.total_loss` with the profile's weights;
``pvnet-vc``'s ``u_d`` is scaled by ``1 / input_scale`` (it is defined per
pixel of the network input).
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from pvbench import __version__
from pvbench.dataset.manifest import config_hash, manifest_hash
from pvbench.dataset.reader import BopDataset, list_splits
from pvbench.errors import PvbenchError

from .checkpoint import (
    CHECKPOINT_FILE,
    LOG_FILE,
    CheckpointMeta,
    LoadedCheckpoint,
    ObjectRef,
    default_model_dir,
    load_checkpoint,
    load_state_checked,
    save_checkpoint,
)
from . import distributed
from .crops import CropSpec, first_pass_scale
from .pretrain import encoder_record, load_encoder
from .data import AugmentConfig, InputSpec, PoseDataset
from .determinism import deterministic_mode, epoch_batches, seed_int
from .device import native_bf16, resolve_amp, resolve_device
from .losses import DEFAULT_U_D
from .loop import LoopSettings, TrainingLoop
from .profiles import PROFILES, Profile, get_profile, list_profiles, register_profile
from .records import mean_terms, read_log, rewrite_log, write_description
from .registry import create_model, get_variant
from .schedule import e_weight_at, learning_rate, loss_weights_for
from .strategies import STRATEGIES, STRATEGY_SETTINGS, freeze_all_but, init_from, trainable_modules

__all__ = [
    "PROFILES",
    "STRATEGIES",
    "LoopSettings",
    "Profile",
    "TrainOptions",
    "TrainResult",
    "config_differences",
    "deterministic_mode",
    "e_weight_at",
    "epoch_batches",
    "freeze_all_but",
    "get_profile",
    "learning_rate",
    "list_profiles",
    "loss_weights_for",
    "native_bf16",
    "register_profile",
    "resolve_amp",
    "resolve_device",
    "train",
]


# --- options and results ----------------------------------------------------------------------


@dataclass(frozen=True)
class TrainOptions:
    """Everything one training run needs.

    Attributes:
        variant: registry name (``pvnet``, ``pvnet-vc``, ``cos-pvnet``, ...).
        objects: object names; one (default use) or several in one model.
        data: dataset folder (BOP layout), or several whose images are pooled
            (each must hold the trained objects with the same models).
        split: dataset split; None: ``train`` (or BOP's ``train_pbr``) if present, else the only split.
        profile: profile name.
        overrides: profile fields to override (``epochs``, ``steps``,
            ``batch_size``, ``lr``, ``width``, ``input_scale``, ``crop``, ...),
            and ``crop_scale_range`` / ``background_crops`` / ``colour_prob``, the augmentation's
            object-crop scale jitter, share of crops centred off the object and share of strong colour jitter.
        out: model folder; None: :func:`~pvbench.pvnet.checkpoint.default_model_dir`.
        resume: continue the checkpoint in ``out`` (the settings must match).
        overwrite: replace an existing model folder's checkpoint and log.
        device: ``"auto"`` (CUDA when present), ``"cpu"``, ``"cuda"``, ``"cuda:1"`` ...
        deterministic: deterministic algorithms (bit-identical on CPU).
        seed: seed of weights, data order and augmentation.
        strategy: ``"full"``, ``"vc-head"``, ``"frozen-encoder"`` or ``"amodal-branch"``
            (:mod:`pvbench.pvnet.strategies`).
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
    data: Path | Sequence[Path]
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
        wall_s: this run's wall time (seconds); images_per_s: its mean throughput.
        device: where it trained.
        deviations: where the run departs from its profile's source (e.g. the
            ``paper`` profile without ImageNet weights); empty when none.
        rank, world: this process and the number of data-parallel processes (0, 1: one process).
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
    deviations: tuple[str, ...] = ()
    rank: int = 0
    world: int = 1


# --- helpers -----------------------------------------------------------------------------------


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


def added_setting_defaults() -> dict[str, Any]:
    """Dotted settings whose absence from an older checkpoint means their default.

    A profile field or loss weight added to pvbench after a checkpoint was
    written is missing from its config; pvbench's rule for new options is
    that the default does what the older version did, so such a key equal to
    its default is not a difference (a resume of an older run goes on).
    """
    import dataclasses

    from .losses import LossWeights
    from .profiles import Profile

    out: dict[str, Any] = {}
    for f in dataclasses.fields(Profile):
        if f.default is not dataclasses.MISSING and isinstance(f.default, (int, float, str, bool)):
            out[f"profile.{f.name}"] = f.default
    out["loss.weights.l_proxy"] = LossWeights.l_proxy
    added_augment = AugmentConfig().to_dict()
    for name in ("background_crops", "colour_prob", "colour_gain", "colour_offset", "saturation"):
        out[f"profile.augment.{name}"] = added_augment[name]
    return out


def config_differences(old: Mapping[str, Any], new: Mapping[str, Any],
                       defaults: Mapping[str, Any] | None = None) -> list[str]:
    """``["lr: 0.001 -> 0.002", ...]`` for every setting that differs (nested keys dotted).

    ``defaults``: a key missing from ``old`` whose value in ``new`` equals its default here is
    no difference (:func:`added_setting_defaults`).
    """
    a, b = _flatten(old), _flatten(new)
    defaults = defaults or {}
    same = lambda k: a.get(k) == b.get(k) or (k not in a and k in defaults and b.get(k) == defaults[k])  # noqa: E731
    return [f"{k}: {a.get(k, '(unset)')} -> {b.get(k, '(unset)')}" for k in sorted(set(a) | set(b)) if not same(k)]


def _open_sources(data: Path | Sequence[Path], split: str | None, objects: Sequence[str]):
    """One dataset, or a :class:`PooledSource` of several (the same split name in each)."""
    folders = [data] if isinstance(data, (str, Path)) else list(data)
    if not folders:
        raise PvbenchError("--data: give at least one dataset folder")
    sources = [_open_source(f, split) for f in folders]
    if len(sources) == 1:
        return sources[0]
    return PooledSource(sources, objects)


class PooledSource:
    """Several datasets read as one (their labels in order; each image loads from its own dataset).

    Offers what :class:`~pvbench.pvnet.data.PoseDataset` and the trainer read
    of a :class:`~pvbench.dataset.reader.BopDataset`: ``labels``, ``load``,
    ``keypoints_2d``, ``models`` (the first dataset's), ``root`` and ``split``
    (the first one's), ``roots`` / ``splits`` (all), ``object_ids()``.
    """

    def __init__(self, sources: Sequence[BopDataset], objects: Sequence[str]) -> None:
        first = sources[0]
        for other in sources[1:]:
            for name in objects:
                a, b = _model_of(first, name), _model_of(other, name)
                if b is None:
                    raise PvbenchError(f"--data {other.root}: it has no model of {name} (the first dataset has)")
                if a is not None and abs(a.diameter - b.diameter) > 1e-6:
                    raise PvbenchError(f"--data {other.root}: its model of {name} is not the first dataset's "
                                       f"(diameter {b.diameter * 1000:.2f} mm against {a.diameter * 1000:.2f} mm)")
        self.sources = list(sources)
        self.models = first.models
        self.root, self.split = first.root, first.split
        self.roots = [s.root for s in self.sources]
        self.splits = [s.split for s in self.sources]
        self.labels = [lab for s in self.sources for lab in s.labels]
        self._owner = {id(lab): s for s in self.sources for lab in s.labels}

    def object_ids(self) -> list[int]:
        return sorted({i for s in self.sources for i in s.object_ids()})

    def load(self, lab, *args, **kwargs):
        return self._owner[id(lab)].load(lab, *args, **kwargs)

    def keypoints_2d(self, lab, *args, **kwargs):
        return self._owner[id(lab)].keypoints_2d(lab, *args, **kwargs)


def _model_of(source: BopDataset, name: str):
    ids = source.models.ids
    return source.models.info(ids[name]) if name in ids else None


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


# --- the set-up --------------------------------------------------------------------------------


#: overrides that set a field of the augmentation: (name, CLI flag, what it does, type, for object-centric crops
#: only)
_AUGMENT_OVERRIDES = (
    ("crop_scale_range", "--crop-jitter", "jitters object-centric crops", lambda v: tuple(float(x) for x in v), True),
    ("background_crops", "--background-crops", "places object-centric crops elsewhere", float, True),
    ("colour_prob", "--colour-aug", "jitters the colours", float, False),
)


def _resolve_profile(opts: TrainOptions) -> Profile:
    """The profile, with the variant's settings, the strategy's and the user's overrides."""
    if opts.strategy not in STRATEGIES:
        raise PvbenchError(f"unknown strategy '{opts.strategy}'; known: {', '.join(STRATEGIES)}")
    profile = get_profile(opts.profile).for_variant(opts.variant)
    profile = dataclasses.replace(profile, **STRATEGY_SETTINGS[opts.strategy])
    overrides = dict(opts.overrides)
    # fields of the profile's augmentation (some act on object-centric crops only)
    fields = {}
    for name, flag, what, convert, object_crops_only in _AUGMENT_OVERRIDES:
        value = overrides.pop(name, None)
        if value is None:
            continue
        if object_crops_only and not overrides.get("object_crop", profile.object_crop):
            raise PvbenchError(f"{name} ({flag}) {what}: the profile '{profile.name}' has none (give --object-crop SIDE)")
        fields[name] = convert(value)
    if fields:
        overrides["augment"] = dataclasses.replace(profile.augment, **fields)
    if not opts.augment:
        overrides["augment"] = AugmentConfig(enabled=False)
    if opts.num_workers is not None:
        overrides["num_workers"] = opts.num_workers
    if opts.checkpoint_every is not None:
        overrides["checkpoint_every"] = opts.checkpoint_every
    return profile.with_overrides(**overrides)


def _checked_profile(opts: TrainOptions) -> Profile:
    """The run's profile, after the checks that need no data."""
    get_variant(opts.variant)  # unknown variant: error listing the known ones
    profile = _resolve_profile(opts)
    if opts.strategy == "vc-head" and opts.init_from is None:
        raise PvbenchError("strategy 'vc-head' starts from a trained pvnet checkpoint: pass --init-from CHECKPOINT")
    if opts.strategy == "amodal-branch" and (opts.init_from is None or not profile.amodal_branch):
        raise PvbenchError("strategy 'amodal-branch' trains the amodal branch alone on a trained network: pass "
                           "--init-from CHECKPOINT and --amodal-branch")
    if opts.resume and opts.overwrite:
        raise PvbenchError("--resume and --overwrite exclude each other")
    if not opts.objects:
        raise PvbenchError("no objects given (e.g. --objects duck)")
    return profile


@dataclass(frozen=True)
class _Setup:
    """What :func:`train` decides before a model exists (lengths in optimiser steps)."""

    profile: Profile
    device: torch.device
    dataset: PoseDataset
    names: list[str]
    obj_ids: list[int]
    spec: InputSpec
    batch_size: int
    steps_per_epoch: int
    total_steps: int
    checkpoint_every: int
    data_info: dict[str, Any]
    model_config: dict[str, Any]
    loss_options: dict[str, Any]
    loss_weights: dict[str, float]
    backbone: dict[str, Any] | None
    run_config: dict[str, Any]
    run_hash: str
    out: Path

    @property
    def checkpoint(self) -> Path:
        return self.out / CHECKPOINT_FILE

    @property
    def log(self) -> Path:
        return self.out / LOG_FILE


def _weight_files(opts: TrainOptions) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """``(init_from, backbone_weights)`` as ``{"path", "sha256"}`` records (None when not given)."""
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
    return init_info, backbone


def _setup(opts: TrainOptions) -> _Setup:
    """Profile, device, data, lengths, configs and the run's config hash."""
    profile = _checked_profile(opts)
    device = resolve_device(opts.device)
    source = _open_sources(opts.data, opts.split, opts.objects)
    obj_ids = source.models.resolve(",".join(opts.objects))
    names = [source.models.info(i).name for i in obj_ids]
    spec = InputSpec(profile.input_scale)
    crop_spec = CropSpec(profile.object_crop, profile.object_fraction) if profile.object_crop else None
    dataset = PoseDataset(
        source, obj_ids, spec, profile.crop, profile.augment, num_keypoints=opts.num_keypoints,
        seed=opts.seed, with_vertex=False, cache=profile.cache_images, object_crop=crop_spec, amodal=profile.amodal,
    )
    if crop_spec is not None:
        # the first (whole-image) pass runs at the scale that gives the training objects their crop size
        spec = InputSpec(first_pass_scale(crop_spec, dataset.projected_diameters()))
    batch_size = min(profile.batch_size, len(dataset))
    steps_per_epoch = max(1, len(dataset) // batch_size)
    total_steps = profile.steps if profile.steps is not None else profile.epochs * steps_per_epoch
    checkpoint_every = profile.checkpoint_every or (steps_per_epoch if profile.epochs is not None else 0)
    if isinstance(source, PooledSource):  # several datasets: a list per field
        data_info = {"root": [str(r.resolve()) for r in source.roots], "split": list(source.splits),
                     "manifest_hash": [manifest_hash(r) for r in source.roots], "images": len(dataset)}
    else:
        data_info = {"root": str(source.root.resolve()), "split": source.split,
                     "manifest_hash": manifest_hash(source.root), "images": len(dataset)}
    model_config = {"num_keypoints": opts.num_keypoints, "width": profile.width, "num_classes": len(obj_ids),
                    **{k: list(v) if isinstance(v, tuple) else v for k, v in profile.model_options},
                    **({"amodal": True} if profile.amodal else {}),
                    **({"amodal_branch": True} if profile.amodal_branch else {})}
    loss_options = _loss_options(opts.variant, spec)
    loss_weights = loss_weights_for(profile, opts.num_keypoints)
    init_info, backbone = _weight_files(opts)
    encoder = encoder_record(profile.encoder) if backbone is None and init_info is None else None
    if opts.strategy == "frozen-encoder" and encoder is None and backbone is None and init_info is None:
        raise PvbenchError(f"strategy 'frozen-encoder' keeps the encoder as it starts, and the '{profile.name}' "
                           "profile starts it at random: give --encoder NAME|FILE, --init-from CHECKPOINT or "
                           "--backbone-weights FILE")
    run_config = {
        "variant": opts.variant, "objects": names, "object_ids": obj_ids, "model": model_config,
        "profile": profile.to_dict(), "input": spec.to_dict(), "seed": opts.seed, "strategy": opts.strategy,
        "init_from": init_info, "backbone_weights": backbone, "loss": {"weights": loss_weights, "options": loss_options},
        "data": {k: data_info[k] for k in ("root", "split", "manifest_hash")}, "batch_size_used": batch_size,
        "object_crop": crop_spec.to_dict() if crop_spec is not None else None,
        "encoder": encoder,
    }
    run_config = json.loads(json.dumps(run_config))
    out = Path(opts.out).expanduser().resolve() if opts.out else default_model_dir(opts.variant, names, profile.name)
    return _Setup(profile, device, dataset, names, obj_ids, spec, batch_size, steps_per_epoch, total_steps,
                  checkpoint_every, data_info, model_config, loss_options, loss_weights, backbone, run_config,
                  config_hash(run_config), out)


def _resume_state(opts: TrainOptions, setup: _Setup) -> LoadedCheckpoint | None:
    """The checkpoint to continue (``--resume``, same settings), or None to start; refuses to overwrite."""
    ckpt_path = setup.checkpoint
    if opts.resume:
        if not ckpt_path.is_file():
            raise PvbenchError(f"--resume: {ckpt_path} not found (nothing to resume; drop --resume to start)")
        state = load_checkpoint(ckpt_path, variant=opts.variant, objects=setup.names,
                                num_classes=len(setup.obj_ids), num_keypoints=opts.num_keypoints)
        diffs = config_differences(state.meta.train_config, setup.run_config, added_setting_defaults())
        if diffs:
            raise PvbenchError(
                f"--resume: {ckpt_path} was trained with other settings ("
                + "; ".join(diffs[:6]) + (f"; +{len(diffs) - 6} more" if len(diffs) > 6 else "")
                + "); use the same options, or another --out / --overwrite to start again"
            )
        return state
    if ckpt_path.exists() and not opts.overwrite:
        raise PvbenchError(
            f"{setup.out} already holds a checkpoint; pass --resume to continue it, --overwrite to start again, "
            f"or choose another --out"
        )
    return None


def _build_model(opts: TrainOptions, setup: _Setup, resuming: bool) -> tuple[nn.Module, CheckpointMeta | None]:
    """The network from the seeded init, ``--backbone-weights`` or ``--init-from``, frozen per strategy."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed_int(opts.seed, 0x1417))
        cfg = dict(setup.model_config)
        if setup.backbone is not None and not resuming:
            cfg["backbone_weights"] = setup.backbone["path"]
        model = create_model(opts.variant, **cfg)
    encoder = setup.run_config.get("encoder")
    if encoder is not None and not resuming:
        load_encoder(model.encoder, Path(encoder["path"]))
    init_meta = None
    if opts.init_from is not None and not resuming:
        init_meta = init_from(model, Path(opts.init_from).expanduser(), objects=setup.names,
                              num_keypoints=opts.num_keypoints)
    trainable = trainable_modules(opts.strategy)
    if trainable is not None:
        freeze_all_but(model, trainable)
    model.to(setup.device)
    return model, init_meta


def _restore(model: nn.Module, optimizer: torch.optim.Optimizer, state: LoadedCheckpoint | None,
             setup: _Setup, ema: nn.Module | None = None, write: bool = True) -> tuple[int, float, float]:
    """Load a resumed run's weights, optimizer and log (or start an empty log); ``(start step, wall s, CPU s)``.

    ``write`` False (data-parallel ranks other than 0): load, but leave the folder and the log alone.
    """
    if state is None:
        if write:
            setup.out.mkdir(parents=True, exist_ok=True)
            rewrite_log(setup.log, [])
        return 0, 0.0, 0.0
    if ema is not None:
        if state.trained_state is None:
            raise PvbenchError(f"{setup.checkpoint}: no optimised weights beside the average to resume from")
        load_state_checked(model, state.trained_state, setup.checkpoint)
        load_state_checked(ema.module, state.model_state, setup.checkpoint)
        ema.n_averaged.fill_(state.meta.step)
    else:
        load_state_checked(model, state.model_state, setup.checkpoint)
    if state.optimizer_state is not None:
        try:
            optimizer.load_state_dict(state.optimizer_state)
        except (ValueError, KeyError, RuntimeError) as exc:
            raise PvbenchError(f"{setup.checkpoint}: optimizer state does not fit: {exc}") from None
    start_step = state.meta.step
    if write:
        rewrite_log(setup.log, read_log(setup.log, up_to=start_step))
    return start_step, state.meta.elapsed_s, state.meta.cpu_s


def _meta(opts: TrainOptions, setup: _Setup, init_meta: CheckpointMeta | None, step: int,
          elapsed: float, cpu: float = 0.0) -> CheckpointMeta:
    """The checkpoint's metadata at optimiser step ``step``, ``elapsed`` wall (``cpu`` CPU) seconds into the run."""
    return CheckpointMeta(
        variant=opts.variant, model_config=setup.model_config,
        objects=tuple(ObjectRef(n, i) for n, i in zip(setup.names, setup.obj_ids)), input=setup.spec,
        train_config=setup.run_config, config_hash=setup.run_hash, data=setup.data_info, step=step,
        total_steps=setup.total_steps, epoch=step // setup.steps_per_epoch, finished=step >= setup.total_steps,
        elapsed_s=elapsed, cpu_s=cpu,
        extra={"device": str(setup.device), "pvbench_version": __version__, "torch_version": torch.__version__,
               "profile": setup.profile.name, "strategy": opts.strategy,
               "init_from_variant": init_meta.variant if init_meta else None,
               "deviations": run_deviations(opts, setup.profile)},
    )


# --- the run ---------------------------------------------------------------------------------------


def run_deviations(opts: TrainOptions, profile: Profile) -> list[str]:
    """Where this run departs from the papers its profile follows, or from the length the profile's
    other variants share (said in the log, model.json and tables)."""
    out = []
    if profile.name == "paper" and opts.backbone_weights is None and opts.init_from is None:
        out.append("paper profile without ImageNet weights: the encoder starts from scratch, where both papers "
                   "start from an ImageNet-pretrained ResNet-18 (--backbone-weights FILE)")
    shared = get_profile(profile.name) if profile.name in list_profiles() else None
    if (shared is not None and opts.strategy == "full" and "steps" not in opts.overrides
            and "epochs" not in opts.overrides and shared.steps and profile.steps
            and profile.steps != shared.steps):
        out.append(f"{profile.name} profile: {profile.steps:,} steps, where its other variants train "
                   f"{shared.steps:,} (about the same time where {opts.variant} computes {profile.steps / shared.steps:.2g}x "
                   f"their steps per second, as measured on a CPU with native bf16; model.json records this "
                   f"run's time)")
    return out


def _note_deviations(log: Path, deviations: Sequence[str]) -> None:
    """Say each deviation on stderr and as a ``note`` record of the step log (readers skip it)."""
    if not deviations:
        return
    with open(log, "a") as f:
        for text in deviations:
            f.write(json.dumps({"note": text}) + "\n")
    for text in deviations:
        print(f"pvbench train: note: {text}", file=sys.stderr)


def train(opts: TrainOptions) -> TrainResult:
    """Train one model; see the module docstring. Returns a :class:`TrainResult`.

    Raises:
        PvbenchError: for an unknown variant / profile / object, a missing or
            empty dataset, a corrupt or mismatching checkpoint, a resume with
            other settings, a model folder that already holds a checkpoint
            (without ``resume`` or ``overwrite``), or a loss that is not finite.
    """
    setup = _setup(opts)
    ctx = distributed.from_environment(setup.device)  # launched by torchrun: one process of a data-parallel group
    main = ctx is None or ctx.is_main
    try:
        resume_state = _resume_state(opts, setup)
        with deterministic_mode(opts.deterministic, setup.device):
            model, init_meta = _build_model(opts, setup, resuming=resume_state is not None)
            if ctx is not None:
                model = distributed.convert_batchnorm(model, setup.device)
            params = [p for p in model.parameters() if p.requires_grad]
            # torch's fused Adam: one kernel over all parameters (CPU and CUDA), a third of
            # the per-tensor loop's time on 2 cores; a resumed run keeps its saved setting
            optimizer = torch.optim.Adam(params, lr=setup.profile.lr, weight_decay=setup.profile.weight_decay,
                                         fused=setup.device.type in ("cpu", "cuda"))
            ema = weight_average(model, setup.profile.ema_decay)
            start_step, elapsed_before, cpu_before = _restore(model, optimizer, resume_state, setup, ema, write=main)
            deviations = run_deviations(opts, setup.profile)
            if main:
                _note_deviations(setup.log, deviations)
            net = None
            if ctx is not None:
                from torch.nn.parallel import DistributedDataParallel

                ids = [torch.cuda.current_device()] if setup.device.type == "cuda" else None
                net = DistributedDataParallel(model, device_ids=ids)
                distributed.barrier()  # rank 0 has set the folder up before any rank steps
            loop = TrainingLoop(_loop_settings(opts, setup), model, optimizer, setup.dataset, ema, dist=ctx, net=net)
            t_start, cpu_start = time.perf_counter(), time.process_time()

            def save(step: int) -> None:
                if not main:
                    return
                meta = _meta(opts, setup, init_meta, step, elapsed_before + time.perf_counter() - t_start,
                             cpu_before + time.process_time() - cpu_start)
                if ema is None:
                    save_checkpoint(setup.checkpoint, model, meta, optimizer)
                else:
                    save_checkpoint(setup.checkpoint, ema.module, meta, optimizer, trained=model)
                write_description(setup.out, meta, setup.profile, setup.log, setup.device)

            with distributed.global_pixel_counts(ctx):
                images = loop.run(start_step, save)
            wall = time.perf_counter() - t_start
    except BaseException:
        distributed.shutdown(ctx, wait=False)  # no barrier: the other ranks may never reach it
        raise
    distributed.shutdown(ctx)
    records = read_log(setup.log)
    return TrainResult(
        out_dir=setup.out, checkpoint=setup.checkpoint, log=setup.log, start_step=start_step,
        steps=max(start_step, loop.step), total_steps=setup.total_steps, initial_losses=mean_terms(records[:5]),
        final_losses=mean_terms(records[-5:]), wall_s=wall, images_per_s=images / wall if wall > 0 else 0.0,
        device=str(setup.device), deviations=tuple(deviations), rank=0 if ctx is None else ctx.rank,
        world=1 if ctx is None else ctx.world,
    )


def weight_average(model: nn.Module, decay: float) -> torch.optim.swa_utils.AveragedModel | None:
    """torch's exponential moving average of ``model``'s weights and buffers (None for ``decay == 0``).

    The average is what the checkpoint's ``model`` holds and what predictions
    use; BN statistics are averaged with the weights (``use_buffers``).
    """
    if not decay:
        return None
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    return AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)


def _loop_settings(opts: TrainOptions, setup: _Setup) -> LoopSettings:
    return LoopSettings(
        variant=opts.variant, profile=setup.profile, device=setup.device, seed=opts.seed,
        batch_size=setup.batch_size, steps_per_epoch=setup.steps_per_epoch, total_steps=setup.total_steps,
        checkpoint_every=setup.checkpoint_every, loss_options=dict(setup.loss_options),
        loss_weights=dict(setup.loss_weights), trainable=trainable_modules(opts.strategy), log_path=setup.log,
        title=f"train {opts.variant} {'+'.join(setup.names)} ({setup.profile.name})", progress=opts.progress,
    )
