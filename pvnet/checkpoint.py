"""Training checkpoints, the model folder and the workspace.

A trained model lives in a folder, by default
``$PVBENCH_WORKSPACE/models/<variant>-<objects>-<profile>/`` (the workspace is
``./workspace`` when ``PVBENCH_WORKSPACE`` is unset, made absolute when read):

=================== ===============================================================
``checkpoint.pt``   weights, optimizer state, step and the metadata below
``train_log.jsonl`` one JSON object per optimiser step: step, epoch, lr, each loss
                    term, images/s, wall time
``model.json``      what an evaluator needs to know without torch: variant, objects,
                    keypoints, profile, input scale, data path and manifest hash,
                    final losses, steps, wall time, device
=================== ===============================================================

:func:`discover_models` lists the folders under ``<workspace>/models/``.

The checkpoint is a ``torch.save`` of plain values only (dicts, lists, str,
numbers, tensors), so it loads with ``torch.load(weights_only=True)``, which
is the only way this module reads one: a checkpoint never runs code.
It is written atomically (a temporary file in the same folder, then
``os.replace``), so an interrupted save leaves the previous checkpoint intact.

Layout of the saved dict::

    {"format": "pvbench.pvnet.checkpoint", "format_version": 2,
     "meta": {...CheckpointMeta.to_dict()...},
     "model": state_dict, "optimizer": state_dict or None}

Example:
    >>> meta = CheckpointMeta.from_dict(read_checkpoint(path)["meta"])   # doctest: +SKIP
    >>> model, meta = load_model(path, device="cpu")                       # doctest: +SKIP
"""

from __future__ import annotations

import io
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from pvbench import workspace as _workspace
from pvbench.dataset.atomic import atomic_write_bytes, atomic_write_text
from pvbench.errors import PvbenchError

from .data import InputSpec
from .registry import create_model, get_variant

__all__ = [
    "CHECKPOINT_FILE",
    "CHECKPOINT_FORMAT",
    "LOG_FILE",
    "MODEL_JSON",
    "CheckpointMeta",
    "LoadedCheckpoint",
    "ObjectRef",
    "build_model",
    "default_model_dir",
    "discover_models",
    "load_checkpoint",
    "load_model",
    "read_checkpoint",
    "save_checkpoint",
    "workspace_root",
    "write_model_json",
]

CHECKPOINT_FORMAT = "pvbench.pvnet.checkpoint"
#: 2: the decoder's last stages keep at least 32 channels (and the head's outputs);
#: version-1 networks had narrower heads below width 1 and must be retrained.
FORMAT_VERSION = 2
CHECKPOINT_FILE = "checkpoint.pt"
LOG_FILE = "train_log.jsonl"
MODEL_JSON = "model.json"
WORKSPACE_ENV = _workspace.ENV


# --- the workspace ------------------------------------------------------------------


def workspace_root() -> Path:
    """The workspace folder: :func:`pvbench.workspace.root`."""
    return _workspace.root()


def default_model_dir(variant: str, object_names: Sequence[str], profile: str, workspace: Path | None = None) -> Path:
    """``<workspace>/models/<variant>-<obj1+obj2>-<profile>``: :func:`pvbench.workspace.model_dir`."""
    return _workspace.model_dir(variant, object_names, profile, workspace)


def discover_models(workspace: Path | None = None) -> list[Path]:
    """Model folders ``<workspace>/models/*/`` that hold a ``checkpoint.pt``, sorted."""
    root = _workspace.models_dir(workspace)
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if (p / CHECKPOINT_FILE).is_file())


# --- metadata ----------------------------------------------------------------------------


@dataclass(frozen=True)
class ObjectRef:
    """An object a model predicts: its name and (LINEMOD) id."""

    name: str
    id: int


@dataclass(frozen=True)
class CheckpointMeta:
    """What a checkpoint says about itself (all plain values).

    Attributes:
        variant: registry name.
        model_config: ``create_model`` keyword options (``num_keypoints``,
            ``width``, ``num_classes``, ...; never ``backbone_weights``).
        objects: the ``C`` objects, in output-channel order.
        input: :class:`~pvbench.pvnet.data.InputSpec` (scale and normalisation).
        train_config: the run's settings; a resume must match them
            (see :func:`pvbench.pvnet.train.config_differences`).
        config_hash: hash of ``train_config``.
        data: ``{"root", "split", "manifest_hash", "images"}`` of the training set.
        step, total_steps, epoch: progress.
        finished: True once ``step == total_steps``.
        elapsed_s: training wall time so far (over resumes).
        cpu_s: CPU time of the training process so far (over resumes; every
            thread, data-loader processes not counted): unlike the wall time,
            it does not grow while the run is paused or shares the cores.
        extra: free-form (device, versions ...).
    """

    variant: str
    model_config: dict[str, Any]
    objects: tuple[ObjectRef, ...]
    input: InputSpec
    train_config: dict[str, Any]
    config_hash: str
    data: dict[str, Any]
    step: int = 0
    total_steps: int = 0
    epoch: int = 0
    finished: bool = False
    elapsed_s: float = 0.0
    cpu_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def num_keypoints(self) -> int:
        return int(self.model_config.get("num_keypoints", 9))

    @property
    def num_classes(self) -> int:
        return int(self.model_config.get("num_classes", 1))

    def object_names(self) -> list[str]:
        return [o.name for o in self.objects]

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible dict (also what the checkpoint stores)."""
        return _plain({
            "variant": self.variant,
            "model_config": self.model_config,
            "objects": [{"name": o.name, "id": o.id} for o in self.objects],
            "input": self.input.to_dict(),
            "train_config": self.train_config,
            "config_hash": self.config_hash,
            "data": self.data,
            "step": self.step,
            "total_steps": self.total_steps,
            "epoch": self.epoch,
            "finished": self.finished,
            "elapsed_s": self.elapsed_s,
            "cpu_s": self.cpu_s,
            "extra": self.extra,
        })

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any], where: str | Path = "checkpoint") -> CheckpointMeta:
        """Parse :meth:`to_dict`'s output; a missing or malformed field raises :class:`PvbenchError`."""

        def need(key: str, kind: type | tuple[type, ...]) -> Any:
            if key not in raw:
                raise PvbenchError(f"{where}: checkpoint metadata lacks '{key}'")
            value = raw[key]
            if not isinstance(value, kind):
                raise PvbenchError(f"{where}: checkpoint metadata '{key}' has the wrong type ({type(value).__name__})")
            return value

        try:
            objects = tuple(ObjectRef(str(o["name"]), int(o["id"])) for o in need("objects", list))
            spec = InputSpec.from_dict(need("input", dict))
        except (KeyError, TypeError, ValueError) as exc:
            raise PvbenchError(f"{where}: malformed checkpoint metadata: {exc}") from None
        return cls(
            variant=need("variant", str),
            model_config=dict(need("model_config", dict)),
            objects=objects,
            input=spec,
            train_config=dict(need("train_config", dict)),
            config_hash=need("config_hash", str),
            data=dict(need("data", dict)),
            step=int(need("step", int)),
            total_steps=int(raw.get("total_steps", 0)),
            epoch=int(raw.get("epoch", 0)),
            finished=bool(raw.get("finished", False)),
            elapsed_s=float(raw.get("elapsed_s", 0.0)),
            cpu_s=float(raw.get("cpu_s", 0.0)),
            extra=dict(raw.get("extra", {})),
        )


def _plain(value: Any) -> Any:
    """Tuples -> lists, Paths -> str, numpy scalars -> Python, recursively (JSON-safe)."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (Path, str)):
        return str(value)  # also str subclasses such as torch.__version__ (TorchVersion)
    if hasattr(value, "item") and not isinstance(value, Tensor):  # numpy scalar
        return value.item()
    return value


# --- saving ------------------------------------------------------------------------------


def save_checkpoint(
    path: str | Path, model: nn.Module, meta: CheckpointMeta, optimizer: torch.optim.Optimizer | None = None,
    trained: nn.Module | None = None,
) -> None:
    """Write the checkpoint atomically (the old file stays intact if this is interrupted).

    ``model`` is what predictions use; with an average of the weights (EMA),
    ``model`` is the average and ``trained`` the optimised weights a resume
    continues from (stored as ``"trained"``).
    """
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": FORMAT_VERSION,
        "meta": meta.to_dict(),
        "model": state,
        "optimizer": None if optimizer is None else optimizer.state_dict(),
    }
    if trained is not None:
        payload["trained"] = {k: v.detach().cpu() for k, v in trained.state_dict().items()}
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())


def write_model_json(folder: str | Path, description: Mapping[str, Any]) -> Path:
    """Write ``model.json`` atomically; returns its path."""
    path = Path(folder) / MODEL_JSON
    atomic_write_text(path, json.dumps(_plain(dict(description)), indent=2, sort_keys=True) + "\n")
    return path


# --- loading -----------------------------------------------------------------------------


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint file with ``torch.load(weights_only=True)`` and check its envelope.

    Raises:
        PvbenchError: naming the file when it is missing, unreadable (corrupt,
            truncated, not a torch file, or holding anything but plain values
            and tensors) or not a pvbench PVNet checkpoint.
    """
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_FILE
    if not path.is_file():
        raise PvbenchError(f"{path}: checkpoint not found")
    try:
        raw = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt / foreign / unsafe file
        lines = [ln.strip() for ln in str(exc).strip().splitlines() if ln.strip()]
        key = [ln for ln in lines if "WeightsUnpickler error" in ln]
        first = (key or lines or [type(exc).__name__])[0]
        raise PvbenchError(
            f"{path}: cannot read the checkpoint with torch.load(weights_only=True) "
            f"(corrupt, truncated or not a pvbench checkpoint): {first[:300]}"
        ) from None
    if not isinstance(raw, Mapping) or raw.get("format") != CHECKPOINT_FORMAT:
        raise PvbenchError(f"{path}: not a pvbench PVNet checkpoint (no 'format': '{CHECKPOINT_FORMAT}' entry)")
    version = raw.get("format_version")
    if version != FORMAT_VERSION:
        hint = ("; its network predates the 32-channel head floor: train it again with this pvbench"
                if version == 1 else "")
        raise PvbenchError(f"{path}: checkpoint format version {version!r}; this pvbench reads {FORMAT_VERSION}{hint}")
    if not isinstance(raw.get("model"), Mapping) or not all(isinstance(v, Tensor) for v in raw["model"].values()):
        raise PvbenchError(f"{path}: checkpoint has no model state dict")
    if not isinstance(raw.get("meta"), Mapping):
        raise PvbenchError(f"{path}: checkpoint has no metadata")
    return dict(raw)


@dataclass(frozen=True)
class LoadedCheckpoint:
    """A validated checkpoint: metadata, model state and optimizer state (or None)."""

    path: Path
    meta: CheckpointMeta
    model_state: dict[str, Tensor]
    optimizer_state: dict[str, Any] | None
    trained_state: dict[str, Tensor] | None = None


def _describe_objects(objects: Sequence[ObjectRef] | Sequence[str]) -> str:
    names = [o.name if isinstance(o, ObjectRef) else str(o) for o in objects]
    return f"{len(names)} object{'s' if len(names) != 1 else ''} ({', '.join(names)})"


def load_checkpoint(
    path: str | Path,
    *,
    variant: str | None = None,
    objects: Sequence[str] | None = None,
    num_classes: int | None = None,
    num_keypoints: int | None = None,
    map_location: str | torch.device = "cpu",
) -> LoadedCheckpoint:
    """Read and validate a checkpoint, optionally against what the caller expects.

    Args:
        path: ``checkpoint.pt`` or its folder.
        variant: the variant it must be (None: any registered variant).
        objects: the object names it must predict, in order.
        num_classes: the object count it must have.
        num_keypoints: the keypoint count it must have.

    Raises:
        PvbenchError: for a missing / corrupt file, an unknown variant, or a
            variant, object count, object list or keypoint count other than
            the expected one.
    """
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_FILE
    raw = read_checkpoint(path, map_location)
    meta = CheckpointMeta.from_dict(raw["meta"], path)
    try:
        get_variant(meta.variant)
    except PvbenchError as exc:
        raise PvbenchError(f"{path}: {exc}") from None
    if variant is not None and meta.variant != variant:
        raise PvbenchError(f"{path}: the checkpoint is of variant '{meta.variant}', not '{variant}'")
    if num_classes is not None and meta.num_classes != num_classes:
        raise PvbenchError(
            f"{path}: the checkpoint predicts {_describe_objects(meta.objects)}; "
            f"this run needs {num_classes} object{'s' if num_classes != 1 else ''}"
            + (f" ({', '.join(objects)})" if objects else "")
        )
    if objects is not None and meta.object_names() != list(objects):
        raise PvbenchError(
            f"{path}: the checkpoint predicts {_describe_objects(meta.objects)}, not {_describe_objects(list(objects))}"
        )
    if num_keypoints is not None and meta.num_keypoints != num_keypoints:
        raise PvbenchError(f"{path}: the checkpoint has {meta.num_keypoints} keypoints, not {num_keypoints}")
    opt = raw.get("optimizer")
    trained = raw.get("trained")
    return LoadedCheckpoint(path, meta, dict(raw["model"]), dict(opt) if isinstance(opt, Mapping) else None,
                            dict(trained) if isinstance(trained, Mapping) else None)


def load_state_checked(model: nn.Module, state: Mapping[str, Tensor], where: str | Path) -> None:
    """``model.load_state_dict(state)`` with a :class:`PvbenchError` listing what does not fit."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    if missing or unexpected or wrong:
        parts = []
        for label, names in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong)):
            if names:
                shown = ", ".join(names[:5]) + (f" (+{len(names) - 5} more)" if len(names) > 5 else "")
                parts.append(f"{label}: {shown}")
        raise PvbenchError(f"{where}: the weights do not fit the network ({'; '.join(parts)})")
    model.load_state_dict(state)


def build_model(loaded: LoadedCheckpoint, device: str | torch.device = "cpu") -> nn.Module:
    """The network of a checkpoint with its weights, on ``device``, in eval mode."""
    cfg = {k: v for k, v in loaded.meta.model_config.items() if k != "backbone_weights"}
    try:
        model = create_model(loaded.meta.variant, **cfg)
    except (TypeError, PvbenchError) as exc:
        raise PvbenchError(f"{loaded.path}: cannot build '{loaded.meta.variant}' with {cfg}: {exc}") from None
    load_state_checked(model, loaded.model_state, loaded.path)
    return model.to(device).eval()


def load_model(
    path: str | Path, device: str | torch.device = "cpu", **expect: Any
) -> tuple[nn.Module, CheckpointMeta]:
    """``(model in eval mode, metadata)`` of a checkpoint; ``expect`` as :func:`load_checkpoint`.

    Use ``meta.input`` with :func:`pvbench.pvnet.data.prepare_input` to make
    the network's input from an image exactly as training did.
    """
    loaded = load_checkpoint(path, **expect)
    return build_model(loaded, device), loaded.meta
