"""The optimisation loop of a run: batches, steps, the step log and the checkpoints.

:class:`TrainingLoop` runs optimiser steps from a start step to
``total_steps`` (see :func:`pvbench.pvnet.train.train` for the set-up),
writing one record per step to ``train_log.jsonl``
(:mod:`pvbench.pvnet.records`) and calling ``save(step)`` when a checkpoint is
due, and on an interrupt between two updates.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, default_collate

from pvbench.errors import PvbenchError
from pvbench.progress import Progress

from .data import PoseDataset, batch_vector_field
from .determinism import epoch_batches
from .device import resolve_amp
from .distributed import mean_over_ranks
from .losses import total_loss
from .profiles import Profile
from .records import LOSS_TERMS
from .schedule import e_weight_at, learning_rate
from .strategies import set_train_mode

#: Set by :func:`request_stop` (a signal handler): the running loop stops after its current update.
_STOP = {"requested": False, "running": False}


def request_stop() -> bool:
    """Ask the running training loop to stop after its current update (it then saves and raises
    KeyboardInterrupt); False when no loop runs (the caller should stop at once)."""
    if _STOP["running"]:
        _STOP["requested"] = True
        return True
    return False

__all__ = ["LoopSettings", "TrainingLoop"]


@dataclass(frozen=True)
class LoopSettings:
    """What the optimisation loop needs besides the model, the optimizer and the data.

    Attributes:
        variant: registry name (its loss).
        profile: the run's profile (schedules, precision, data-loading workers).
        device: where it trains.
        seed: seed of the data order.
        batch_size: images per step.
        steps_per_epoch, total_steps: lengths in optimiser steps.
        checkpoint_every: save every this many steps (0: only at the end).
        loss_options: options of the variant's extra loss.
        loss_weights: ``{"l_vec", "l_sem", "l_e"}`` before the ``l_e`` ramp.
        trainable: the modules trained (``None``: every one).
        log_path: ``train_log.jsonl``.
        title: the progress bar's title.
        progress: as :attr:`TrainOptions.progress`.
    """

    variant: str
    profile: Profile
    device: torch.device
    seed: int
    batch_size: int
    steps_per_epoch: int
    total_steps: int
    checkpoint_every: int
    loss_options: Mapping[str, Any]
    loss_weights: Mapping[str, float]
    trainable: tuple[str, ...] | None
    log_path: Path
    title: str
    progress: bool | None = None



class StepBatches:
    """The batches of optimiser steps ``start`` to ``total`` (a ``batch_sampler``).

    Step ``t`` is batch ``t % steps_per_epoch`` of epoch ``t // steps_per_epoch``
    (:func:`~pvbench.pvnet.determinism.epoch_batches`), so a resumed run sees the
    batches it would have seen. Each batch is a list of ``(epoch, index)`` keys
    (see :meth:`PoseDataset.__getitem__`): the draws do not depend on which
    process loads them or when. With ``world`` data-parallel processes, process
    ``rank`` gets the ``rank``-th contiguous ``1/world`` of each batch.
    """

    def __init__(self, n: int, batch_size: int, seed: int, steps_per_epoch: int, start: int, total: int,
                 rank: int = 0, world: int = 1) -> None:
        if batch_size % world:
            raise PvbenchError(f"--ddp: the batch of {batch_size} images does not split over {world} processes; "
                               f"choose a --batch-size that {world} divides")
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.steps_per_epoch, self.start, self.total = steps_per_epoch, start, total
        self.rank, self.world = rank, world

    def __len__(self) -> int:
        return max(0, self.total - self.start)

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        step = self.start
        while step < self.total:
            epoch, offset = divmod(step, self.steps_per_epoch)
            for batch in epoch_batches(self.n, self.batch_size, self.seed, epoch)[offset:]:
                if step >= self.total:
                    return
                share = len(batch) // self.world  # data-parallel: this process's contiguous part
                yield [(epoch, i) for i in batch[self.rank * share:(self.rank + 1) * share]]
                step += 1


class TrainingLoop:
    """The optimisation loop: batches, steps, the log and the checkpoints."""

    def __init__(self, settings: LoopSettings, model: nn.Module, optimizer: torch.optim.Optimizer,
                 dataset: PoseDataset, ema: nn.Module | None = None, dist=None, net: nn.Module | None = None) -> None:
        self.s, self.model, self.optimizer, self.dataset = settings, model, optimizer, dataset
        self.dist = dist  # a DistContext in data-parallel training, else None
        self.net = net if net is not None else model  # what runs forward (the DDP wrapper of ``model``)
        self.ema = ema  # torch.optim.swa_utils.AveragedModel, updated after every step
        self.use_bf16 = resolve_amp(settings.profile.amp, settings.device)
        self.step = 0

    def _batches(self, start: int) -> Iterator[tuple[int, dict[str, Tensor]]]:
        s = self.s
        rank, world = (self.dist.rank, self.dist.world) if self.dist is not None else (0, 1)
        batches = StepBatches(len(self.dataset), s.batch_size, s.seed, s.steps_per_epoch, start, s.total_steps,
                              rank, world)
        workers = s.profile.num_workers
        # one loader for the whole run: its workers (and their decoded-image caches)
        # live as long as the run, preparing the next batches while the model steps
        loader = DataLoader(self.dataset, batch_sampler=batches, num_workers=workers, collate_fn=default_collate,
                            pin_memory=s.device.type == "cuda", persistent_workers=False,
                            prefetch_factor=2 if workers else None)
        for step, batch in enumerate(loader, start):
            yield step // s.steps_per_epoch, batch

    def _step(self, batch: Mapping[str, Tensor], step: int) -> dict[str, float]:
        """One optimiser step; the loss terms and the learning rate."""
        s = self.s
        dev, nb = s.device, s.device.type == "cuda"
        image = batch["image"].to(dev, non_blocking=nb)
        mask = batch["mask"].to(dev, non_blocking=nb)
        kps = batch["keypoints_2d"].to(dev, non_blocking=nb)
        labels = {"mask": mask, "vertex": batch_vector_field(mask, kps, self.dataset.num_classes), "keypoints_2d": kps}
        if "amodal" in batch:
            labels["amodal"] = batch["amodal"].to(dev, non_blocking=nb)
        lr = learning_rate(s.profile, step, s.steps_per_epoch, s.total_steps)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        set_train_mode(self.model, s.trainable)
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=self.use_bf16):
            outputs = self.net(image)
        outputs = {k: v.float() for k, v in outputs.items()}
        weights = e_weight_at(s.loss_weights, s.profile, step, s.total_steps)
        terms = total_loss(s.variant, outputs, labels, weights, vector_beta=s.profile.vector_beta, **s.loss_options)
        loss = terms["total"]
        if not torch.isfinite(loss):
            raise PvbenchError(f"the loss is not finite at step {step + 1} ({float(loss)}); try a lower --lr")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        if self.ema is not None:
            self.ema.update_parameters(self.model)
        values = mean_over_ranks({k: float(v.detach()) for k, v in terms.items()}, self.dist)
        return values | {"lr": lr}

    def _due(self) -> bool:
        """Whether a checkpoint is due after the current step."""
        every = self.s.checkpoint_every
        return self.step == self.s.total_steps or bool(every and self.step % every == 0)

    def run(self, start: int, save: Callable[[int], None]) -> int:
        """Train from step ``start`` to the end, saving with ``save(step)``; returns the number of images seen."""
        self.step = start
        main = self.dist is None or self.dist.is_main  # data-parallel: rank 0 alone logs and reports
        world = 1 if self.dist is None else self.dist.world
        progress = Progress(self.s.total_steps, self.s.title, unit="step", initial=start,
                            enabled=self.s.progress if main else False)
        smooth: dict[str, float] = {}
        images = 0
        t_prev = time.perf_counter()
        t0 = t_prev
        in_update = False
        _STOP["requested"], _STOP["running"] = False, True
        try:
            with (open(self.s.log_path, "a") if main else open(os.devnull, "w")) as log:
                for epoch, batch in self._batches(start):
                    in_update = True
                    values = self._step(batch, self.step)
                    self.step += 1
                    in_update = False
                    now = time.perf_counter()
                    n = int(batch["image"].shape[0]) * world
                    images += n
                    ips = n / max(now - t_prev, 1e-9)
                    t_prev = now
                    losses = {k: values[k] for k in LOSS_TERMS if k in values}
                    record = {"step": self.step, "epoch": epoch, "lr": values["lr"], **losses,
                              "images_per_s": round(ips, 3), "time_s": round(now - t0, 3)}
                    log.write(json.dumps(record) + "\n")
                    log.flush()
                    smooth = {k: v if k not in smooth else 0.9 * smooth[k] + 0.1 * v
                              for k, v in (losses | {"img/s": ips}).items()}
                    progress.update(1, " ".join(f"{k} {v:.3f}" for k, v in smooth.items() if k != "img/s")
                                    + f" {smooth['img/s']:.0f} img/s")
                    if self._due():
                        save(self.step)
                    if _STOP["requested"]:  # a stop asked for during this step: its update and record are done
                        _STOP["requested"] = False
                        raise KeyboardInterrupt
        except KeyboardInterrupt:
            progress.close()
            if not in_update and self.step > start:
                save(self.step)  # between two updates: a consistent state to --resume from
            raise
        finally:
            _STOP["running"] = False
        progress.close()
        return images
