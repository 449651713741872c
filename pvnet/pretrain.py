r"""An encoder pretrained on pvbench's own renders (the stand-in for ImageNet weights).

Both papers start their ResNet-18 from ImageNet weights, which cannot be had
on an offline CPU machine. pvbench instead pretrains the encoder once on its
own renders of every bundled object, on a dense *geometry* pretext that
involves no keypoint and no vector field:

* ``seg``: which object each pixel shows (background + one class per object);
* ``depth``: each pixel's depth relative to the crop's object,
  ``(z - t_z) / diameter`` clipped to +-1;
* ``coords``: each object pixel's point on its object's surface in the
  object's own frame, divided by its diameter (dense 2D-3D correspondences,
  as correspondence-based pose estimators regress).

Inputs are object-centric crops (:mod:`pvbench.pvnet.crops`) around every
visible object, with the training augmentation's rotation, scale and shift
jitter. Labels come from the rendered depth, the visible masks and the poses,
so any pvbench / BOP training split with depth serves.

The network is the variants' encoder and PVNet's decoder with a 1x1 head of
``(C + 1) + 1 + 3`` outputs; only the encoder is kept
(:func:`save_encoder`, fp16, a few MB) and every variant starts from it alike
(``pvbench train --encoder FILE``). ``pvbench pretrain`` runs it.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pvbench.dataset.reader import BopDataset
from pvbench.errors import PvbenchError

from .crops import CropSpec, crop_affine, projected_diameter, warp_image, warp_labels
from .augment import AugmentConfig, _photometric
from .data import IMAGENET_MEAN, IMAGENET_STD
from .decoder import PVNetDecoder, pvnet_bottleneck
from .resnet import ResNet18Encoder, scaled_channels

__all__ = [
    "PACKAGED_ENCODERS",
    "PretextData",
    "PretextNet",
    "PretrainConfig",
    "encoder_record",
    "load_encoder",
    "load_encoder_file",
    "partial_path",
    "pretrain",
    "save_encoder",
]

ENCODER_FORMAT = 1
_PHOTOMETRY = AugmentConfig()
#: Encoders shipped with the package, by name (``Profile.encoder``).
PACKAGED_ENCODERS = {"geometry": "encoders/geometry-w0.5.pt"}


@dataclass(frozen=True)
class PretrainConfig:
    """Settings of a pretraining run (stored beside the encoder)."""

    width: float = 0.5
    crop: CropSpec = CropSpec()
    steps: int = 9000
    batch_size: int = 16
    lr: float = 1e-3
    warmup_steps: int = 100
    scale_jitter: tuple[float, float] = (0.8, 1.25)
    rotation_deg: float = 30.0
    shift_fraction: float = 0.15
    min_visible_pixels: int = 200
    seed: int = 0
    amp: bool = True

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["crop"] = self.crop.to_dict()
        return d


class PretextNet(nn.Module):
    """Encoder + PVNet bottleneck and decoder + 1x1 head: ``{"seg", "depth", "coords"}``."""

    def __init__(self, width: float, num_objects: int) -> None:
        super().__init__()
        self.num_objects = int(num_objects)
        self.encoder = ResNet18Encoder(width, 3)
        enc = self.encoder
        c_deep = scaled_channels(256, width)
        self.bottleneck = pvnet_bottleneck(enc.out_channels, c_deep)
        outputs = self.num_objects + 1 + 1 + 3
        self.decoder = PVNetDecoder(c_deep, enc.s8_channels, enc.s4_channels, enc.s2_channels, 3, width,
                                    head_outputs=outputs)
        self.head = nn.Conv2d(self.decoder.out_channels, outputs, 1)
        self.to(memory_format=torch.channels_last)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        f = self.encoder(x)
        y = self.decoder(self.bottleneck(f.out), f.s8, f.s4, f.s2, x)
        out = self.head(y)
        c = self.num_objects + 1
        return {"seg": out[:, :c], "depth": out[:, c], "coords": out[:, c + 1:c + 4]}


class PretextData:
    """Object-centric crops with seg / depth / coords labels from a rendered split.

    Every decoded image is kept in memory (rgb, a per-pixel target index, depth
    in metres, and per-pixel object coordinates as float16).
    """

    def __init__(self, root: str | Path, split: str, config: PretrainConfig,
                 progress: Callable[[int, int], None] | None = None) -> None:
        self.config = config
        ds = BopDataset(root, split)
        self.obj_ids = sorted(ds.object_ids())
        self.class_of = {o: i + 1 for i, o in enumerate(self.obj_ids)}
        self.images: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.items: list[tuple[int, np.ndarray, float, float]] = []  # image, centre, extent, (t_z, diameter)
        self.anchor: list[tuple[float, float]] = []
        for li, lab in enumerate(ds.labels):
            sample = ds.load(lab, depth=True)
            if sample.depth is None:
                raise PvbenchError(f"{ds.root}: image {lab.im_id} of split '{split}' has no depth; pretraining needs it")
            depth = sample.depth_m().astype(np.float32)  # metres, as poses in memory
            h, w = depth.shape
            cls = np.zeros((h, w), np.uint8)
            coords = np.zeros((h, w, 3), np.float16)
            K = lab.camera.K
            vs, us = np.mgrid[0:h, 0:w]
            for g, t in enumerate(lab.targets):
                m = sample.masks_visib[g] & (depth > 0)
                if not m.any() or t.obj_id not in self.class_of:
                    continue
                cls[m] = self.class_of[t.obj_id]
                z = depth[m].astype(np.float64)
                xc = np.stack([(us[m] - K[0, 2]) * z / K[0, 0], (vs[m] - K[1, 2]) * z / K[1, 1], z], axis=1)
                R, tt = t.T_m2c[:3, :3], t.T_m2c[:3, 3]
                diam = ds.models.info(t.obj_id).diameter
                coords[m] = ((xc - tt) @ R / diam).astype(np.float16)
                if t.px_count_visib >= config.min_visible_pixels and tt[2] > 0:
                    centre = (K @ tt)[:2] / tt[2]
                    self.items.append((len(self.images), centre, projected_diameter(K, diam, tt[2]), tt[2]))
                    self.anchor.append((float(tt[2]), float(diam)))
            self.images.append((sample.rgb, cls, depth, coords))
            if progress is not None:
                progress(li + 1, len(ds.labels))
        if not self.items:
            raise PvbenchError(f"{ds.root} split '{split}': no object with {config.min_visible_pixels} visible pixels")
        self.mean = np.array(IMAGENET_MEAN, np.float32) * 255
        self.std = np.array(IMAGENET_STD, np.float32) * 255

    def sample(self, index: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        c = self.config
        img_i, centre, extent, _ = self.items[index]
        t_z, diam = self.anchor[index]
        rgb, cls, depth, coords = self.images[img_i]
        S = c.crop.size
        m, s = crop_affine(centre, extent, c.crop, rng.uniform(*c.scale_jitter), rng.uniform(-c.rotation_deg, c.rotation_deg),
                           rng.uniform(-c.shift_fraction * S, c.shift_fraction * S, 2))
        x = warp_image(rgb, m, s, S, tuple(self.mean.tolist()))
        x = _photometric(x, _PHOTOMETRY, rng)  # the training augmentation's blur and colour jitter
        lab = warp_labels(cls, m, S)
        d = warp_labels(depth, m, S)
        xyz = warp_labels(coords.astype(np.float32), m, S)
        rel = np.where(d > 0, np.clip((d - t_z) / diam, -1.0, 1.0), 0.0).astype(np.float32)
        return (x - self.mean) / self.std, lab, rel, (d > 0), xyz

    def batch(self, rng: np.random.Generator, n: int) -> dict[str, Tensor]:
        parts = list(zip(*(self.sample(int(rng.integers(len(self.items))), rng) for _ in range(n))))
        x = torch.from_numpy(np.stack(parts[0])).permute(0, 3, 1, 2).contiguous(memory_format=torch.channels_last)
        return {"image": x, "seg": torch.from_numpy(np.stack(parts[1])).long(),
                "depth": torch.from_numpy(np.stack(parts[2])), "depth_valid": torch.from_numpy(np.stack(parts[3])),
                "coords": torch.from_numpy(np.stack(parts[4])).permute(0, 3, 1, 2)}


def pretext_losses(out: dict[str, Tensor], batch: dict[str, Tensor]) -> dict[str, Tensor]:
    """Cross-entropy, masked L1 of the relative depth, masked L1 (summed over x, y, z) of the coordinates."""
    seg = F.cross_entropy(out["seg"], batch["seg"])
    valid = batch["depth_valid"].float()
    depth = (F.l1_loss(out["depth"], batch["depth"], reduction="none") * valid).sum() / valid.sum().clamp(min=1)
    obj = (batch["seg"] > 0).float()
    coords = (F.l1_loss(out["coords"], batch["coords"], reduction="none").sum(1) * obj).sum() / obj.sum().clamp(min=1)
    return {"seg": seg, "depth": depth, "coords": coords}


def save_encoder(net: PretextNet, path: Path, meta: dict[str, Any]) -> None:
    """The encoder's weights as fp16 (BN statistics included), with ``meta``, via torch.save."""
    state = {k: (v.half() if v.is_floating_point() else v) for k, v in net.encoder.state_dict().items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": ENCODER_FORMAT, "state_dict": state, "meta": json.dumps(meta, sort_keys=True)}, tmp)
    tmp.replace(path)


def load_encoder_file(path: str | Path) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """An encoder file's fp32 state dict and metadata (error naming the file if it is not one)."""
    path = Path(path)
    if not path.is_file():
        raise PvbenchError(f"{path}: encoder file not found")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise PvbenchError(f"{path}: not a readable encoder file ({exc})") from exc
    if not isinstance(obj, dict) or obj.get("format") != ENCODER_FORMAT or "state_dict" not in obj:
        raise PvbenchError(f"{path}: not a pvbench encoder file (expected format {ENCODER_FORMAT})")
    return {k: v.float() if v.is_floating_point() else v for k, v in obj["state_dict"].items()}, json.loads(obj["meta"])


#: Steps between the snapshots a pretraining run resumes from.
CHECKPOINT_EVERY = 500
PARTIAL_FORMAT = 1


def partial_path(out_path: Path) -> Path:
    """Where a pretraining run that will write ``out_path`` keeps its snapshot until it is done."""
    return out_path.with_name(out_path.name + ".partial")


def _identity(data: PretextData, config: PretrainConfig) -> dict[str, Any]:
    """What a snapshot must share with the run that resumes it: the settings (but bf16 autocast, which a
    machine without native bf16 turns off) and the crops."""
    settings = {k: v for k, v in config.to_dict().items() if k != "amp"}
    identity = {"config": settings, "objects": list(data.obj_ids), "crops": len(data.items), "images": len(data.images)}
    return json.loads(json.dumps(identity, sort_keys=True))  # as a snapshot stores it (tuples as lists)


def _save_partial(path: Path, net: nn.Module, opt: torch.optim.Optimizer, rng: np.random.Generator, step: int,
                  hist: list, seconds: float, identity: dict[str, Any], parts: list[dict[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": PARTIAL_FORMAT, "identity": json.dumps(identity, sort_keys=True), "step": step,
                "parts": json.dumps(parts),
                "net": net.state_dict(), "opt": opt.state_dict(), "rng": json.dumps(rng.bit_generator.state),
                "hist": torch.tensor(hist, dtype=torch.float64).reshape(-1, 3), "seconds": seconds}, tmp)
    tmp.replace(path)


def _load_partial(path: Path, identity: dict[str, Any]) -> dict[str, Any]:
    try:
        snap = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise PvbenchError(f"{path}: not a readable pretraining snapshot ({exc}); delete it to start again") from exc
    if not isinstance(snap, dict) or snap.get("format") != PARTIAL_FORMAT:
        raise PvbenchError(f"{path}: not a pvbench pretraining snapshot (format {PARTIAL_FORMAT}); delete it to start again")
    theirs = json.loads(snap["identity"])
    if theirs != identity:
        diff = sorted(k for k in set(theirs) | set(identity) if theirs.get(k) != identity.get(k))
        if "config" in diff:
            a, b = theirs.get("config", {}), identity["config"]
            diff = [f"{k}: {a.get(k)!r} there, {b.get(k)!r} now" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)] \
                + [k for k in diff if k != "config"]
        raise PvbenchError(f"{path}: a pretraining run with other settings or data ({'; '.join(map(str, diff))}); "
                           "delete it to start again")
    return snap


def pretrain(
    data: PretextData,
    out_path: Path,
    config: PretrainConfig,
    log: Callable[[str], None] | None = None,
    threads: int | None = None,
    sources: Sequence[str] = (),
    resume: bool = False,
    checkpoint_every: int = CHECKPOINT_EVERY,
    stop_after: int | None = None,
) -> dict[str, Any] | None:
    """Train :class:`PretextNet` on ``data`` and write its encoder to ``out_path``; returns the summary.

    Every ``checkpoint_every`` steps the run saves a snapshot beside
    ``out_path`` (:func:`partial_path`: weights, optimiser, the batch sampler's
    random state, the losses); ``resume`` continues from it, and the result is
    the one an uninterrupted run gives. A snapshot that is there without
    ``resume``, or of other settings or data, is an error that names it. The
    snapshot is removed once the encoder is written. A run may resume with
    bf16 autocast on or off (another machine): the summary then lists its
    parts. ``stop_after``: save a snapshot after that many steps and return
    None (a run in parts).
    """
    if log is None:
        def log(line: str) -> None:
            print(line, flush=True)
    if threads:
        torch.set_num_threads(threads)
    out_path = Path(out_path)
    partial = partial_path(out_path)
    identity = _identity(data, config)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    net = PretextNet(config.width, len(data.obj_ids))
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    hist: list[tuple[float, float, float]] = []
    first, before, parts = 0, 0.0, []
    if partial.is_file():
        if not resume:
            raise PvbenchError(f"{partial}: an unfinished pretraining run is there; --resume continues it "
                               "(or delete it to start again)")
        snap = _load_partial(partial, identity)
        net.load_state_dict(snap["net"])
        opt.load_state_dict(snap["opt"])
        rng.bit_generator.state = json.loads(snap["rng"])
        hist = [tuple(row) for row in snap["hist"].tolist()]
        first, before, parts = int(snap["step"]), float(snap["seconds"]), json.loads(snap["parts"])
        log(f"pretrain: resuming {partial} at step {first}/{config.steps}")
    parts.append({"first_step": first + 1, "last_step": first, "amp": bool(config.amp)})  # this part
    t0 = time.time()
    net.train()
    for step in range(first, config.steps):
        warm = min(1.0, (step + 1) / max(config.warmup_steps, 1))
        lr = config.lr * warm * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * step / config.steps)))
        for g in opt.param_groups:
            g["lr"] = lr
        batch = data.batch(rng, config.batch_size)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=config.amp):
            out = net(batch["image"])
        losses = pretext_losses({k: v.float() for k, v in out.items()}, batch)
        loss = losses["seg"] + losses["depth"] + losses["coords"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        hist.append(tuple(float(v.detach()) for v in (losses["seg"], losses["depth"], losses["coords"])))
        done = parts[-1]["last_step"] = step + 1
        if done % 200 == 0 or done == config.steps:
            a = np.mean(hist[-200:], axis=0)
            log(f"pretrain step {done}/{config.steps}: seg {a[0]:.4f} depth {a[1]:.4f} coords {a[2]:.4f} "
                f"({(done - first) * config.batch_size / (time.time() - t0):.0f} crops/s)")
        stopping = stop_after is not None and done >= stop_after and done < config.steps
        if done < config.steps and (done % checkpoint_every == 0 or stopping):
            _save_partial(partial, net, opt, rng, done, hist, before + time.time() - t0, identity, parts)
        if stopping:
            return None
    final = np.mean(hist[-200:], axis=0)
    summary = {
        "config": config.to_dict(), "objects": data.obj_ids, "crops": len(data.items), "images": len(data.images),
        "train_seconds": round(before + time.time() - t0, 1),
        "final_losses": dict(zip(("seg", "depth", "coords"), map(float, final))),
        "sources": list(sources), "torch": torch.__version__,
    }
    if len(parts) > 1:  # a resumed run: its parts' steps and precision
        summary["parts"] = parts
    save_encoder(net, out_path, summary)
    partial.unlink(missing_ok=True)
    return summary


def _packaged_path(name: str) -> Path:
    from importlib.resources import files

    return Path(str(files("pvbench.assets").joinpath(PACKAGED_ENCODERS[name])))


def encoder_record(encoder: str) -> dict[str, Any] | None:
    """``{"name", "path", "sha256"}`` of a profile's ``encoder`` setting (None for ``""``).

    ``encoder`` is a packaged encoder's name (:data:`PACKAGED_ENCODERS`) or a file.
    """
    import hashlib

    if not encoder:
        return None
    path = _packaged_path(encoder) if encoder in PACKAGED_ENCODERS else Path(encoder).expanduser()
    if not path.is_file():
        hint = " (run `pvbench pretrain` to make it)" if encoder in PACKAGED_ENCODERS else ""
        raise PvbenchError(f"encoder '{encoder}': {path} not found{hint}")
    return {"name": encoder, "path": str(path.resolve()), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def load_encoder(encoder: nn.Module, path: Path) -> dict[str, Any]:
    """Copy an encoder file's weights into ``encoder`` (every key and shape must match); its metadata."""
    state, meta = load_encoder_file(path)
    own = encoder.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape)]
    if missing or unexpected or shapes:
        width = meta.get("config", {}).get("width")
        raise PvbenchError(
            f"{path}: encoder of width {width} does not fit this network's encoder "
            f"({len(missing)} missing, {len(unexpected)} unexpected, {len(shapes)} mismatched keys"
            + (f", e.g. {sorted(shapes)[0]}" if shapes else "") + ")")
    encoder.load_state_dict({k: state[k].to(own[k].dtype) for k in own})
    return meta
