"""The network of every variant: one encoder-decoder, :class:`VotingNet`.

    image (B, in_channels, H, W)
      -> ResNet18Encoder (output stride 8)          pvbench.pvnet.resnet
      -> bottleneck on the stride-8 output          PVNet: 3x3 conv 512w -> 256w
                                                    CoS-PVNet: weight self-learning
      -> PVNetDecoder (skips at strides 8, 4, 2 and the image, 3 bilinear x2)
      -> refine                                     PVNet: none; CoS-PVNet: global attention
      -> head: one 1x1 conv to all output channels

``forward`` returns a dict and never votes:

* ``seg``    ``(B, C + 1, H, W)`` logits; channel 0 is background, channel
  ``c + 1`` is object ``c`` (with the default ``C = 1``: channel 1 = object).
* ``vertex`` ``(B, 2KC, H, W)`` raw vector regression; channels
  ``(2K c + 2k, 2K c + 2k + 1)`` are ``(x, y)`` of keypoint ``k`` of object
  ``c`` (x along columns, y along rows). The label is a unit vector; voting
  normalises.
* ``conf``   ``(B, KC, H, W)`` (variants with a confidence head only); channel
  ``K c + k`` is keypoint ``k`` of object ``c``.
* ``amodal`` ``(B, C, H, W)`` logits (with ``NetConfig.amodal`` only): channel
  ``c`` is object ``c``'s whole silhouette, its hidden parts included (BOP's
  ``mask``, where ``seg`` learns ``mask_visib``); one sigmoid per object,
  since the silhouettes of several objects overlap.

The output channel layout of the head conv is ``[seg | amodal | vertex | conf]``
(``amodal`` only where configured, so a ``pvnet`` head's rows stay the leading
rows of a ``pvnet-vc`` head of the same configuration). With
``NetConfig.amodal_branch`` the amodal mask comes from a branch of its own
instead (:class:`AmodalBranch`: two convolutions on the decoder's stride-4
features, its input detached, so its loss trains the branch alone and the
rest of the network learns as it would without it); the head then has the
plain layout ``[seg | vertex | conf]``.

The variants built from it (and their options) are registered in
:mod:`pvbench.pvnet.variants`.

Inputs are images normalised as the data pipeline decides (ImageNet mean/std
when using ImageNet ResNet-18 weights); ``H`` and ``W`` must be divisible by 8.

Example:
    >>> from pvbench.pvnet.registry import create_model
    >>> net = create_model("cos-pvnet", width=0.25, num_keypoints=9).eval()
    >>> out = net(torch.zeros(1, 3, 32, 48))
    >>> {k: tuple(v.shape) for k, v in out.items()}
    {'seg': (1, 2, 32, 48), 'vertex': (1, 18, 32, 48), 'conf': (1, 9, 32, 48)}
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pvbench.errors import PvbenchError

from .decoder import PVNetDecoder, conv_bn_act, pvnet_bottleneck
from .resnet import ResNet18Encoder, load_backbone_weights, scaled_channels

__all__ = ["AmodalBranch", "ConfActivation", "NetConfig", "OUTPUT_STRIDE", "VotingNet"]

OUTPUT_STRIDE = 8
#: the seed of the amodal branch's initial weights (drawn apart from the global generator)
AMODAL_BRANCH_SEED = 1729
ConfActivation = Literal["sigmoid", "tanh"]
_CONF_RANGES: dict[str, tuple[float, float]] = {"sigmoid": (0.0, 1.0), "tanh": (-1.0, 1.0)}


@dataclass(frozen=True)
class NetConfig:
    """Settings shared by every variant.

    Attributes:
        num_keypoints: K, keypoints per object (9 = 8 FPS points + centre).
        width: channel multiplier of encoder and decoder (1.0 = ResNet-18).
        num_classes: C, objects predicted by one model.
        in_channels: image channels.
        backbone_weights: optional torchvision-layout ResNet-18 state dict
            file loaded into the encoder (width 1.0, 3 channels only).
        amodal: also predict each object's amodal mask (the ``amodal`` output).
        amodal_branch: predict it with :class:`AmodalBranch` (needs ``amodal``),
            not with rows of the shared head.
    """

    num_keypoints: int = 9
    width: float = 1.0
    num_classes: int = 1
    in_channels: int = 3
    backbone_weights: str | Path | None = None
    amodal: bool = False
    amodal_branch: bool = False

    def __post_init__(self) -> None:
        for name in ("num_keypoints", "num_classes", "in_channels"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise PvbenchError(
                    f"network config '{name}' must be a positive integer, got {value!r}"
                )
        if not isinstance(self.width, (int, float)) or not self.width > 0:
            raise PvbenchError(
                f"network config 'width' must be a positive number, got {self.width!r}"
            )
        if not isinstance(self.amodal, bool):
            raise PvbenchError(f"network config 'amodal' must be true or false, got {self.amodal!r}")
        if not isinstance(self.amodal_branch, bool):
            raise PvbenchError(f"network config 'amodal_branch' must be true or false, got {self.amodal_branch!r}")
        if self.amodal_branch and not self.amodal:
            raise PvbenchError("network config 'amodal_branch' predicts the amodal mask: it needs 'amodal' too")

    @property
    def head_amodal(self) -> bool:
        """The amodal mask is rows of the shared 1x1 head (``amodal`` without ``amodal_branch``)."""
        return self.amodal and not self.amodal_branch

    @classmethod
    def from_kwargs(cls, cfg: Mapping[str, Any]) -> NetConfig:
        """Build from keyword options; unknown keys raise :class:`PvbenchError`."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise PvbenchError(
                f"unknown network config {', '.join(unknown)}; known: {', '.join(sorted(known))}"
            )
        return cls(**cfg)


class AmodalBranch(nn.Module):
    """Each object's amodal-mask logits from the decoder's stride-4 features.

    Two 3x3 conv-BN-LeakyReLU layers (the second dilated by 2, for the context
    a hidden part needs) and a 1x1 conv to ``num_classes`` logits, upsampled
    bilinearly to the image. Its input is detached: the amodal loss trains
    the branch only, so the rest of the network learns as without it.
    ``(B, c_in, H/4, W/4)`` -> ``(B, num_classes, H, W)``.
    """

    #: channels of the branch's two convolutions
    CHANNELS = 32

    def __init__(self, c_in: int, num_classes: int) -> None:
        super().__init__()
        c = self.CHANNELS
        self.body = nn.Sequential(conv_bn_act(c_in, c, leaky=True), conv_bn_act(c, c, dilation=2, leaky=True))
        self.out = nn.Conv2d(c, num_classes, 1)

    def forward(self, features: Tensor, size: tuple[int, int]) -> Tensor:
        y = self.out(self.body(features.detach()))
        return F.interpolate(y, size=size, mode="bilinear", align_corners=False)


class VotingNet(nn.Module):
    """Encoder, bottleneck, decoder, optional refinement and a 1x1 head.

    Args:
        config: :class:`NetConfig`.
        conf_activation: ``None`` (no ``conf`` output), ``"sigmoid"`` or ``"tanh"``.
        bottleneck: ``(c_in, c_out) -> module`` on the stride-8 encoder output.
        refine: ``(channels) -> module`` on the full-resolution decoder output.

    ``forward(image (B, in_channels, H, W))`` returns the dict described in the
    module docstring.
    """

    def __init__(
        self,
        config: NetConfig,
        conf_activation: ConfActivation | None = None,
        bottleneck: Callable[[int, int], nn.Module] = pvnet_bottleneck,
        refine: Callable[[int], nn.Module] | None = None,
    ) -> None:
        super().__init__()
        if conf_activation is not None and conf_activation not in _CONF_RANGES:
            raise PvbenchError(f"conf_activation must be one of {sorted(_CONF_RANGES)} or None")
        self.config = config
        self.conf_activation = conf_activation
        k, c = config.num_keypoints, config.num_classes
        self.num_keypoints, self.num_classes = k, c
        self.split_names = (["seg"] + (["amodal"] if config.head_amodal else []) + ["vertex"]
                            + (["conf"] if conf_activation else []))
        sizes = {"seg": c + 1, "amodal": c, "vertex": 2 * k * c, "conf": k * c}
        self.split_sizes = [sizes[n] for n in self.split_names]
        self.encoder = ResNet18Encoder(config.width, config.in_channels)
        enc = self.encoder
        c_deep = scaled_channels(256, config.width)
        self.bottleneck = bottleneck(enc.out_channels, c_deep)
        self.decoder = PVNetDecoder(
            c_deep,
            enc.s8_channels,
            enc.s4_channels,
            enc.s2_channels,
            config.in_channels,
            config.width,
            head_outputs=sum(self.split_sizes),
        )
        self.refine: nn.Module = refine(self.decoder.out_channels) if refine else nn.Identity()
        self.head = nn.Conv2d(self.decoder.out_channels, sum(self.split_sizes), 1)
        self.amodal_branch: AmodalBranch | None = None
        if config.amodal_branch:  # built last, on a generator of its own: the other layers start as without it
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(AMODAL_BRANCH_SEED)
                self.amodal_branch = AmodalBranch(self.decoder.s4_channels, c)
        if config.backbone_weights is not None:
            load_backbone_weights(self.encoder, config.backbone_weights)
        if self.channels_last:
            self.to(memory_format=torch.channels_last)

    #: Compute in the channels-last (NHWC) layout: oneDNN's CPU convolutions are
    #: much faster in it (2 cores, bf16 autocast: forward at 480x640 176 vs
    #: 334 ms; cpu-profile training +17% pvnet, +27% cos-pvnet) and GPUs' tensor
    #: cores prefer it. Inputs are converted on entry; outputs are returned in
    #: the usual contiguous NCHW layout.
    channels_last = True

    @property
    def output_names(self) -> tuple[str, ...]:
        """The names of :meth:`forward`'s outputs: the head's (:attr:`split_names`), with the branch's
        ``amodal`` after ``seg`` where there is one."""
        names = list(self.split_names)
        if self.amodal_branch is not None:
            names.insert(1, "amodal")
        return tuple(names)

    @property
    def conf_range(self) -> tuple[float, float] | None:
        """Open interval of ``conf`` values, or ``None`` without a ``conf`` output."""
        return _CONF_RANGES[self.conf_activation] if self.conf_activation else None

    def _check_input(self, image: Tensor) -> None:
        """Raise :class:`PvbenchError` unless ``image`` is ``(B, in_channels, 8m, 8n)``."""
        if image.ndim != 4 or image.shape[1] != self.config.in_channels:
            raise PvbenchError(
                f"network input must be (B, {self.config.in_channels}, H, W), "
                f"got {tuple(image.shape)}"
            )
        h, w = image.shape[-2:]
        if h % OUTPUT_STRIDE or w % OUTPUT_STRIDE:
            s = OUTPUT_STRIDE
            raise PvbenchError(
                f"network input height and width must be divisible by {s}, got {h}x{w} "
                f"(pad or resize, e.g. to {-(-h // s) * s}x{-(-w // s) * s})"
            )

    def _split(self, raw: Tensor) -> dict[str, Tensor]:
        """``(B, sum(split_sizes), H, W)`` -> ``{"seg"[, "amodal"], "vertex"[, "conf"]}``."""
        out = dict(zip(self.split_names, torch.split(raw, self.split_sizes, dim=1)))
        if self.conf_activation == "sigmoid":
            out["conf"] = torch.sigmoid(out["conf"])
        elif self.conf_activation == "tanh":
            out["conf"] = torch.tanh(out["conf"])
        return out

    def forward(self, image: Tensor) -> dict[str, Tensor]:
        """``(B, in_channels, H, W)`` -> dict.

        ``seg`` ``(B, C+1, H, W)``, ``vertex`` ``(B, 2KC, H, W)``, with a
        confidence head ``conf`` ``(B, KC, H, W)``, and with ``amodal``
        configured ``amodal`` ``(B, C, H, W)``.
        """
        self._check_input(image)
        if self.channels_last:
            image = image.contiguous(memory_format=torch.channels_last)
        f = self.encoder(image)
        if self.amodal_branch is None:
            y = self.decoder(self.bottleneck(f.out), f.s8, f.s4, f.s2, image)
            return self._split(self.head(self.refine(y)).contiguous())
        y, y4 = self.decoder(self.bottleneck(f.out), f.s8, f.s4, f.s2, image, with_s4=True)
        out = self._split(self.head(self.refine(y)).contiguous())
        amodal = self.amodal_branch(y4, tuple(image.shape[-2:])).contiguous()
        return {"seg": out.pop("seg"), "amodal": amodal, **out}

