r"""RANSAC keypoint voting for PVNet and its variants, vectorised in torch.

Pure functions of tensors, on the CPU or a CUDA device; the network never votes
inside ``forward``. One call votes all ``K`` keypoints of one object in one
image: :func:`vote_keypoints` ``(mask (H, W), vertex (2K, H, W), conf (K, H, W)
| None) -> KeypointVotes``. The reasons behind each choice, and where pvbench
differs from PVNet's official implementation, are in ``docs/voting.md``.

Conventions
-----------
* Pixel ``(row i, column j)`` sits at ``(x, y) = (j, i)``: integer coordinates
  are pixel centres (OpenCV), as in :mod:`pvbench.pvnet.losses`. Distances
  are in pixels of the input.
* ``vertex`` channels ``(2k, 2k + 1)`` are ``(x, y)`` of the vector of
  keypoint ``k``; vectors need not be unit (they are normalised here); a pixel
  whose vector is zero or not finite does not vote for that keypoint.
* Randomness comes only from the ``torch.Generator`` passed in. Draws are made
  on the generator's device (a CPU generator is the normal case) and moved to
  the data's device, so a seed gives the same samples, hence the same keypoints
  (to float rounding), on the CPU and on a GPU.

The algorithm (PVNet, Peng et al. CVPR 2019)
--------------------------------------------
1. Pool: the mask's pixels (a systematic sample of ``max_refine_pixels`` of
   them beyond that). For each keypoint, the pool pixels whose vector is finite
   and non-zero and that pass the pixel filter (:mod:`pvbench.pvnet.filters`)
   vote; ``KeypointVotes.n_pixels_used`` counts them.
2. Hypotheses (:mod:`pvbench.pvnet.ransac`): each round draws ``n_hypotheses``
   pairs of distinct voting pixels per keypoint from a scoring sample of
   ``max_pixels`` of them (systematic when every pool pixel votes, else uniform
   without replacement) and intersects their rays ``p + s v``; a hypothesis
   counts when the rays are not parallel (``|v_i x v_j| > parallel_eps``) and
   it lies ahead of both pixels (``s, u >= 0``).
3. Scoring, on the same sample: pixel ``p`` votes for hypothesis ``h`` when
   ``cos(h - p, v(p)) > inlier_threshold``, as two half-plane tests linear in
   ``(h_x, h_y, 1)``: one batched matmul per chunk of ``chunk_elements`` tests.
   With the distance filter (``cos-pvnet``) a vote weighs
   ``exp(-((|h - p| - d_min(h)) / rho)^2 / 2)``, ``d_min(h)`` the distance from
   ``h`` to its nearest voting pixel, ``rho = df_sigma_scale * sqrt(n_mask / pi)``.
4. Stopping: after each round, with ``w`` the best inlier ratio of a keypoint
   and ``n`` the hypotheses drawn so far, stop once
   ``1 - (1 - w^2)^n >= confidence`` for every keypoint, or after
   ``max_rounds``. Ties between equal scores go to the first-drawn hypothesis.
5. Refinement (:mod:`pvbench.pvnet.refine`): the point minimising the
   weighted sum of squared perpendicular distances to the rays of the current
   inliers, each weighed by ``|h - p| ** -refine_distance_power`` (2: squared
   angles; 0: PVNet's plain distances), ``refine_iterations - 1`` steps on the scoring sample, then the
   last one on the whole pool. The result is ``mean``.
6. Distribution, for uncertainty-driven PnP: the 2x2 covariance of all scored
   hypotheses around ``mean``, each weighted by its score; hypotheses scoring
   under ``cov_min_score_ratio`` times the best are left out. ``hyp_mean`` is
   the score-weighted mean of the same hypotheses.

Example:
    >>> import torch
    >>> mask = torch.zeros(40, 40, dtype=torch.bool); mask[10:30, 10:30] = True
    >>> ys, xs = torch.meshgrid(torch.arange(40.), torch.arange(40.), indexing="ij")
    >>> kp = torch.tensor([[5.0, 7.0]])
    >>> vertex = torch.stack([kp[0, 0] - xs, kp[0, 1] - ys])   # (2, H, W), K = 1
    >>> votes = vote_keypoints(mask, vertex, None, VotingConfig(), torch.Generator().manual_seed(0))
    >>> [round(v, 3) for v in votes.mean[0].tolist()]
    [5.0, 7.0]
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from pvbench.errors import PvbenchError

from .filters import PIXEL_FILTERS, PixelFilter, get_pixel_filter, register_pixel_filter, threshold_with_floor
from .ransac import ScoringSample, Search, make_scorer, scoring_sample, search_hypotheses, systematic
from .refine import Pool, refine, weighted_cov

__all__ = [
    "KeypointVotes",
    "PIXEL_FILTERS",
    "PixelFilter",
    "VotingConfig",
    "get_pixel_filter",
    "register_pixel_filter",
    "threshold_with_floor",
    "vote_keypoints",
]


@dataclass(frozen=True)
class VotingConfig:
    """Settings of :func:`vote_keypoints`. Distances in pixels.

    Attributes:
        n_hypotheses: hypotheses drawn per keypoint and round (PVNet: 128).
        max_pixels: voting pixels per keypoint sampled to draw and score
            hypotheses; ``None``: all (PVNet). Default 4096: every pixel of a
            mask up to that size, as PVNet; beyond it a sample, which keeps a
            30,000-pixel mask at about 7 ms instead of 50 (``docs/voting.md``).
        max_refine_pixels: most mask pixels in the pool (a systematic sample
            beyond it) that the last refinement step and the inlier counts
            use; ``None``: all (PVNet: 30,000).
        inlier_threshold: cosine above which a pixel votes for a hypothesis
            (PVNet: 0.99, about 8.1 degrees); in (0, 1).
        confidence: RANSAC stopping confidence (PVNet: 0.99); in (0, 1].
        max_rounds: most rounds of ``n_hypotheses`` (PVNet: 20).
        min_pixels: a keypoint with fewer voting pixels gets no estimate
            (PVNet: 5).
        refine_iterations: least-squares steps from the winner, each with the
            inliers of the previous estimate: all but the last on the scoring
            sample, the last on the pool. 1 (default) is PVNet's single step;
            0 keeps the winning hypothesis. More steps amplify the inward bias
            that ray intersections have for keypoints outside the mask.
        refine_distance_power: the least-squares steps weigh each inlier ray by
            ``max(|h - p|, 1 px) ** -power``. 0 is PVNet's sum of squared
            perpendicular distances, which a far pixel's small angular error
            dominates and which is smallest for points pulled towards the
            pixels (keypoints too close to the object, poses too far away);
            2 (default) makes the residuals angles, the error the network
            makes: on synthetic fields with 5 / 10 degrees of noise the median
            error falls from 0.86 / 1.15 px to 0.32 / 0.86, and the depth bias
            of the benchmark's models from +2.4% to +0.9% (docs/voting.md).
        parallel_eps: a pair of rays whose unit vectors' cross product is at
            most this makes no hypothesis.
        cov_min_score_ratio: hypotheses scoring under this fraction of the best
            are left out of the covariance; in [0, 1].
        vc_conf_threshold: ``pvnet-vc``: minimum vector confidence (0.5).
        cos_weight_threshold: ``cos-pvnet``: minimum predicted pixel weight,
            an estimate of ``cos(v_hat, v)`` (0.95, about 18 degrees).
        conf_keep_fraction: ``pvnet-vc`` / ``cos-pvnet``: the filter always
            keeps at least this fraction of a keypoint's pixels, the most
            confident ones (0.25), so that a network whose confidences are
            all under the threshold is filtered, not silenced; 0 turns the
            floor off (the threshold alone), 1 keeps every pixel.
        df_sigma_scale: ``cos-pvnet``: width of the distance filter's kernel in
            units of the mask's equivalent-disc radius ``sqrt(n / pi)`` (0.5).
        chunk_elements: scoring runs on chunks of hypotheses of at most this
            many ``(keypoint, hypothesis, pixel)`` tests, which bounds memory
            and keeps the chunk in cache.
    """

    n_hypotheses: int = 128
    max_pixels: int | None = 4096
    max_refine_pixels: int | None = 30000
    inlier_threshold: float = 0.99
    confidence: float = 0.99
    max_rounds: int = 20
    min_pixels: int = 5
    refine_iterations: int = 1
    refine_distance_power: float = 2.0
    parallel_eps: float = 1e-6
    cov_min_score_ratio: float = 0.5
    vc_conf_threshold: float = 0.5
    cos_weight_threshold: float = 0.95
    conf_keep_fraction: float = 0.25
    df_sigma_scale: float = 0.5
    chunk_elements: int = 1 << 17

    def __post_init__(self) -> None:
        def positive_int(name: str, allow_none: bool = False, minimum: int = 1) -> None:
            value = getattr(self, name)
            if value is None and allow_none:
                return
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise PvbenchError(f"voting config '{name}' must be an integer >= {minimum}, got {value!r}")

        positive_int("n_hypotheses")
        positive_int("max_pixels", allow_none=True, minimum=2)
        positive_int("max_refine_pixels", allow_none=True, minimum=2)
        positive_int("max_rounds")
        positive_int("min_pixels", minimum=2)
        positive_int("refine_iterations", minimum=0)
        positive_int("chunk_elements")
        if self.n_hypotheses * self.max_rounds >= 1 << 24:
            raise PvbenchError("voting config: n_hypotheses * max_rounds must be below 2**24")
        if not 0.0 < self.inlier_threshold < 1.0:
            raise PvbenchError(f"voting config 'inlier_threshold' must be in (0, 1), got {self.inlier_threshold!r}")
        if not 0.0 < self.confidence <= 1.0:
            raise PvbenchError(f"voting config 'confidence' must be in (0, 1], got {self.confidence!r}")
        if not 0.0 <= self.cov_min_score_ratio <= 1.0:
            raise PvbenchError(
                f"voting config 'cov_min_score_ratio' must be in [0, 1], got {self.cov_min_score_ratio!r}"
            )
        if not (math.isfinite(self.parallel_eps) and self.parallel_eps >= 0):
            raise PvbenchError(f"voting config 'parallel_eps' must be >= 0, got {self.parallel_eps!r}")
        if not (isinstance(self.refine_distance_power, (int, float)) and math.isfinite(self.refine_distance_power)
                and 0.0 <= self.refine_distance_power <= 4.0):
            raise PvbenchError(f"voting config 'refine_distance_power' must be in [0, 4], got {self.refine_distance_power!r}")
        if not (math.isfinite(self.df_sigma_scale) and self.df_sigma_scale > 0):
            raise PvbenchError(f"voting config 'df_sigma_scale' must be positive, got {self.df_sigma_scale!r}")
        if not (isinstance(self.conf_keep_fraction, (int, float)) and 0.0 <= self.conf_keep_fraction <= 1.0):
            raise PvbenchError(
                f"voting config 'conf_keep_fraction' must be in [0, 1], got {self.conf_keep_fraction!r}"
            )
        for name in ("vc_conf_threshold", "cos_weight_threshold"):
            if not math.isfinite(getattr(self, name)):
                raise PvbenchError(f"voting config '{name}' must be finite, got {getattr(self, name)!r}")

    @classmethod
    def from_kwargs(cls, cfg: dict) -> "VotingConfig":
        """Build from a dict, naming unknown keys in the error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise PvbenchError(f"unknown voting config {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**cfg)


@dataclass(frozen=True)
class KeypointVotes:
    """Voting result for the ``K`` keypoints of one object in one image.

    Tensors live on the input's device. Keypoints without an estimate have
    ``valid`` False, NaN ``mean`` / ``cov`` / ``hyp_mean`` and a ``reasons``
    entry; they must not be used as predictions.

    Attributes:
        mean: ``(K, 2)`` float64 refined keypoints ``(x, y)`` in pixels (the
            ``mu_k`` of uncertainty-driven PnP).
        cov: ``(K, 2, 2)`` float64 count-weighted covariance of the hypotheses
            around ``mean``, px^2 (may be singular, e.g. 0 on a perfect field).
        hyp_mean: ``(K, 2)`` float64 count-weighted mean of the same hypotheses.
        valid: ``(K,)`` bool.
        inlier_counts: ``(K,)`` int64 pool pixels that vote for the estimate
            the last least-squares step started from (whose inliers it used;
            for ``refine_iterations = 0``: the winner's).
        inlier_ratio: ``(K,)`` float64 ``inlier_counts / n_pixels_used``.
        n_pixels_used: ``(K,)`` int64 pool pixels that take part in keypoint
            ``k``'s voting (after the NaN check and the variant's filter).
        n_hypotheses: ``(K,)`` int64 valid hypotheses scored.
        n_pixels_mask: pixels in the mask.
        n_rounds: RANSAC rounds run.
        reasons: per keypoint, ``""`` when valid, else why not.
    """

    mean: Tensor
    cov: Tensor
    hyp_mean: Tensor
    valid: Tensor
    inlier_counts: Tensor
    inlier_ratio: Tensor
    n_pixels_used: Tensor
    n_hypotheses: Tensor
    n_pixels_mask: int
    n_rounds: int
    reasons: tuple[str, ...]

    @property
    def num_keypoints(self) -> int:
        return int(self.mean.shape[0])

    @property
    def reason(self) -> str:
        """The distinct reasons of the invalid keypoints, joined; ``""`` if none."""
        seen: dict[str, list[int]] = {}
        for k, r in enumerate(self.reasons):
            if r:
                seen.setdefault(r, []).append(k)
        return "; ".join(f"keypoint{'s' if len(ks) > 1 else ''} {','.join(map(str, ks))}: {r}" for r, ks in seen.items())


# --------------------------------------------------------------------------- the pool


@dataclass(frozen=True)
class _VotingPool:
    """The pool pixels (step 1) of one object, ``M`` of them.

    Attributes:
        xs, ys: ``(M,)`` float32 pixel coordinates relative to ``origin``.
        V: ``(K, 3, M)`` float32; rows 0-1 the unit vectors (zero where a pixel
            does not vote for that keypoint), row 2 scratch space.
        okf: ``(K, M)`` float32 1 where the pixel votes, or ``None`` when all vote.
        n_used: ``(K,)`` int64 voting pixels per keypoint.
        origin: ``(2,)`` float64 the image centre ``(x, y)`` in pixels.
    """

    xs: Tensor
    ys: Tensor
    V: Tensor
    okf: Tensor | None
    n_used: Tensor
    origin: Tensor

    @property
    def vx(self) -> Tensor:
        return self.V[:, 0]

    @property
    def vy(self) -> Tensor:
        return self.V[:, 1]

    @property
    def size(self) -> int:
        return int(self.V.shape[2])


def _check_inputs(mask: Tensor, vertex: Tensor, conf: Tensor | None) -> int:
    """``K``, after checking ``mask (H, W)``, ``vertex (2K, H, W)`` and ``conf (K, H, W)``."""
    if mask.ndim != 2:
        raise PvbenchError(f"mask must be (H, W), got shape {tuple(mask.shape)}")
    if vertex.ndim != 3 or vertex.shape[0] % 2 or vertex.shape[1:] != mask.shape:
        raise PvbenchError(
            f"vertex must be (2K, H, W) with (H, W) = {tuple(mask.shape)}, got shape {tuple(vertex.shape)}"
        )
    k = vertex.shape[0] // 2
    if k == 0:
        raise PvbenchError("vertex has no channels (K = 0)")
    if conf is not None and tuple(conf.shape) != (k, *mask.shape):
        raise PvbenchError(f"conf must be (K, H, W) = {(k, *mask.shape)}, got shape {tuple(conf.shape)}")
    return k


def _voting_mask(vx: Tensor, vy: Tensor, nsq: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """Zero the non-finite vectors ``(K, M)``; ``okf`` marks the finite, non-zero ones (``None``: all)."""
    okf: Tensor | None = None
    lo, hi = (float(v) for v in torch.aminmax(nsq))  # one pass: NaN propagates into hi
    if not (math.isfinite(hi) and math.isfinite(lo)):
        okf = torch.isfinite(nsq).to(torch.float32)
        vx, vy = torch.nan_to_num(vx, 0.0, 0.0, 0.0), torch.nan_to_num(vy, 0.0, 0.0, 0.0)
        nsq = torch.nan_to_num(nsq, 0.0, 0.0, 0.0)
        lo = float(nsq.amin())
    if lo <= 1e-30:
        nz = (nsq > 1e-30).to(torch.float32)
        okf = nz if okf is None else okf.mul_(nz)
    return vx, vy, nsq, okf


def _voting_pool(
    mask: Tensor, vertex: Tensor, conf: Tensor | None, flt: PixelFilter, config: VotingConfig,
    generator: torch.Generator, idx: Tensor,
) -> _VotingPool:
    """Step 1: the pool of the mask pixels ``idx`` (raster indices), their unit vectors and the filter."""
    k = vertex.shape[0] // 2
    device = vertex.device
    n_mask = int(idx.numel())
    m = n_mask if config.max_refine_pixels is None else min(n_mask, config.max_refine_pixels)
    if m < n_mask:
        idx = idx[systematic(n_mask, m, generator, device)]
    vec = vertex.reshape(2 * k, -1).index_select(1, idx).to(torch.float32).view(k, 2, m)
    vx, vy = vec[:, 0], vec[:, 1]
    nsq = vx * vx
    nsq.addcmul_(vy, vy)
    vx, vy, nsq, okf = _voting_mask(vx, vy, nsq)
    keep = flt.select(conf.reshape(k, -1).index_select(1, idx).to(torch.float32) if flt.needs_conf else None, config)
    if keep is not None:
        kf = keep.to(torch.float32)
        okf = kf if okf is None else okf.mul_(kf)
    V = vx.new_empty(k, 3, m)
    inv = nsq.add_(1e-30).rsqrt_()
    if okf is not None:
        inv.mul_(okf)
        n_used = okf.sum(1).round().to(torch.long)
    else:
        n_used = torch.full((k,), m, dtype=torch.long, device=device)
    torch.mul(vx, inv, out=V[:, 0])
    torch.mul(vy, inv, out=V[:, 1])
    # pixel coordinates relative to the image centre (integers, exact in float32)
    height, width = mask.shape
    ox, oy = width // 2, height // 2
    fidx = idx.to(torch.float64)
    yy = torch.floor(fidx / width)
    xs = fidx.sub_(yy * width).sub_(ox).to(torch.float32)
    ys = yy.sub_(oy).to(torch.float32)
    origin = torch.tensor([float(ox), float(oy)], dtype=torch.float64, device=device)
    return _VotingPool(xs, ys, V, okf, n_used, origin)


def _too_few_pixels(n_used: list[int], flt: PixelFilter, config: VotingConfig) -> list[str]:
    """Per keypoint, why it has too few voting pixels, or ``""``."""
    reasons = [""] * len(n_used)
    for kk, n in enumerate(n_used):
        if n < config.min_pixels:
            what = "after the NaN/zero-vector check" if not flt.needs_conf else f"after the '{flt.name}' filter"
            reasons[kk] = f"{n} voting pixels {what} (< min_pixels {config.min_pixels})"
    return reasons


# --------------------------------------------------------------------------- the result


def _invalid_votes(
    k: int, device: torch.device, n_mask: int, reasons: list[str], n_used: Tensor | None = None, rounds: int = 0
) -> KeypointVotes:
    nan2 = torch.full((k, 2), torch.nan, dtype=torch.float64, device=device)
    zeros = torch.zeros(k, dtype=torch.long, device=device)
    return KeypointVotes(
        mean=nan2,
        cov=torch.full((k, 2, 2), torch.nan, dtype=torch.float64, device=device),
        hyp_mean=nan2.clone(),
        valid=torch.zeros(k, dtype=torch.bool, device=device),
        inlier_counts=zeros,
        inlier_ratio=torch.zeros(k, dtype=torch.float64, device=device),
        n_pixels_used=zeros.clone() if n_used is None else n_used,
        n_hypotheses=zeros.clone(),
        n_pixels_mask=n_mask,
        n_rounds=rounds,
        reasons=tuple(reasons),
    )


def _refined_mean(
    pool: _VotingPool, sample: ScoringSample, search: Search, rho: Tensor | None, tan_t: float, config: VotingConfig
) -> tuple[Tensor, Tensor]:
    """Step 5: ``(K, 2)`` float64 refined keypoints (centre-relative) and ``(K,)`` int64 inlier counts."""
    k, P = sample.px.shape
    h0 = search.best_h.to(torch.float64)
    if config.refine_iterations > 1:
        Vs = sample.vx.new_empty(k, 3, P)
        Vs[:, 0], Vs[:, 1] = sample.vx, sample.vy
        on_sample = Pool(sample.px, sample.py, Vs, None if pool.okf is None else sample.okf)
        h0, _ = refine(h0, on_sample, tan_t, config.refine_iterations - 1, rho, config.refine_distance_power)
    return refine(h0, Pool(pool.xs, pool.ys, pool.V, pool.okf), tan_t, min(config.refine_iterations, 1), rho,
                  config.refine_distance_power)


def _found_votes(
    pool: _VotingPool, sample: ScoringSample, search: Search, rho: Tensor | None, found: Tensor,
    reasons: list[str], tan_t: float, config: VotingConfig, n_mask: int,
) -> KeypointVotes:
    """Steps 5-6 and the result: keypoints in image pixels, NaN where not ``found``."""
    mean_c, counts = _refined_mean(pool, sample, search, rho, tan_t, config)
    cov, hyp_mean_c = weighted_cov(search.hyps, search.scores, mean_c, config.cov_min_score_ratio)
    origin = pool.origin
    n_used = pool.n_used
    fm = found.unsqueeze(1)
    return KeypointVotes(
        mean=torch.where(fm, mean_c + origin, torch.nan),
        cov=torch.where(fm.unsqueeze(2), cov, torch.nan),
        hyp_mean=torch.where(fm, hyp_mean_c + origin, torch.nan),
        valid=found,
        inlier_counts=torch.where(found, counts, 0),
        inlier_ratio=torch.where(found, counts.to(torch.float64) / n_used.clamp_min(1).to(torch.float64), 0.0),
        n_pixels_used=n_used,
        n_hypotheses=search.n_valid,
        n_pixels_mask=n_mask,
        n_rounds=search.rounds,
        reasons=tuple(reasons),
    )


# --------------------------------------------------------------------------- voting


@torch.no_grad()
def vote_keypoints(
    mask: Tensor,
    vertex: Tensor,
    conf: Tensor | None,
    config: VotingConfig,
    generator: torch.Generator,
    *,
    variant: str | PixelFilter = "pvnet",
) -> KeypointVotes:
    """RANSAC-vote the ``K`` keypoints of one object (module docstring).

    Args:
        mask: ``(H, W)`` object pixels (bool; any dtype: non-zero is object).
        vertex: ``(2K, H, W)`` vectors; channels ``(2k, 2k+1)`` = ``(x, y)``.
        conf: ``(K, H, W)`` per-keypoint confidence / pixel weight, or ``None``
            (required by the filters that read it, ignored by the others).
        config: :class:`VotingConfig`.
        generator: the only source of randomness (a CPU generator gives the same
            draws for data on any device).
        variant: a variant name (it votes with its entry's pixel filter), a
            filter name in :data:`PIXEL_FILTERS`, or a :class:`PixelFilter`.

    Returns:
        :class:`KeypointVotes` on ``vertex``'s device.

    Raises:
        PvbenchError: on wrong shapes, an unknown variant, or a filter that
            needs ``conf`` without it.
    """
    flt = get_pixel_filter(variant)
    k = _check_inputs(mask, vertex, conf)
    if flt.needs_conf and conf is None:
        raise PvbenchError(f"variant '{flt.name}' filters pixels by 'conf', but no conf was given")
    device = vertex.device
    flat = mask.reshape(-1).to(device)
    idx = (flat if flat.dtype == torch.bool else flat != 0).nonzero().squeeze(1)
    n_mask = int(idx.numel())
    if n_mask < config.min_pixels:
        why = "empty mask" if n_mask == 0 else f"mask has {n_mask} pixel(s) (< min_pixels {config.min_pixels})"
        return _invalid_votes(k, device, n_mask, [why] * k)
    pool = _voting_pool(mask, vertex, conf, flt, config, generator, idx)
    n_used = pool.n_used.tolist()
    reasons = _too_few_pixels(n_used, flt, config)
    if all(reasons):
        return _invalid_votes(k, device, n_mask, reasons, pool.n_used)
    active = torch.tensor([not r for r in reasons], device=device)

    min_fraction = min(n / pool.size for n, r in zip(n_used, reasons) if not r)
    sample = scoring_sample(pool.xs, pool.ys, pool.vx, pool.vy, pool.okf, config.max_pixels, min_fraction, generator)
    tan_t = math.tan(math.acos(config.inlier_threshold))
    rho_px = config.df_sigma_scale * math.sqrt(n_mask / math.pi) if flt.distance_filter else None
    scorer = make_scorer(sample, tan_t, rho_px, config.chunk_elements)
    search = search_hypotheses(
        sample, scorer, active, n_hypotheses=config.n_hypotheses, max_rounds=config.max_rounds,
        confidence=config.confidence, parallel_eps=config.parallel_eps, generator=generator,
    )
    found = active & (search.best_score > 0)
    for kk, f in enumerate(found.tolist()):
        if not f and not reasons[kk]:
            reasons[kk] = "no valid hypothesis (sampled rays parallel or diverging)"
    if not bool(found.any()):
        return _invalid_votes(k, device, n_mask, reasons, pool.n_used, search.rounds)
    return _found_votes(pool, sample, search, scorer.rho, found, reasons, tan_t, config, n_mask)
