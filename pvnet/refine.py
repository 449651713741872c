r"""The last stage of voting: least-squares refinement and the hypotheses' spread.

Steps 5 and 6 of :func:`pvbench.pvnet.voting.vote_keypoints`. Coordinates are
pixels relative to the image centre; ``K`` keypoints, ``M`` pixels.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .ransac import kernel

__all__ = ["Pool", "refine", "weighted_cov"]


class Pool:
    """Rays for least squares: pixels ``xs, ys`` ``(1, M)`` or ``(K, M)``, unit vectors ``(K, M)``.

    The vectors are rows 0 and 1 of ``V (K, 3, M)``; row 2 is scratch space for
    the residuals. A vector is zero where the pixel does not vote for that
    keypoint (zero or non-finite vector, or removed by the filter): it never
    passes the inlier test and adds nothing to the sums. ``okf (K, M)`` is the
    0/1 float of the voting pixels, or ``None`` when all vote.
    """

    def __init__(self, xs: Tensor, ys: Tensor, V: Tensor, okf: Tensor | None):
        self.xs = xs if xs.ndim == 2 else xs.unsqueeze(0)  # (1, M) shared or (K, M)
        self.ys = ys if ys.ndim == 2 else ys.unsqueeze(0)
        self.V, self.okf = V, okf
        self.vx, self.vy = V[:, 0], V[:, 1]


def _solve_step(h: Tensor, S: Tensor, count: Tensor) -> Tensor:
    """``h + delta`` from the sums ``S (K, 2, 3)`` float64; ``h`` where the system is degenerate."""
    nxx, nxy, nyy = S[:, 1, 1], -S[:, 0, 1], S[:, 0, 0]
    bx, by = -S[:, 1, 2], S[:, 0, 2]
    det = nxx * nyy - nxy * nxy
    good = (count >= 2) & (det > 1e-10 * (nxx + nyy) ** 2) & torch.isfinite(det)
    safe = torch.where(good, det, torch.ones_like(det))
    delta = torch.stack([(nyy * bx - nxy * by) / safe, (nxx * by - nxy * bx) / safe], 1)
    return torch.where(good.unsqueeze(1), h + delta, h)


def refine(h: Tensor, pool: Pool, tan_t: float, iterations: int, rho: Tensor | None,
           distance_power: float = 0.0, min_distance: float = 1.0) -> tuple[Tensor, Tensor]:
    """Least-squares refinement of ``h (K, 2)`` float64 over the rays of ``pool``.

    Each iteration takes the inliers of the current estimate (weights
    ``max(|h - p|, min_distance) ** -distance_power``: 0 gives PVNet's plain
    perpendicular distances, 2 squared angles; times the distance-filter kernel
    of width ``rho (K, 1, 1)`` px where given) and the step ``delta``
    minimising ``sum_p w_p (n_p . (h + delta - p))^2``, ``n_p = (vy, -vx)`` the
    unit normal of ray ``p``: ``N delta = b``, ``N = sum w n n^T``,
    ``b = -sum w n c_p`` with the residual ``c_p = (h - p) x v_p = n_p . (h - p)``.
    Working from the residuals at the current estimate keeps float32 sums free
    of cancellation. Keeps the previous estimate where ``N`` is degenerate
    (fewer than 2 inliers, or all inlier rays parallel). ``iterations = 0``
    only counts. ``tan_t`` is the tangent of the inlier angle.

    Returns:
        the new ``h (K, 2)`` and the inlier counts ``(K,)`` int64 of the
        estimate the last step started from.
    """
    k, _, m = pool.V.shape
    vx, vy = pool.vx, pool.vy
    count = torch.zeros(k, dtype=torch.float32, device=h.device)
    Wb = vx.new_empty(k, 2, m)
    for _ in range(max(iterations, 1)):
        hx = h[:, :1].to(torch.float32)
        hy = h[:, 1:].to(torch.float32)
        dx = hx - pool.xs
        dy = hy - pool.ys
        d = torch.hypot(dx, dy) if (iterations > 0 and rho is not None) else None
        inv_d = None  # the angular weight max(|h - p|, min_distance) ** -power
        if iterations > 0 and distance_power > 0:
            d2 = (dx * dx).addcmul_(dy, dy).clamp_min_(min_distance * min_distance)
            inv_d = d2.reciprocal_() if distance_power == 2 else d2.pow_(-0.5 * distance_power)
        cross = torch.mul(dx, vy, out=pool.V[:, 2])
        cross.addcmul_(dy, vx, value=-1.0)  # (h - p) x v
        dot = dx.mul_(vx).addcmul_(dy, vy)  # (h - p) . v
        w = dot.mul_(tan_t).sub_(cross.abs()).gt_(0.0)  # (K, M) 0/1: cos > threshold
        count = w.sum(1)
        if iterations == 0:
            break
        if inv_d is not None:  # angular residuals: |n . (h - p)| / |h - p|
            w.mul_(inv_d)
        if d is not None:
            if pool.okf is not None:
                d.add_((1.0 - pool.okf) * 1e30)
            w.mul_(kernel(d, rho.view(-1, 1)))
        torch.mul(w, vx, out=Wb[:, 0])
        torch.mul(w, vy, out=Wb[:, 1])
        S = torch.bmm(Wb, pool.V.transpose(1, 2)).to(torch.float64)  # (K, 2, 3): sum w v_i (vx, vy, c)_j
        h = _solve_step(h, S, count)
    return h, count.round().to(torch.long)


def weighted_cov(hyps: Tensor, scores: Tensor, mean: Tensor, ratio: float) -> tuple[Tensor, Tensor]:
    """Score-weighted ``(K, 2, 2)`` covariance (px^2) of ``hyps (K, N, 2)`` around ``mean (K, 2)``,
    and their weighted mean ``(K, 2)`` (NaN where no hypothesis has weight).

    Hypotheses with a score (``(K, N)``) < ``ratio`` times the best (or <= 0) get weight 0.
    """
    s = scores.to(torch.float64)
    best = s.amax(1, keepdim=True)
    w = torch.where((s > 0) & (s >= ratio * best), s, torch.zeros_like(s))
    wsum = w.sum(1, keepdim=True)
    wn = w / torch.where(wsum > 0, wsum, torch.ones_like(wsum))
    h = hyps.to(torch.float64)
    hyp_mean = (wn.unsqueeze(-1) * h).sum(1)
    d = h - mean.unsqueeze(1)
    wd = wn.unsqueeze(-1) * d
    cov = torch.bmm(wd.transpose(1, 2), d)
    return cov, torch.where((wsum <= 0), torch.nan, hyp_mean)
