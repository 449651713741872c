"""Initialisation and freezing strategies of a run (``TrainOptions.strategy``).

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
``frozen-encoder``
    Keep the (pretrained) encoder as it starts and train the rest.
``amodal-branch``
    Start from a trained network (``init_from``, required) and train its
    amodal branch alone (``--amodal-branch``,
    :class:`~pvbench.pvnet.networks.AmodalBranch`; a checkpoint without one
    starts it fresh): every other weight stays bit-identical, so the poses
    voted from it are the checkpoint's and only the rotation search's choice
    can change.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from pvbench.errors import PvbenchError

from .checkpoint import CheckpointMeta, load_checkpoint

__all__ = ["STRATEGIES", "STRATEGY_SETTINGS", "freeze_all_but", "init_from", "set_train_mode", "trainable_modules"]

STRATEGIES = ("full", "vc-head", "frozen-encoder", "amodal-branch")
#: Profile settings a strategy changes (before the user's overrides).
STRATEGY_SETTINGS: Mapping[str, Mapping[str, Any]] = {"full": {}, "vc-head": {"lr": 5e-3}, "frozen-encoder": {},
                                                      "amodal-branch": {}}
#: The modules that ``frozen-encoder`` trains: every top-level module of a variant but the encoder.
BEYOND_ENCODER = ("bottleneck", "decoder", "refine", "head", "amodal_branch")
#: the parameters of the amodal branch (a checkpoint without them starts a network with one fresh)
BRANCH_PREFIX = "amodal_branch."


def trainable_modules(strategy: str) -> tuple[str, ...] | None:
    """The modules a strategy trains (``None``: every one)."""
    if strategy == "vc-head":
        return ("head",)
    if strategy == "frozen-encoder":
        return BEYOND_ENCODER
    if strategy == "amodal-branch":
        return ("amodal_branch",)
    return None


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


def set_train_mode(model: nn.Module, trainable: Sequence[str] | None) -> None:
    """Train mode; with ``trainable``, only those modules (frozen ones stay in eval: BN stats fixed)."""
    if trainable is None:
        model.train()
        return
    model.eval()
    for name, module in model.named_modules():
        if any(name == t or name.startswith(t + ".") for t in trainable):
            module.train()


def init_from(model: nn.Module, path: Path, *, objects: Sequence[str], num_keypoints: int) -> CheckpointMeta:
    """Copy a checkpoint's weights into ``model``; the head's leading rows when it is larger.

    Every tensor but ``head.*`` must match by name and shape; the head's output
    rows are ``[seg | amodal | vertex | conf]``, so a ``pvnet`` head's rows are the first
    rows of a ``pvnet-vc`` head of the same ``amodal`` setting and are copied, the
    rest keep their fresh init.

    A network without amodal masks also starts one that predicts them (``--amodal``
    from a plain ``pvnet``, e.g. its last layer trained with ``vc-head``): its seg,
    vertex and confidence rows go to their places, and each object's amodal row
    starts as the visible mask's log-odds (the object's seg row minus the
    background's), so the amodal mask starts as the visible one. A network with
    an amodal branch (``--amodal-branch``) has the plain head; from a checkpoint
    without the branch its branch keeps its fresh init (``amodal-branch``
    strategy).

    Raises:
        PvbenchError: the weights do not fit, or the checkpoint predicts amodal masks
            and this network does not.

    Returns:
        the checkpoint's metadata.
    """
    loaded = load_checkpoint(path, objects=list(objects), num_classes=len(objects), num_keypoints=num_keypoints)
    mc = loaded.meta.model_config
    theirs = bool(mc.get("amodal", False)) and not bool(mc.get("amodal_branch", False))  # amodal rows in its head
    ours = bool(getattr(model.config, "head_amodal", False))
    if theirs and not ours:  # its amodal rows would land on the vertex rows
        raise PvbenchError(f"{loaded.path}: its network predicts amodal masks by rows of its head and this one "
                           "does not; train this one with --amodal (and no --amodal-branch) too")
    own = model.state_dict()
    body = {k: v for k, v in loaded.model_state.items() if not k.startswith("head.")}
    own_body = {k for k in own if not k.startswith("head.")}
    if not any(k.startswith(BRANCH_PREFIX) for k in body):  # a network without the branch: ours starts fresh
        own_body = {k for k in own_body if not k.startswith(BRANCH_PREFIX)}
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
            if ours and not theirs:
                _copy_into_amodal_head(src, dst, len(objects))
                continue
            rows = min(src.shape[0], dst.shape[0])
            dst[:rows].copy_(src[:rows])
    return loaded.meta


def _copy_into_amodal_head(src: torch.Tensor, dst: torch.Tensor, c: int) -> None:
    """A plain head's rows ``[seg | vertex | conf]`` into an amodal head's ``[seg | amodal | vertex | conf]``
    (``c`` objects): the amodal rows are the seg rows' log-odds of each object against the background."""
    seg = c + 1
    dst[:seg].copy_(src[:seg])
    dst[seg:seg + c].copy_(src[1:seg] - src[:1])
    rest = min(src.shape[0] - seg, dst.shape[0] - seg - c)
    dst[seg + c:seg + c + rest].copy_(src[seg:seg + rest])
