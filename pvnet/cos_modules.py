"""CoS-PVNet's two modules: weight self-learning (sec. 3.2) and global attention (sec. 3.3).

Weight self-learning module (WSL), :class:`WeightSelfLearning`
    Section 3.2: "the feature maps output by the encoder are input into the
    weight self-learning module to extract dense features. Finally, connect the
    result feature maps from all branches and feed them to another 1x1
    convolution ... the number of output channels is set to 256." It sits on
    the skip path between encoder and decoder. Where the paper is silent we
    decided (all configurable):

    * branches: one 1x1 conv and three 3x3 convs with dilation 6, 12, 18 (the
      ASPP layout of DeepLab v3, which the cited ASPP-DF-PVNet builds on), each
      conv, BN, ReLU to ``256w`` channels. No image-pooling branch: global
      context is the job of the global attention module, and a BN on a 1x1
      pooled map fails for a batch of one in training.
    * fusion: concat (``4 x 256w``), 1x1 conv -> ``256w``, BN, ReLU.
    * it replaces PVNet's 3x3 ``512w -> 256w`` bottleneck conv (both give the
      256 channels the decoder expects), so the rest of the decoder is PVNet's.

Global attention module (GAM), :class:`GlobalAttention`
    Section 3.3, for an input ``X`` ``(B, C, H, W)``::

        D = Cd(X)          dilated 3x3 conv, BN, ReLU      (B, C, H, W)
        G = GAP(D)         global average pooling           (B, C)
        W = MLP(G)         C -> C/r -> C, ReLU, sigmoid     (B, C), broadcast over H, W
        A = X * W          element-wise
        Z = ReLU(A + X)                                     (B, C, H, W)

    Decisions where the paper is silent: dilation 2, MLP reduction r = 4
    (hidden at least 1), sigmoid on ``W`` so each channel is scaled by a factor
    in (1, 2) before the ReLU. ``W`` is one weight per channel (the paper calls
    it "the same dimension as X"; a vector from GAP can only match X by
    broadcasting). Placement: section 3.6 step 6 applies it "before predicting
    the feature map", so :mod:`pvbench.pvnet.networks` puts it on the decoder's
    full-resolution features, just before the 1x1 output convolution.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .decoder import conv_bn_act

__all__ = ["DEFAULT_WSL_RATES", "GlobalAttention", "WeightSelfLearning"]

#: Dilation rates of the WSL's 3x3 branches (a 1x1 branch is always added).
DEFAULT_WSL_RATES: tuple[int, ...] = (6, 12, 18)


class WeightSelfLearning(nn.Module):
    """Parallel dilated conv branches, concatenated and fused by a 1x1 conv.

    Args:
        c_in: input channels (the encoder's ``512w``).
        c_out: branch and output channels (``256w``).
        rates: dilation rates of the 3x3 branches; a 1x1 branch is added.

    ``(B, c_in, h, w)`` -> ``(B, c_out, h, w)``.
    """

    def __init__(self, c_in: int, c_out: int, rates: Sequence[int] = DEFAULT_WSL_RATES) -> None:
        super().__init__()
        branches = [conv_bn_act(c_in, c_out, kernel=1)]
        branches += [conv_bn_act(c_in, c_out, kernel=3, dilation=int(r)) for r in rates]
        self.branches = nn.ModuleList(branches)
        self.fuse = conv_bn_act(c_out * len(branches), c_out, kernel=1)

    def forward(self, x: Tensor) -> Tensor:
        """``(B, c_in, h, w)`` -> ``(B, c_out, h, w)``."""
        return self.fuse(torch.cat([branch(x) for branch in self.branches], dim=1))


class GlobalAttention(nn.Module):
    """``Z = ReLU(X * MLP(GAP(Cd(X))) + X)``; shape-preserving ``(B, C, H, W)``.

    Args:
        channels: ``C``.
        dilation: dilation of the context conv ``Cd``.
        reduction: hidden width of the MLP is ``max(1, C // reduction)``.
    """

    def __init__(self, channels: int, dilation: int = 2, reduction: int = 4) -> None:
        super().__init__()
        hidden = max(1, channels // reduction)
        self.context = conv_bn_act(channels, channels, kernel=3, dilation=dilation)
        self.mlp = nn.Sequential(
            nn.Linear(channels, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, channels),
            nn.Sigmoid(),
        )

    def forward(self, x: Tensor) -> Tensor:
        """``(B, C, H, W)`` -> ``(B, C, H, W)``."""
        g = self.context(x).mean(dim=(2, 3))  # (B, C)
        w = self.mlp(g)[:, :, None, None]  # (B, C, 1, 1)
        # X * W + X as X * (W + 1): one pass over the full-resolution map, not two
        return torch.relu(x * (w + 1.0))
