"""Data-parallel training on ``torch.distributed``: gloo on CPUs, nccl on GPUs.

``pvbench train --ddp N`` starts N local processes through PyTorch's own
launcher (``torchrun``); on several machines, ``torchrun`` is run on each
(docs/distributed.md). Every process runs the same :func:`pvbench.pvnet.train.train`:

* **One global batch.** Each process takes a contiguous ``1/N`` of every
  step's batch of the single-process run (:class:`~pvbench.pvnet.loop.StepBatches`
  with ``rank``/``world``). The data order is seeded by the run's seed, the
  same in every process, and each sample's augmentation by its ``(epoch,
  index)`` key, so the samples, their augmentation and their order do not
  depend on the number of processes: the ``N`` shards of a step together are
  the single-process batch.
* **Batch statistics over the global batch.** BatchNorm layers become
  :class:`SyncBatchNorm2d` (CPU, gloo; ``torch.nn.SyncBatchNorm`` refuses CPU
  tensors) or ``torch.nn.SyncBatchNorm`` (CUDA): the mean and variance of a
  step are those of the whole batch, as in one process.
* **Losses normalised over the global batch.** The losses that average over
  object pixels divide by the global pixel count (:func:`global_pixel_counts`),
  so the average of the processes' gradients, which DDP computes, is the
  gradient of the single-process loss. The logged losses are averaged over
  the processes: they are the single-process values.
* **Rank 0 writes.** Only rank 0 writes the log, the checkpoints and
  ``model.json``; every rank reads a checkpoint to resume.

With ``--deterministic`` on CPUs, N processes reach the single process's
weights to float rounding (tests/distributed/test_ddp.py).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import Tensor, nn

from pvbench.errors import PvbenchError

__all__ = ["DistContext", "SyncBatchNorm2d", "convert_batchnorm", "from_environment", "global_pixel_counts",
           "mean_over_ranks"]


@dataclass(frozen=True)
class DistContext:
    """This process's place in the group."""

    rank: int
    world: int
    local_rank: int
    backend: str

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def from_environment(device: torch.device) -> DistContext | None:
    """Join the process group that ``torchrun`` describes in the environment (None when not launched by it).

    ``device`` is the run's device; a CUDA run uses GPU ``LOCAL_RANK`` and nccl, a CPU run gloo.
    """
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if world <= 1:
        return None
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    backend = "nccl" if device.type == "cuda" else "gloo"
    if backend == "nccl":
        if local_rank >= torch.cuda.device_count():
            raise PvbenchError(f"--ddp: process {local_rank} has no GPU of its own ({torch.cuda.device_count()} here); "
                               f"start at most one process per GPU")
        torch.cuda.set_device(local_rank)
    if not dist.is_initialized():
        dist.init_process_group(backend=backend)
    return DistContext(rank, world, local_rank, backend)


def barrier() -> None:
    """Wait for every rank (nothing outside a process group)."""
    if dist.is_initialized():
        dist.barrier()


def shutdown(ctx: DistContext | None, wait: bool = True) -> None:
    """Leave the process group (after a barrier, so no rank exits while another still talks; ``wait`` False: at once)."""
    if ctx is not None and dist.is_initialized():
        if wait:
            dist.barrier()
        dist.destroy_process_group()


class _Stats(torch.autograd.Function):
    """Sum a tensor over the ranks; the gradient is summed over the ranks too (each rank's loss uses the total)."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        out = x.clone()
        dist.all_reduce(out)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        out = grad.contiguous().clone()
        dist.all_reduce(out)
        return out


class SyncBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d whose training statistics are over every rank's shard of the batch (any device, any backend).

    The per-channel sums of ``x`` and the pixel count, then the sums of the
    squared deviations from the global mean, are summed over the ranks (two
    all-reduces, and two in the backward); the mean and the biased variance
    give the normalisation and, unbiased, the running statistics, as
    ``nn.BatchNorm2d`` computes them over one batch. Outside
    a process group, or in eval mode, it is ``nn.BatchNorm2d``.
    """

    def forward(self, x: Tensor) -> Tensor:
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        xf = x.float()
        c = xf.shape[1]
        n_local = torch.tensor([xf.numel() / c], dtype=torch.float32, device=x.device)
        # two passes, as one batch's statistics are computed: the mean, then the squares about it
        # (E[x^2] - mean^2 loses digits where the mean is large against the spread)
        first = _Stats.apply(torch.cat([xf.sum((0, 2, 3)), n_local]))
        n = first[-1].detach()
        mean = first[:c] / n
        centred = xf - mean[None, :, None, None]
        var = _Stats.apply((centred * centred).sum((0, 2, 3))) / n
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(var.detach() * (n / (n - 1).clamp_min(1.0)), alpha=m)
        y = centred * torch.rsqrt(var + self.eps)[None, :, None, None]
        if self.affine:
            y = y * self.weight[None, :, None, None] + self.bias[None, :, None, None]
        return y.to(x.dtype)


def convert_batchnorm(model: nn.Module, device: torch.device) -> nn.Module:
    """``model`` with every ``BatchNorm2d`` synchronised over the ranks (the same parameters and buffers)."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(model)

    def convert(module: nn.Module) -> nn.Module:
        if type(module) is nn.BatchNorm2d:
            new = SyncBatchNorm2d(module.num_features, module.eps, module.momentum, module.affine,
                                  module.track_running_stats)
            if module.affine:
                new.weight, new.bias = module.weight, module.bias
            if module.track_running_stats:
                new.running_mean, new.running_var = module.running_mean, module.running_var
                new.num_batches_tracked = module.num_batches_tracked
            new.train(module.training)
            return new
        for name, child in module.named_children():
            setattr(module, name, convert(child))
        return module

    return convert(model)


@contextmanager
def global_pixel_counts(ctx: DistContext | None) -> Iterator[None]:
    """Inside the block, the pixel-averaged losses divide by ``global count / world`` instead of the local count."""
    from . import losses

    if ctx is None:
        yield
        return

    def count(local: Tensor) -> Tensor:
        total = local.detach().clone()
        dist.all_reduce(total)
        return total / ctx.world

    previous = losses.PIXEL_COUNT
    losses.PIXEL_COUNT = count
    try:
        yield
    finally:
        losses.PIXEL_COUNT = previous


def mean_over_ranks(values: dict[str, float], ctx: DistContext | None) -> dict[str, float]:
    """The average of each value over the ranks (one all-reduce)."""
    if ctx is None or not values:
        return values
    keys = sorted(values)
    device = torch.device("cuda", torch.cuda.current_device()) if ctx.backend == "nccl" else torch.device("cpu")
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return {k: float(v) / ctx.world for k, v in zip(keys, t.tolist())}
