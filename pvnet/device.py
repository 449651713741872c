"""Where and how a run computes: the device and bf16 autocast."""

from __future__ import annotations

import torch

from pvbench.errors import PvbenchError

__all__ = ["native_bf16", "resolve_amp", "resolve_device"]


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
    """``True`` when training runs under bf16 autocast for a profile's ``amp`` on ``device``."""
    return amp == "bf16" or (amp == "auto" and native_bf16(device))
