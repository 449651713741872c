r"""The RANSAC stage of voting: the scoring sample, hypotheses, scoring, stopping.

Tensor kernels of :func:`pvbench.pvnet.voting.vote_keypoints` (steps 2-4 of
its docstring). Shapes: ``K`` keypoints, ``P`` scoring pixels per keypoint,
``H`` hypotheses per round. Coordinates are pixels relative to the image
centre, float32. Every random draw is made on the generator's device and moved
to the data's device, so a seed gives the same draws on any device.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = [
    "Scorer",
    "ScoringSample",
    "Search",
    "distance_coefficients",
    "draw_uniform",
    "first_valid",
    "homogeneous",
    "intersections",
    "kernel",
    "line_coefficients",
    "make_scorer",
    "randperm",
    "score",
    "scoring_sample",
    "search_hypotheses",
    "systematic",
]


# --------------------------------------------------------------------------- random draws


def draw_uniform(shape: tuple[int, ...], generator: torch.Generator, device: torch.device) -> Tensor:
    """``U[0, 1)`` floats drawn on the generator's device, moved to ``device``."""
    return torch.rand(shape, generator=generator, device=generator.device).to(device)


def randperm(n: int, generator: torch.Generator, device: torch.device) -> Tensor:
    """A random permutation of ``0..n-1`` (int64) drawn on the generator's device, moved to ``device``."""
    return torch.randperm(n, generator=generator, device=generator.device).to(device)


def systematic(n: int, m: int, generator: torch.Generator, device: torch.device) -> Tensor:
    """``m`` of ``0..n-1`` (``m <= n``), increasing: every ``n / m``-th from a random start.

    Each index is drawn with probability ``m / n``; the sample is spread evenly
    over the (raster-ordered) pixels.
    """
    step = n / m
    start = float(draw_uniform((1,), generator, device)[0]) * step
    pos = torch.arange(m, device=device, dtype=torch.float64).mul_(step).add_(start)
    return pos.to(torch.long).clamp_(max=n - 1)


def first_valid(valid: Tensor, count: int) -> tuple[Tensor, Tensor]:
    """Per row, the column indices of the first ``count`` True entries, packed left.

    Args:
        valid: ``(K, M)`` bool.
        count: ``P``.

    Returns:
        ``cols (K, P)`` int64 (0 beyond a row's count) and ``n (K,)`` int64.
    """
    k, _ = valid.shape
    csum = valid.cumsum(1)
    take = valid & (csum <= count)
    rows, cols = take.nonzero(as_tuple=True)
    out = torch.zeros(k, count, dtype=torch.long, device=valid.device)
    out[rows, csum[rows, cols] - 1] = cols
    return out, take.sum(1)


# --------------------------------------------------------------------------- scoring terms


def line_coefficients(px: Tensor, py: Tensor, vx: Tensor, vy: Tensor, tan_t: float) -> Tensor:
    """``(K, 3, 2P)``: the two half-plane tests of every pixel, linear in ``(hx, hy, 1)``.

    Pixel ``p`` with vector ``v`` (any length) votes for ``h`` iff ``L1 > 0`` and
    ``L2 > 0``, ``L1,2 = tan(theta) (d . v) -+ (d x v)``, ``d = h - p``; this is
    ``cos(d, v) > cos(theta)``. A zero vector gives ``L = 0``: never a vote.

    Args:
        px, py, vx, vy: ``(K, P)`` pixel coordinates and vectors.
    """
    tvx, tvy = vx * tan_t, vy * tan_t
    pc = px * vy - py * vx
    tpv = px * tvx + py * tvy
    return torch.stack(
        [torch.cat([tvx - vy, tvx + vy], 1), torch.cat([tvy + vx, tvy - vx], 1), torch.cat([pc - tpv, -pc - tpv], 1)],
        1,
    )


def distance_coefficients(px: Tensor, py: Tensor, okf: Tensor) -> Tensor:
    """``(K, 4, P)`` with ``(hx, hy, 1, |h|^2) @ B = |h - p|^2`` (~1e30 where ``okf`` is 0)."""
    pp = px * px + py * py + (1.0 - okf) * 1e30
    return torch.stack([-2.0 * px, -2.0 * py, pp, torch.ones_like(pp)], 1)


def homogeneous(h: Tensor, squared: bool = False) -> Tensor:
    """``(..., 2)`` -> ``(..., 3)`` ``(x, y, 1)``, or ``(..., 4)`` ``(x, y, 1, x^2 + y^2)``."""
    parts = [h, torch.ones_like(h[..., :1])]
    if squared:
        parts.append((h * h).sum(-1, keepdim=True))
    return torch.cat(parts, -1)


def kernel(d: Tensor, rho: Tensor | float) -> Tensor:
    """Distance-filter weights from distances ``d (..., P)`` in pixels, in place.

    ``exp(-((d - d_min) / rho)^2 / 2)``, ``d_min`` over the last dim.
    """
    d_min = d.amin(-1, keepdim=True)
    return d.sub_(d_min).div_(rho).square_().mul_(-0.5).exp_()


def score(hyp: Tensor, A: Tensor, chunk: int, B: Tensor | None, rho: Tensor | None) -> Tensor:
    """Scores ``(K, H)`` float32 of hypotheses ``hyp (K, H, 2)`` against ``A (K, 3, 2P)``.

    Unweighted: inlier counts. With the distance filter (``B (K, 4, P)``,
    ``rho (K, 1, 1)``): the sum of the kernel weights of the inliers.
    ``chunk`` hypotheses are scored at a time.
    """
    p = A.shape[2] // 2
    h = hyp.shape[1]
    ht = homogeneous(hyp, squared=B is not None)
    out = []
    for s in range(0, h, chunk):
        hc = ht[:, s : s + chunk]
        lin = torch.bmm(hc[..., :3], A)
        inl = torch.minimum(lin[..., :p], lin[..., p:]).gt_(0.0)
        if B is not None:
            inl.mul_(kernel(torch.bmm(hc, B).clamp_min_(0.0).sqrt_(), rho))
        out.append(inl.sum(-1))
    return out[0] if len(out) == 1 else torch.cat(out, 1)


def intersections(
    px: Tensor, py: Tensor, vx: Tensor, vy: Tensor, i: Tensor, j: Tensor, eps: float
) -> tuple[Tensor, Tensor]:
    """Intersections ``(K, H, 2)`` of the rays of pixel pairs ``(i, j)`` (each ``(K, H)``) and their validity.

    ``vx, vy`` are unit (or zero: no ray). Valid: not parallel
    (``|v_i x v_j| > eps``) and the point ahead of both pixels.
    """
    g = lambda t, idx: torch.gather(t, 1, idx)  # noqa: E731
    pix, piy, vix, viy = g(px, i), g(py, i), g(vx, i), g(vy, i)
    pjx, pjy, vjx, vjy = g(px, j), g(py, j), g(vx, j), g(vy, j)
    cross = vix * vjy - viy * vjx
    dx, dy = pjx - pix, pjy - piy
    s = (dx * vjy - dy * vjx) / cross  # along ray i
    u = (dx * viy - dy * vix) / cross  # along ray j
    hyp = torch.stack([pix + s * vix, piy + s * viy], -1)
    ok = (cross.abs() > eps) & (s >= 0) & (u >= 0) & torch.isfinite(hyp).all(-1)
    return torch.where(ok.unsqueeze(-1), hyp, 0.0), ok


# --------------------------------------------------------------------------- the rounds


@dataclass(frozen=True)
class ScoringSample:
    """The ``P`` pixels per keypoint that hypotheses are drawn from and scored on.

    Attributes:
        px, py: ``(K, P)`` float32 pixel coordinates (relative to the image centre).
        vx, vy: ``(K, P)`` float32 unit vectors (zero beyond a keypoint's ``n``).
        n: ``(K,)`` int64 usable pixels of each keypoint (the first ``n`` columns).
        okf: ``(K, P)`` float32 1 for those columns, else 0.
    """

    px: Tensor
    py: Tensor
    vx: Tensor
    vy: Tensor
    n: Tensor
    okf: Tensor


@dataclass(frozen=True)
class Scorer:
    """What a hypothesis is scored with.

    Attributes:
        A: ``(K, 3, 2P)`` half-plane coefficients (:func:`line_coefficients`).
        B: ``(K, 4, P)`` distance coefficients (:func:`distance_coefficients`), or
            ``None`` without the distance filter.
        rho: ``(K, 1, 1)`` float32 kernel width in pixels, or ``None``.
        chunk: hypotheses scored at a time.
    """

    A: Tensor
    B: Tensor | None
    rho: Tensor | None
    chunk: int

    def __call__(self, hyp: Tensor) -> Tensor:
        """Scores ``(K, H)`` float32 of ``hyp (K, H, 2)``."""
        return score(hyp, self.A, self.chunk, self.B, self.rho)


@dataclass(frozen=True)
class Search:
    """The outcome of the rounds.

    Attributes:
        best_h: ``(K, 2)`` float32 winning hypothesis of each keypoint.
        best_score: ``(K,)`` float32 its score (0: no valid hypothesis).
        n_valid: ``(K,)`` int64 valid hypotheses scored.
        hyps: ``(K, R H, 2)`` float32 every hypothesis of every round.
        scores: ``(K, R H)`` float32 their scores (-1: invalid).
        rounds: ``R``, the rounds run.
    """

    best_h: Tensor
    best_score: Tensor
    n_valid: Tensor
    hyps: Tensor
    scores: Tensor
    rounds: int


def scoring_sample(
    xs: Tensor, ys: Tensor, vx: Tensor, vy: Tensor, okf: Tensor | None, max_pixels: int | None,
    min_fraction: float, generator: torch.Generator,
) -> ScoringSample:
    """``P = min(M, max_pixels)`` voting pixels per keypoint, to draw and score hypotheses on.

    When every pool pixel votes, a systematic sample shared by the keypoints;
    otherwise a shared uniform sample without replacement, large enough for
    ``P`` voting pixels of the sparsest keypoint, of which each keypoint takes
    its first ``P`` voting ones.

    Args:
        xs, ys: ``(M,)`` float32 pool pixel coordinates.
        vx, vy: ``(K, M)`` float32 unit vectors.
        okf: ``(K, M)`` float32 1 where a pixel votes, or ``None`` when all vote.
        max_pixels: ``P``'s bound; ``None``: every pool pixel.
        min_fraction: the smallest share of voting pool pixels of a keypoint
            that is voted (sizes the shared sample).
        generator: the random source.
    """
    k, m = vx.shape
    device = vx.device
    P = m if max_pixels is None else min(m, max_pixels)
    if okf is None:
        cols = systematic(m, P, generator, device) if P < m else torch.arange(m, device=device)
        spx, spy = xs[cols].expand(k, P), ys[cols].expand(k, P)
        svx, svy = vx.index_select(1, cols), vy.index_select(1, cols)
        n_score = torch.full((k,), P, dtype=torch.long, device=device)
        sokf = torch.ones(k, P, device=device)
    else:
        q = min(m, math.ceil(P / max(min_fraction, 1e-9)))
        cand = randperm(m, generator, device)[:q]
        cols_q, n_score = first_valid(okf.index_select(1, cand) > 0, P)
        cols = cand[cols_q]  # (K, P)
        sokf = (torch.arange(P, device=device).unsqueeze(0) < n_score.unsqueeze(1)).to(torch.float32)
        spx, spy = xs[cols], ys[cols]
        svx, svy = torch.gather(vx, 1, cols) * sokf, torch.gather(vy, 1, cols) * sokf
    spx, spy, svx, svy = (t.contiguous() for t in (spx, spy, svx, svy))
    return ScoringSample(spx, spy, svx, svy, n_score, sokf)


def make_scorer(sample: ScoringSample, tan_t: float, rho_px: float | None, chunk_elements: int) -> Scorer:
    """The half-plane tests of ``sample`` (inlier angle ``atan(tan_t)``) and, with a
    kernel width ``rho_px`` in pixels, the distance filter's terms."""
    k, P = sample.px.shape
    A = line_coefficients(sample.px, sample.py, sample.vx, sample.vy, tan_t)
    B = rho = None
    if rho_px is not None:
        rho = torch.full((k, 1, 1), rho_px, device=sample.px.device)
        B = distance_coefficients(sample.px, sample.py, sample.okf)
    return Scorer(A, B, rho, max(1, chunk_elements // max(1, k * P)))


def _draw_pairs(n_pair: Tensor, k: int, h: int, generator: torch.Generator, device: torch.device) -> tuple[Tensor, Tensor]:
    """``(i, j)`` ``(K, H)`` int64 pairs of distinct columns below ``n_pair (K, 1)`` (at least 2)."""
    last = (n_pair - 1).long()
    u = draw_uniform((2, k, h), generator, device)
    i = torch.minimum((u[0] * n_pair).long(), last)
    j = torch.minimum((u[1] * (n_pair - 1)).long(), last - 1)
    return i, j + (j >= i).long()


def _inlier_ratio(sample: ScoringSample, scorer: Scorer, best_h: Tensor, best_score: Tensor) -> Tensor:
    """``(K,)`` float32: the winner's score over the best score possible on the sample."""
    if scorer.B is not None:
        d = torch.bmm(homogeneous(best_h.unsqueeze(1), squared=True), scorer.B).clamp_min_(0.0).sqrt_()
        wmax = kernel(d, scorer.rho).mul_(sample.okf.unsqueeze(1)).sum((1, 2))
        return best_score / wmax.clamp_min(1e-12)
    return best_score / sample.n.clamp_min(1).to(torch.float32)


def _confident(ratio: Tensor, active: Tensor, n_drawn: int, confidence: float) -> bool:
    """The stopping rule on the worst active keypoint: ``1 - (1 - w^2)^n >= confidence``."""
    log_miss = math.log1p(-confidence) if confidence < 1.0 else -math.inf
    ratio = torch.where(active, ratio.clamp(0.0, 1.0), 1.0).to(torch.float64)
    miss = torch.log1p(-(ratio**2).clamp(max=1.0 - 1e-16)) * float(n_drawn)
    return bool((miss <= log_miss).all())


def search_hypotheses(
    sample: ScoringSample,
    scorer: Scorer,
    active: Tensor,
    *,
    n_hypotheses: int,
    max_rounds: int,
    confidence: float,
    parallel_eps: float,
    generator: torch.Generator,
) -> Search:
    """Rounds of ``n_hypotheses`` ray intersections per keypoint, scored, until confident.

    Each round draws new pairs of distinct sample pixels per keypoint. The
    first-drawn hypothesis wins ties between equal scores, on every device.

    Args:
        sample: the scoring sample.
        scorer: what hypotheses are scored with.
        active: ``(K,)`` bool keypoints with enough voting pixels.
        n_hypotheses, max_rounds, confidence, parallel_eps: as in
            :class:`~pvbench.pvnet.voting.VotingConfig`.
        generator: the random source.
    """
    k = sample.px.shape[0]
    device = sample.px.device
    H = n_hypotheses
    n_pair = torch.clamp(sample.n, min=2).to(torch.float32).unsqueeze(1)
    hyps_rounds: list[Tensor] = []
    scores_rounds: list[Tensor] = []
    best_key = torch.full((k,), -math.inf, dtype=torch.float64, device=device)
    best_h = torch.zeros(k, 2, dtype=torch.float32, device=device)
    best_score = torch.zeros(k, dtype=torch.float32, device=device)
    n_valid = torch.zeros(k, dtype=torch.long, device=device)
    rounds = 0
    for r in range(max_rounds):
        rounds = r + 1
        i, j = _draw_pairs(n_pair, k, H, generator, device)
        hyp, hyp_ok = intersections(sample.px, sample.py, sample.vx, sample.vy, i, j, parallel_eps)
        hyp_ok &= active.unsqueeze(1)
        sc = torch.where(hyp_ok, scorer(hyp), -1.0)
        hyps_rounds.append(hyp)
        scores_rounds.append(sc)
        n_valid += hyp_ok.sum(1)
        # the first-drawn hypothesis wins ties, on every device: key = score * 2^24 - draw index
        order = torch.arange(r * H, (r + 1) * H, device=device, dtype=torch.float64)
        rk, ri = (sc.to(torch.float64) * float(1 << 24) - order).max(1)
        better = rk > best_key
        best_key = torch.where(better, rk, best_key)
        best_h = torch.where(better.unsqueeze(1), hyp.gather(1, ri.view(k, 1, 1).expand(k, 1, 2)).squeeze(1), best_h)
        best_score = torch.where(better, sc.gather(1, ri.view(k, 1)).squeeze(1), best_score)
        if rounds >= max_rounds:
            break
        if _confident(_inlier_ratio(sample, scorer, best_h, best_score), active, rounds * H, confidence):
            break
    return Search(best_h, best_score, n_valid, torch.cat(hyps_rounds, 1), torch.cat(scores_rounds, 1), rounds)
