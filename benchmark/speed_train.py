"""``pvbench bench train``: training throughput per profile and forward latency per variant.

Three measurements, each a short run (this is a benchmark, not a test; the
numbers depend on the machine and on whatever else runs on it, so the load
average before and after is reported with them):

* **train**: images/s of the optimisation step (forward, the variant's total
  loss with labels built on the device, backward, Adam) for every profile and
  variant, at the profile's crop, width and batch on random inputs with a
  centred elliptical object. On a CPU the ``paper`` profile (480x640, full
  width, batch 32 / 20) runs with a batch of ``--paper-batch`` (2) and says so:
  a full batch takes minutes per step there.
  Two reference rows follow: ``pvnet`` at 128x128, full and half width,
  batch 8 (about 14 and 44 images/s on 2 cores).
* **data**: samples/s of the data pipeline (decode once, then resize /
  augment / normalise, in one process) for each profile, on a small
  synthetic dataset, to show whether loading can keep up with the step.
* **forward**: latency of one full-width image (batch 1, eval mode, no grad)
  for every variant at 128x128, 240x320 and 480x640, in fp32 and under bf16
  autocast (median and best of ``--reps``; on a shared machine the best is
  the better estimate of the uncontended speed).

``--quick`` is a smoke version (tiny profile, 128x128, one rep); ``--json FILE``
writes every number with the machine description.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

RESOLUTIONS = ((128, 128), (240, 320), (480, 640))


@dataclass(frozen=True)
class TrainBenchOptions:
    """What ``pvbench bench train`` measures (its options, parsed).

    Attributes:
        quick: the smoke version (tiny profile, 128x128, one repetition).
        json: also write the results to this JSON file (None: do not).
        variants: network variants (None: every registered one).
        profiles: training profiles (None: all).
        device: ``auto`` (CUDA when present), ``cpu``, ``cuda[:N]``.
        reps: timed repetitions per forward measurement.
        steps: timed training steps per profile and variant.
        paper_batch: batch of the ``paper`` profile on a CPU.
        data: also measure the data pipeline.
        strategies: training strategies timed per profile and variant
            (``full``; ``frozen-encoder`` skips the encoder's backward pass,
            ``vc-head`` trains the last layer alone).
    """

    quick: bool = False
    json: Path | None = None
    variants: tuple[str, ...] | None = None
    profiles: tuple[str, ...] | None = None
    device: str = "auto"
    reps: int = 3
    steps: int = 3
    paper_batch: int = 2
    data: bool = True
    strategies: tuple[str, ...] = ("full",)


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _fake_batch(b: int, h: int, w: int, k: int, device):
    """Random images, a centred ellipse as the object, random keypoints inside the crop."""
    import torch

    g = torch.Generator().manual_seed(0)
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    mask = (((xs - w / 2) / (w / 4)) ** 2 + ((ys - h / 2) / (h / 4)) ** 2) < 1
    image = torch.randn(b, 3, h, w, generator=g)
    kps = torch.rand(b, k, 2, generator=g) * torch.tensor([w / 2, h / 2]) + torch.tensor([w / 4, h / 4])
    return image.to(device), mask.expand(b, h, w).contiguous().to(device), kps.to(device)


def measure_train(variant: str, profile, device, steps: int, batch: int, strategy: str = "full") -> dict[str, Any]:
    """Images/s of ``steps`` optimisation steps after one warm-up step, the layers ``strategy`` freezes frozen."""
    import torch

    from pvbench.pvnet.strategies import freeze_all_but, set_train_mode, trainable_modules

    from pvbench.pvnet.data import InputSpec, batch_vector_field
    from pvbench.pvnet.losses import total_loss
    from pvbench.pvnet.registry import create_model
    from pvbench.pvnet.train import _loss_options, loss_weights_for, resolve_amp

    profile = profile.for_variant(variant)
    h, w = profile.crop
    torch.manual_seed(0)
    model = create_model(variant, width=profile.width, num_keypoints=9, **dict(profile.model_options)).to(device)
    trainable = trainable_modules(strategy)
    if trainable is not None:
        freeze_all_but(model, trainable)
    set_train_mode(model, trainable)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=profile.lr)
    image, mask, kps = _fake_batch(batch, h, w, 9, device)
    options = _loss_options(variant, InputSpec(profile.input_scale))
    weights = loss_weights_for(profile, 9)
    amp = resolve_amp(profile.amp, device)

    def step() -> None:
        labels = {"mask": mask, "vertex": batch_vector_field(mask, kps, 1), "keypoints_2d": kps}
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            out = model(image)
        loss = total_loss(variant, {k: v.float() for k, v in out.items()}, labels, weights, **options)["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step()
    _sync(device)
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        step()
        _sync(device)
        times.append(time.perf_counter() - t)
    dt = sum(times)
    return {"variant": variant, "profile": profile.name, "strategy": strategy, "crop": list(profile.crop),
            "width": profile.width, "precision": "bf16" if amp else "fp32",
            "batch": batch, "profile_batch": profile.batch_size, "steps": steps,
            "images_per_s": batch * steps / dt, "images_per_s_best": batch / min(times), "s_per_step": dt / steps}


def measure_forward(variant: str, hw: tuple[int, int], device, reps: int, bf16: bool) -> tuple[float, float]:
    """``(median, best)`` seconds of one full-width forward pass of a ``(1, 3, H, W)`` image."""
    import torch

    from pvbench.pvnet.registry import create_model

    torch.manual_seed(0)
    model = create_model(variant, width=1.0).to(device).eval()
    x = torch.randn(1, 3, *hw, device=device)
    times = []
    with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
        model(x)
        _sync(device)
        for _ in range(reps):
            t = time.perf_counter()
            model(x)
            _sync(device)
            times.append(time.perf_counter() - t)
    return statistics.median(times), min(times)


def measure_data(profile, root: Path, passes: int = 2) -> float:
    """Samples/s of the data pipeline at the profile's settings (decoding excluded when it caches)."""
    from pvbench.dataset.reader import BopDataset
    from pvbench.pvnet.crops import CropSpec
    from pvbench.pvnet.data import InputSpec, PoseDataset

    crop = CropSpec(profile.object_crop, profile.object_fraction) if profile.object_crop else None
    ds = PoseDataset(BopDataset(root, "train"), [9], InputSpec(profile.input_scale), profile.crop, profile.augment,
                     cache=profile.cache_images, with_vertex=False, object_crop=crop)
    for i in range(len(ds)):  # warm-up (and fill the cache)
        ds[i]
    t = time.perf_counter()
    n = 0
    for epoch in range(passes):
        ds.set_epoch(epoch + 1)
        for i in range(len(ds)):
            ds[i]
            n += 1
    return n / (time.perf_counter() - t)


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:  # pragma: no cover
        pass
    return platform.processor() or "cpu"


def _load() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:  # pragma: no cover
        return None


def run(opts: TrainBenchOptions) -> dict[str, Any]:
    """Measure, printing a Markdown table per measurement; every number as a dict (what ``json`` gets)."""
    import torch

    from pvbench.errors import PvbenchError
    from pvbench.pvnet.registry import list_variants
    from pvbench.pvnet.strategies import STRATEGIES
    from pvbench.pvnet.train import PROFILES, get_profile, resolve_device

    device = resolve_device(opts.device)
    variants = list(opts.variants) if opts.variants else list_variants()
    known = list_variants()
    for v in variants:
        if v not in known:
            raise PvbenchError(f"unknown network variant '{v}'; known variants: {', '.join(known)}")
    for st in opts.strategies:
        if st not in STRATEGIES:
            raise PvbenchError(f"unknown training strategy '{st}'; known: {', '.join(STRATEGIES)}")
    profile_names = list(opts.profiles) if opts.profiles else list(PROFILES)
    profiles = [get_profile(p) for p in profile_names]
    resolutions = RESOLUTIONS
    reps, steps = opts.reps, opts.steps
    if opts.quick:
        profiles = [get_profile("tiny")]
        resolutions, reps, steps = RESOLUTIONS[:1], 1, 1
    if reps < 1 or steps < 1:
        raise PvbenchError("--reps and --steps must be positive")
    info = {
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else _cpu_name(),
        "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
        "load_before": _load(),
    }
    print(f"device {info['device']} ({info['device_name']}), {info['cpu_count']} CPUs, "
          f"{info['torch_threads']} torch threads, load average {info['load_before']}", flush=True)
    results: dict[str, Any] = {"machine": info, "train": [], "data": [], "forward": []}

    print("\ntraining throughput (random inputs; forward + loss + backward + Adam)")
    print("| profile | variant | strategy | crop | width | batch | precision | images/s (mean) | images/s (best step) "
          "| time over full |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for profile in profiles:
        for variant in variants:
            p = profile.for_variant(variant)
            batch = p.batch_size if device.type == "cuda" or p.name != "paper" else min(p.batch_size, opts.paper_batch)
            full = None
            for st in opts.strategies:
                r = measure_train(variant, p, device, steps, batch, st)
                results["train"].append(r)
                full = r["s_per_step"] if st == "full" else full
                ratio = f"{r['s_per_step'] / full:.2f}" if full else "-"
                note = "" if batch == p.batch_size else f" (of {p.batch_size})"
                print(f"| {p.name} | {variant} | {st} | {p.crop[0]}x{p.crop[1]} | {p.width:g} | {batch}{note} | "
                      f"{r['precision']} | {r['images_per_s']:.1f} | {r['images_per_s_best']:.1f} | {ratio} |",
                      flush=True)

    if not opts.quick:  # reference points: PVNet at 128x128, full and half width, batch 8
        import dataclasses

        for width in (1.0, 0.5):
            ref = dataclasses.replace(get_profile("tiny"), name="reference", crop=(128, 128), width=width,
                                      batch_size=8, amp="none")
            r = measure_train("pvnet", ref, device, steps, 8)
            results["train"].append(r)
            print(f"| (reference) | pvnet | full | 128x128 | {width:g} | 8 | fp32 | {r['images_per_s']:.1f} | "
                  f"{r['images_per_s_best']:.1f} | - |", flush=True)

    if opts.data:
        from pvbench.dataset.models import open_models
        from pvbench.dataset.synthetic import make_dataset

        print("\ndata pipeline (one process; synthetic 640x480 images)")
        print("| profile | scale | crop | cached | samples/s |")
        print("|---|---|---|---|---|")
        with tempfile.TemporaryDirectory() as tmp:
            make_dataset(Path(tmp), open_models(), [9], n_images=4 if opts.quick else 8, seed=0)
            for profile in profiles:
                rate = measure_data(profile, Path(tmp), passes=1 if opts.quick else 2)
                results["data"].append({"profile": profile.name, "samples_per_s": rate})
                print(f"| {profile.name} | {profile.input_scale:g} | {profile.crop[0]}x{profile.crop[1]} | "
                      f"{'yes' if profile.cache_images else 'no'} | {rate:.0f} |", flush=True)

    print(f"\nforward latency, full width, batch 1, ms: median of {reps} (best)")
    header = " | ".join(f"{h}x{w} {dt}" for h, w in resolutions for dt in ("fp32", "bf16"))
    print(f"| variant | {header} |")
    print("|---|" + "---|" * (2 * len(resolutions)))
    for variant in variants:
        cells = []
        for hw in resolutions:
            for bf16 in (False, True):
                med, best = measure_forward(variant, hw, device, reps, bf16)
                results["forward"].append({"variant": variant, "height": hw[0], "width": hw[1],
                                           "dtype": "bf16" if bf16 else "fp32", "ms": med * 1000,
                                           "ms_best": best * 1000})
                cells.append(f"{med * 1000:.0f} ({best * 1000:.0f})")
        print(f"| {variant} | " + " | ".join(cells) + " |", flush=True)

    info["load_after"] = _load()
    print(f"\nload average after: {info['load_after']} (numbers taken under load are lower bounds of the speed)")
    if opts.json:
        opts.json.parent.mkdir(parents=True, exist_ok=True)
        opts.json.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {opts.json}")
    return results
