"""PVNet's decoder: skip connections and bilinear upsampling back to H x W.

Section III.A of the spherical-robot paper: the decoder "consists of 5
convolution layers and 3 bilinear interpolation upsampling layers" and restores
the ``H/8 x W/8`` encoder output to ``H x W``. As in PVNet, the five are

1. the bottleneck on the stride-8 encoder output, 3x3 conv ``512w -> 256w``
   with BN and ReLU (:func:`pvnet_bottleneck`; CoS-PVNet replaces it with its
   weight self-learning module, see :mod:`pvbench.pvnet.cos_modules`), then in
   :class:`PVNetDecoder`
2. concat with the stride-8 skip (stage 3, ``128w``), 3x3 conv -> ``128w``,
   upsample x2 to ``H/4``;
3. concat with the stride-4 skip (stage 2, ``64w``), 3x3 conv -> ``64w``,
   upsample x2 to ``H/2``;
4. concat with the stride-2 skip (stage 1 before max-pool, ``64w``), 3x3 conv
   -> ``max(32w, HEAD_MIN_CHANNELS)``, upsample x2 to ``H``;
5. concat with the input image, 3x3 conv -> ``max(32w, HEAD_MIN_CHANNELS,
   head outputs)``.

The last two stages never narrow below 32 channels (as clean-pvnet keeps
them whatever the width), nor below the head's output count: a 1x1 head
reading fewer features than it writes makes the 2K vector channels linear
functions of fewer features, a rank limit that costs accuracy at every width
below 1.

Each of 2-5 is conv (no bias), BN, LeakyReLU(0.1). Upsampling is bilinear with
``align_corners=False`` to the exact size of the next skip. The 1x1 output
convolution is not part of the decoder (see :class:`pvbench.pvnet.networks.VotingNet`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .resnet import scaled_channels

__all__ = ["HEAD_MIN_CHANNELS", "PVNetDecoder", "conv_bn_act", "pvnet_bottleneck"]

LEAKY_SLOPE = 0.1
#: The fewest channels of the decoder's last two stages, whatever the width.
HEAD_MIN_CHANNELS = 32


def conv_bn_act(
    c_in: int, c_out: int, kernel: int = 3, dilation: int = 1, leaky: bool = False
) -> nn.Sequential:
    """Conv (no bias, size-preserving padding), BN, ReLU or LeakyReLU(0.1).

    ``(B, c_in, H, W)`` -> ``(B, c_out, H, W)``.
    """
    act: nn.Module = nn.LeakyReLU(LEAKY_SLOPE, inplace=True) if leaky else nn.ReLU(inplace=True)
    pad = dilation * (kernel - 1) // 2
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, padding=pad, dilation=dilation, bias=False),
        nn.BatchNorm2d(c_out),
        act,
    )


def pvnet_bottleneck(c_in: int, c_out: int) -> nn.Sequential:
    """PVNet's 3x3 conv, BN, ReLU on the encoder output: ``(B, c_in, h, w) -> (B, c_out, h, w)``."""
    return conv_bn_act(c_in, c_out, 3)


def _up_to(x: Tensor, like: Tensor) -> Tensor:
    """Bilinear resize of ``x`` ``(B, C, h, w)`` to the spatial size of ``like``."""
    return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)


class PVNetDecoder(nn.Module):
    """Four skip-fusion convs and three bilinear x2 upsamplings (stride 8 -> 1).

    Args:
        c_deep: channels of the bottleneck output at stride 8.
        c_s8, c_s4, c_s2: channels of the encoder skips at strides 8, 4, 2.
        c_image: channels of the input image.
        width: channel multiplier for the decoder (128/64/32/32 at 1.0).
        head_outputs: channels the 1x1 head after the decoder writes; the
            last stage has at least that many.

    ``forward(deep, s8, s4, s2, image)`` with ``deep`` and ``s8`` of size
    ``(H/8, W/8)``, ``s4`` ``(H/4, W/4)``, ``s2`` ``(H/2, W/2)``, ``image``
    ``(B, c_image, H, W)`` returns ``(B, out_channels, H, W)``.
    """

    def __init__(
        self, c_deep: int, c_s8: int, c_s4: int, c_s2: int, c_image: int, width: float = 1.0,
        head_outputs: int = 0,
    ) -> None:
        super().__init__()
        d8, d4, d2, d1 = (scaled_channels(c, width) for c in (128, 64, 32, 32))
        d2 = max(d2, HEAD_MIN_CHANNELS)
        d1 = max(d1, HEAD_MIN_CHANNELS, head_outputs)
        self.fuse8 = conv_bn_act(c_deep + c_s8, d8, leaky=True)
        self.fuse4 = conv_bn_act(d8 + c_s4, d4, leaky=True)
        self.fuse2 = conv_bn_act(d4 + c_s2, d2, leaky=True)
        self.fuse1 = conv_bn_act(d2 + c_image, d1, leaky=True)
        self.out_channels = d1
        #: channels of the stride-4 features (``forward(..., with_s4=True)``)
        self.s4_channels = d4

    def forward(self, deep: Tensor, s8: Tensor, s4: Tensor, s2: Tensor, image: Tensor,
                with_s4: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Fuse skips from coarse to fine; returns ``(B, out_channels, H, W)``, and with ``with_s4`` also
        the stride-4 features ``(B, s4_channels, H/4, W/4)``."""
        y = self.fuse8(torch.cat([deep, s8], dim=1))
        y4 = self.fuse4(torch.cat([_up_to(y, s4), s4], dim=1))
        y = self.fuse2(torch.cat([_up_to(y4, s2), s2], dim=1))
        y = self.fuse1(torch.cat([_up_to(y, image), image], dim=1))
        return (y, y4) if with_s4 else y
