"""Determinism of a run: seeds, the data order and deterministic algorithms.

Every random draw of a run is seeded: the weights from ``seed`` through a
forked torch RNG, the data order from ``(seed, epoch)`` (:func:`epoch_batches`),
augmentation from ``(seed, epoch, index)`` (:mod:`pvbench.pvnet.data`).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import numpy as np
import torch

__all__ = ["deterministic_mode", "epoch_batches", "seed_int"]


def seed_int(*parts: int) -> int:
    """A 63-bit seed from integer ``parts`` (numpy's ``SeedSequence``)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, dtype=np.uint64)[0] >> 1)


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int) -> list[list[int]]:
    """The index batches of an epoch: a seeded permutation, cut into full batches.

    The batch is ``min(batch_size, n)``; a last partial batch is dropped.
    """
    g = torch.Generator().manual_seed(seed_int(seed, epoch, 0x5EED))
    perm = torch.randperm(n, generator=g).tolist()
    b = min(batch_size, n)
    return [perm[i : i + b] for i in range(0, n - b + 1, b)]



@contextlib.contextmanager
def deterministic_mode(enabled: bool, device: torch.device) -> Iterator[None]:
    """Turn on deterministic algorithms for the block (restoring the previous state).

    On CUDA the bilinear upsampling backward has no deterministic kernel, so
    there it runs with ``warn_only=True`` and bit-identity is not promised.
    """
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
