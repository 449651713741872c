"""What a run writes besides its checkpoint: the step log and ``model.json``.

``train_log.jsonl`` has one JSON record per optimiser step: ``step`` (1-based),
``epoch``, ``lr``, the loss terms (``total``, ``vec``, ``sem`` and, for a
variant with an extra loss, ``e``), ``images_per_s`` and ``time_s`` (seconds
since the run started).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pvbench import __version__

from .checkpoint import CHECKPOINT_FILE, LOG_FILE, CheckpointMeta, write_model_json
from .device import resolve_amp
from .profiles import Profile

__all__ = ["LOSS_TERMS", "mean_terms", "read_log", "rewrite_log", "write_description"]

#: The loss terms a record may hold, in log order.
LOSS_TERMS = ("total", "vec", "sem", "amodal", "e", "proxy")


def read_log(path: Path, up_to: int | None = None) -> list[dict[str, Any]]:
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


def rewrite_log(path: Path, records: Sequence[Mapping[str, Any]]) -> None:
    """Replace the log with ``records`` (atomically)."""
    from pvbench.dataset.atomic import atomic_write_text

    atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in records))


def mean_terms(records: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """The mean of each loss term over ``records``."""
    keys = [k for k in LOSS_TERMS if records and k in records[0]]
    return {k: float(np.mean([r[k] for r in records])) for k in keys}


def write_description(out: Path, meta: CheckpointMeta, profile: Profile, log_path: Path, device: torch.device) -> None:
    """Write ``model.json``: what the model folder holds, for people and for ``pvbench evaluate``."""
    records = read_log(log_path)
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
        "object_crop": meta.train_config.get("object_crop"),
        "pipeline": "two-stage" if meta.train_config.get("object_crop") else "full",
        "encoder": (meta.train_config.get("encoder") or {}).get("name"),
        "data": meta.data,
        "strategy": meta.extra.get("strategy"),
        "deviations": list(meta.extra.get("deviations") or []),
        "initial_losses": mean_terms(records[:5]),
        "final_losses": mean_terms(records[-5:]),
        "steps": meta.step,
        "total_steps": meta.total_steps,
        "epoch": meta.epoch,
        "finished": meta.finished,
        "wall_time_s": round(meta.elapsed_s, 3),
        "cpu_time_s": round(meta.cpu_s, 3),
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "precision": "bf16 autocast" if resolve_amp(profile.amp, device) else "fp32",
        "checkpoint": CHECKPOINT_FILE,
        "log": LOG_FILE,
        "config_hash": meta.config_hash,
        "pvbench_version": __version__,
        "torch_version": torch.__version__,
    })
