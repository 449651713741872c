"""The oracle: ground-truth mask and vector field through the same voting and PnP.

The upper bound shown next to the trained variants: what the pipeline
(:func:`pvbench.pvnet.pnp.estimate_pose_from_outputs`) reaches when the
network's outputs are the labels themselves, optionally degraded in a
controlled, seeded way:

* ``angular_noise_deg``: every vector of every keypoint is rotated by an
  independent ``N(0, sigma^2)`` angle (degrees).
* ``outlier_fraction``: that fraction of the object's pixels (chosen uniformly
  without replacement, the same pixels for all keypoints) get uniformly random
  unit vectors instead.

For a variant whose pixel filter reads ``conf`` (``pvnet-vc``, ``cos-pvnet``)
the oracle's ``conf`` is the variant's training label of the degraded field
(its registry entry's ``oracle_conf``), i.e. a perfect confidence head.

Pixel ``(row i, col j)`` is at ``(x, y) = (j, i)`` (pixel centres at integer
coordinates, OpenCV). A pixel exactly on a keypoint gets a zero vector for it
(it votes for nothing). ``seg`` logits are +-10.

Example:
    >>> import numpy as np, torch
    >>> mask = torch.zeros(30, 30, dtype=torch.bool); mask[5:25, 5:25] = True
    >>> field = gt_vector_field(mask, np.array([[3.0, 4.0]]))
    >>> field.vertex.shape, round(float(field.vertex[:, 10, 10].norm()), 6)
    (torch.Size([2, 30, 30]), 1.0)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import ArrayLike
from torch import Tensor

from pvbench.errors import PvbenchError
from pvbench.geometry.camera import project_points

from .filters import get_pixel_filter
from .pnp import PnPConfig, PoseEstimate, estimate_pose_from_outputs
from .registry import VARIANTS, OracleConf
from .voting import VotingConfig

__all__ = ["OracleField", "OracleResult", "gt_vector_field", "oracle_outputs", "run_oracle"]


@dataclass(frozen=True)
class OracleField:
    """A ground-truth vector field, possibly degraded.

    Attributes:
        mask: ``(H, W)`` bool object pixels.
        vertex: ``(2K, H, W)`` float32 unit vectors (zero outside the mask).
        true_vertex: ``(2K, H, W)`` the noise-free field.
        outliers: ``(H, W)`` bool pixels whose vectors were replaced.
        keypoints_2d: ``(K, 2)`` float64 keypoints ``(x, y)``.
    """

    mask: Tensor
    vertex: Tensor
    true_vertex: Tensor
    outliers: Tensor
    keypoints_2d: Tensor


def gt_vector_field(
    mask: Tensor | ArrayLike,
    keypoints_2d: Tensor | ArrayLike,
    *,
    angular_noise_deg: float = 0.0,
    outlier_fraction: float = 0.0,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> OracleField:
    """Unit vectors from every mask pixel to every keypoint, optionally degraded.

    Args:
        mask: ``(H, W)`` object pixels.
        keypoints_2d: ``(K, 2)`` pixel ``(x, y)`` (may lie outside the image).
        angular_noise_deg: std of the per-vector angular noise, degrees (>= 0).
        outlier_fraction: fraction in [0, 1] of mask pixels given random vectors.
        generator: torch generator; required when any degradation is asked for.
            Draws are made on its device (CPU normally), then moved.
        device: where the field lives (default: the mask's device).

    Returns:
        :class:`OracleField`.
    """
    mask_t = torch.as_tensor(mask)
    if mask_t.ndim != 2:
        raise PvbenchError(f"mask must be (H, W), got shape {tuple(mask_t.shape)}")
    device = torch.device(device) if device is not None else mask_t.device
    mask_t = (mask_t != 0).to(device)
    kp = torch.as_tensor(keypoints_2d, dtype=torch.float64).to(device)
    if kp.ndim != 2 or kp.shape[1] != 2 or kp.shape[0] == 0 or not bool(torch.isfinite(kp).all()):
        raise PvbenchError(f"keypoints_2d must be a finite (K, 2) array, got shape {tuple(kp.shape)}")
    if not (math.isfinite(angular_noise_deg) and angular_noise_deg >= 0):
        raise PvbenchError(f"angular_noise_deg must be >= 0, got {angular_noise_deg!r}")
    if not 0.0 <= outlier_fraction <= 1.0:
        raise PvbenchError(f"outlier_fraction must be in [0, 1], got {outlier_fraction!r}")
    if (angular_noise_deg > 0 or outlier_fraction > 0) and generator is None:
        raise PvbenchError("a degraded oracle field needs an explicit torch.Generator")
    k = kp.shape[0]
    h, w = mask_t.shape
    # only the mask's pixels carry vectors: compute them there (row-major order,
    # as the draws below index them) and scatter into zero (2K, H, W) maps
    idx = mask_t.reshape(-1).nonzero().squeeze(1)
    n = int(idx.numel())
    ys = torch.div(idx, w, rounding_mode="floor").to(torch.float64)
    xs = (idx % w).to(torch.float64)
    dx = kp[:, 0:1] - xs  # (K, n)
    dy = kp[:, 1:2] - ys
    # a pixel on a keypoint (norm 0, so dx = dy = 0) gets the zero vector
    norm = torch.sqrt(dx * dx + dy * dy).clamp_min_(torch.finfo(torch.float64).tiny)
    ux, uy = dx / norm, dy / norm
    vx, vy = ux, uy
    outliers = torch.zeros(h, w, dtype=torch.bool, device=device)
    gdev = generator.device if generator is not None else device
    if angular_noise_deg > 0 and n:
        ang = torch.randn((k, n), generator=generator, device=gdev, dtype=torch.float64).to(device)
        ang = ang * math.radians(angular_noise_deg)
        c, s = torch.cos(ang), torch.sin(ang)
        vx, vy = c * ux - s * uy, s * ux + c * uy
    n_out = int(round(outlier_fraction * n))
    if n_out:
        pick = torch.randperm(n, generator=generator, device=gdev)[:n_out].to(device)
        ang = torch.rand((k, n_out), generator=generator, device=gdev, dtype=torch.float64).to(device) * (2 * math.pi)
        vx, vy = vx.clone(), vy.clone()
        vx[:, pick] = torch.cos(ang)
        vy[:, pick] = torch.sin(ang)
        outliers.view(-1)[idx[pick]] = True

    def dense(fx: Tensor, fy: Tensor) -> Tensor:
        """(K, n) components at the mask pixels -> (2K, H, W) float32, zero elsewhere."""
        out = torch.zeros(k, 2, h * w, dtype=torch.float32, device=device)
        out[:, 0, idx] = fx.to(torch.float32)
        out[:, 1, idx] = fy.to(torch.float32)
        return out.view(2 * k, h, w)

    true_vertex = dense(ux, uy)
    vertex = true_vertex if vx is ux else dense(vx, vy)
    return OracleField(mask_t, vertex, true_vertex, outliers, kp)


def oracle_outputs(field: OracleField, variant: str = "pvnet") -> dict[str, Tensor]:
    """Network-style outputs of one image (batch of 1) from an oracle field.

    Returns ``{"seg": (1, 2, H, W), "vertex": (1, 2K, H, W)}`` plus, for a
    variant whose pixel filter reads ``conf``, ``"conf": (1, K, H, W)``: the
    variant's ``oracle_conf`` label computed from the degraded and the true
    field. ``variant`` is a variant name (or the name of a filter that does not
    read ``conf``).
    """
    flt = get_pixel_filter(variant)
    logit = torch.where(field.mask, 10.0, -10.0).to(torch.float32)
    out = {"seg": torch.stack([-logit, logit]).unsqueeze(0), "vertex": field.vertex.unsqueeze(0)}
    if flt.needs_conf:
        label = _confidence_label(variant)
        pred, true = field.vertex.unsqueeze(0), field.true_vertex.unsqueeze(0)
        out["conf"] = label(pred, true, field.keypoints_2d.to(torch.float32).unsqueeze(0)).to(torch.float32)
    return out


def _confidence_label(variant: str) -> OracleConf:
    """The oracle's confidence label of ``variant`` (its registry entry's ``oracle_conf``)."""
    entry = VARIANTS.get(variant) if variant in VARIANTS else None
    if entry is None or entry.oracle_conf is None:
        raise PvbenchError(f"the oracle has no confidence label for variant '{variant}'")
    return entry.oracle_conf


@dataclass(frozen=True)
class OracleResult:
    """The oracle's field, votes and pose.

    Attributes:
        field: :class:`OracleField`.
        estimate: :class:`~pvbench.pvnet.pnp.PoseEstimate` (``votes``, ``pose``).
    """

    field: OracleField
    estimate: PoseEstimate

    @property
    def votes(self):
        return self.estimate.votes

    @property
    def pose(self):
        return self.estimate.pose


def run_oracle(
    mask: Tensor | ArrayLike,
    keypoints_3d: ArrayLike,
    T_m2c: ArrayLike,
    K_cam: ArrayLike,
    *,
    generator: torch.Generator,
    variant: str = "pvnet",
    angular_noise_deg: float = 0.0,
    outlier_fraction: float = 0.0,
    voting_config: VotingConfig = VotingConfig(),
    pnp_config: PnPConfig = PnPConfig(),
    method: str = "uncertainty",
    device: torch.device | str | None = None,
) -> OracleResult:
    """Project the keypoints with the true pose, build the field, vote and solve.

    Args:
        mask: ``(H, W)`` object pixels (e.g. the visible mask of a rendered image).
        keypoints_3d: ``(K, 3)`` model keypoints (metres).
        T_m2c: ``(4, 4)`` ground-truth pose.
        K_cam: ``(3, 3)`` intrinsics.
        generator: used for the degradation and for voting.
        variant, voting_config, pnp_config, method: as in
            :func:`~pvbench.pvnet.pnp.estimate_pose_from_outputs`.
        device: where to vote (default: the mask's device).
    """
    X = np.asarray(keypoints_3d, dtype=np.float64)
    kp2d = project_points(K_cam, T_m2c, X)
    field = gt_vector_field(
        mask, kp2d, angular_noise_deg=angular_noise_deg, outlier_fraction=outlier_fraction,
        generator=generator, device=device,
    )
    est = estimate_pose_from_outputs(
        oracle_outputs(field, variant), X, K_cam, variant=variant, voting_config=voting_config,
        pnp_config=pnp_config, method=method, generator=generator,
    )
    return OracleResult(field, est)
