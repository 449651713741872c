r"""RANSAC keypoint voting for PVNet and its variants, vectorised in torch.

Pure functions of tensors, on the CPU or a CUDA device; the network never votes
inside ``forward``. One call votes all ``K`` keypoints of one object in one
image: :func:`vote_keypoints` ``(mask (H, W), vertex (2K, H, W), conf (K, H, W)
| None) -> KeypointVotes``.

Conventions
-----------
* Pixel ``(row i, column j)`` sits at ``(x, y) = (j, i)``: integer coordinates
  are pixel centres (OpenCV), as in :mod:`pvbench.pvnet.losses`.
* ``vertex`` channels ``(2k, 2k + 1)`` are ``(x, y)`` of the vector of
  keypoint ``k``; vectors need not be unit (they are normalised here); a pixel
  whose vector is zero or not finite does not vote for that keypoint.
* Randomness comes only from the ``torch.Generator`` passed in. Draws are made
  on the generator's device (a CPU generator is the normal case) and moved to
  the data's device, so a seed gives the same samples, hence the same keypoints
  (to float rounding), on the CPU and on a GPU.

The algorithm (PVNet, Peng et al. CVPR 2019, as both papers use it)
--------------------------------------------------------------------
1. Pool: the mask's pixels (if there are more than ``max_refine_pixels``, a
   systematic sample of that many: every ``n / max_refine_pixels``-th pixel in
   raster order from a random start). For each keypoint, the pool pixels whose
   vector is finite and non-zero and that pass the variant's pixel filter
   (below) *vote*; ``KeypointVotes.n_pixels_used`` counts them.
2. Hypotheses: each round draws ``n_hypotheses`` pairs of distinct voting pixels
   per keypoint from a random sample of ``max_pixels`` of them (systematic:
   every ``m / max_pixels``-th pool pixel from a random start, so spread
   evenly over the object; when the filter leaves a keypoint only some
   pixels, a uniform sample without replacement of those), and intersects
   their rays ``p + s v``. A hypothesis
   counts only when the rays are not parallel (``|v_i x v_j| > parallel_eps``
   for unit vectors) and it lies ahead of both pixels (``s, u >= 0``).
3. Scoring, on the same sample: pixel ``p`` votes for hypothesis ``h`` when
   ``cos(h - p, v(p)) > inlier_threshold``, evaluated without square roots as
   ``tan(theta) (d . v) > |d x v|``, ``d = h - p``: two half-plane tests linear
   in ``(h_x, h_y, 1)``, so all ``K x H x P`` tests of a round are one batched
   matmul (``bmm``) and a count (in chunks of ``chunk_elements``).
4. Stopping: after each round, with ``w`` the best inlier ratio of a keypoint
   and ``n`` the hypotheses drawn so far, stop once
   ``1 - (1 - w^2)^n >= confidence`` for every keypoint, or after
   ``max_rounds``. Ties between equal counts go to the first-drawn hypothesis
   on every device.
5. Refinement: the point minimising the sum of squared perpendicular distances
   to the rays of the current inliers (a 2x2 solve per keypoint), recomputing
   the inliers each time: ``refine_iterations - 1`` steps on the scoring sample
   (cheap), then the last one on the whole pool. The result is ``mean``.
6. Distribution, for uncertainty-driven PnP: the 2x2 covariance of all scored
   hypotheses (all rounds) around ``mean``, each weighted by its inlier count;
   hypotheses scoring under ``cov_min_score_ratio`` times the best are left
   out. ``hyp_mean`` is the count-weighted mean of the same hypotheses.

Where pvbench differs from the official implementation, and why
-----------------------------------------------------------------
* Rounds: the official implementation draws its hypotheses once and re-scores
  the same ones every round (as the issue that specified this module notes);
  pvbench draws new hypotheses each round, so a further round explores new
  intersections and the stopping rule, which assumes independent draws, means
  what it says. On ordinary inputs both stop after the first round.
* Scoring sample: the official voting scores against every object pixel (up to
  30,000); pvbench scores against ``max_pixels`` (default 1024) sampled ones.
  Choosing the winner needs only an estimate of each hypothesis' inlier ratio;
  the accuracy comes from the least squares, which uses the whole pool.
* Refinement: PVNet solves the least squares once, on the winner's inliers.
  pvbench iterates (default 2: one step on the sample, one on the pool),
  because one step inherits the winner's error through the inlier set: on noisy
  fields (3 degrees, 20 % outliers) a single step on all pixels lands up to
  0.6 px from the exhaustive reference, two steps within about 0.1 px
  (``pvbench bench vote``). ``refine_iterations=1`` is PVNet's single step.
* The covariance is centred on the refined keypoint (the mean the PnP uses), as
  in PVNet's ``estimate_voting_distribution_with_mean``. Hypotheses scoring
  under half of the best (``cov_min_score_ratio`` 0.5) are left out: with
  outlier pixels, intersections with an outlier ray land far away with small
  but non-zero counts and would dominate a count-weighted second moment. (PVNet
  keeps the top-k hypotheses by count for the same reason; a ratio does not
  depend on how many hypotheses were drawn.) On a perfect field every
  hypothesis is the keypoint and the covariance is 0; PnP adds a floor.

Variant pixel filters (:data:`PIXEL_FILTERS`, by variant name)
---------------------------------------------------------------
* ``pvnet``: no filter; every pixel of the mask votes.
* ``pvnet-vc`` (spherical-robot paper, sec. III.A): "Filter out the pixels
  whose vector confidence score is lower than the set threshold, and keep the
  pixels whose vector confidence score is greater than or equal to the set
  threshold", before drawing hypotheses. Per keypoint: pixel ``p`` takes part in
  keypoint ``k``'s voting iff ``conf[k, p] >= vc_conf_threshold``. The paper
  gives no value; the default 0.5 is where its label
  ``I_e = (2/pi) arctan(1/(u_d dis))`` (sec. III.C eq. 4-6) equals 0.5, i.e.
  ``u_d * dis = 1`` (``dis`` = 1 px at pvbench's ``u_d = 1``), see
  :mod:`pvbench.pvnet.losses`. Where fewer than ``conf_keep_fraction``
  (0.25) of a keypoint's pixels pass, the most confident quarter votes
  instead (:func:`threshold_with_floor`): with a fixed threshold, a network
  whose confidences are all low would find no keypoint at all.
* ``cos-pvnet`` (CoS-PVNet paper): (a) pixel selection by the predicted pixel
  weight (sec. 3.2: the weight ``I_e`` estimates ``cos(v_hat, v)`` and "the
  pixels to be voted on are selected based on the predicted pixel-weight
  values"): pixel ``p`` votes for keypoint ``k`` iff
  ``conf[k, p] >= cos_weight_threshold`` (default 0.95, about 18 degrees; the
  paper gives no value: a vector predicted to be more than twice the inlier
  angle (8.1 degrees at cos 0.99) off cannot help), with the same floor of
  ``conf_keep_fraction`` as ``pvnet-vc``. (b) Distance-filtered
  voting (sec. 3.3, last paragraph, which adopts ASPP-DF-PVNet: "when pixels
  are far from the key point assumption, the small angle between two
  directional vectors may cause significant voting bias"; sec. 3.6 step 7:
  "uses the Gaussian kernel function to balance the importance of different
  votes"). The paper gives no formula; pvbench's decision: a vote of pixel
  ``p`` for hypothesis ``h`` weighs
  ``w = exp(-((|h - p| - d_min(h)) / rho)^2 / 2)``, where ``d_min(h)`` is the
  distance from ``h`` to its nearest voting pixel and
  ``rho = df_sigma_scale * sqrt(n_pixels / pi)`` (the radius of a disc of the
  mask's area, so the filter is scale-free). The same weights enter the least
  squares refinement and the covariance. Measuring distance *beyond the
  nearest pixel* keeps the filter from favouring hypotheses inside the mask
  over a true keypoint outside it (an absolute kernel would: every pixel is far
  from an outside keypoint); for an inside keypoint it is the plain Gaussian of
  the distance. Default ``df_sigma_scale`` 0.5: on synthetic fields with
  independent per-pixel angular noise it halves the keypoint error of plain
  voting (1.0 removes about a third, 2.0 little); with spatially correlated
  errors of a real network a wider kernel may be better.
* ``pvnet`` and ``pvnet-vc`` weigh every vote 1.

New filters register with :func:`register_pixel_filter`.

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
from collections.abc import Callable
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from pvbench.errors import PvbenchError

__all__ = [
    "KeypointVotes",
    "PIXEL_FILTERS",
    "PixelFilter",
    "VotingConfig",
    "get_pixel_filter",
    "register_pixel_filter",
    "vote_keypoints",
]


@dataclass(frozen=True)
class VotingConfig:
    """Settings of :func:`vote_keypoints`. Distances in pixels.

    Attributes:
        n_hypotheses: hypotheses drawn per keypoint and round (PVNet: 128).
        max_pixels: voting pixels per keypoint sampled to draw and score
            hypotheses; ``None``: all. Default 1024: the winner only needs an
            estimate of the inlier ratios.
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
            sample, the last on the pool. 1 is PVNet's single step; 0 keeps
            the winning hypothesis.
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
    max_pixels: int | None = 1024
    max_refine_pixels: int | None = 30000
    inlier_threshold: float = 0.99
    confidence: float = 0.99
    max_rounds: int = 20
    min_pixels: int = 5
    refine_iterations: int = 2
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


# --------------------------------------------------------------------------- filters

SelectFn = Callable[[Tensor | None, VotingConfig], Tensor | None]


@dataclass(frozen=True)
class PixelFilter:
    """A variant's pixel selection and vote weighting.

    Attributes:
        name: the variant name it is registered under.
        select: ``(conf (K, M) | None, config) -> keep (K, M) bool | None``:
            which pool pixels vote for each keypoint (``None``: all).
        needs_conf: whether ``select`` reads ``conf``.
        distance_filter: whether votes are weighted by the distance kernel of
            ``cos-pvnet`` (module docstring).
        description: one line, with the paper section.
    """

    name: str
    select: SelectFn
    needs_conf: bool
    distance_filter: bool
    description: str


PIXEL_FILTERS: dict[str, PixelFilter] = {}


def register_pixel_filter(
    name: str, *, needs_conf: bool, distance_filter: bool = False
) -> Callable[[SelectFn], SelectFn]:
    """Decorator registering a selection function as the pixel filter of variant ``name``.

    Raises:
        PvbenchError: if ``name`` is already registered.
    """

    def decorate(fn: SelectFn) -> SelectFn:
        if name in PIXEL_FILTERS:
            raise PvbenchError(f"pixel filter '{name}' is already registered")
        doc = (fn.__doc__ or "").strip().splitlines()
        PIXEL_FILTERS[name] = PixelFilter(name, fn, needs_conf, distance_filter, doc[0] if doc else "")
        return fn

    return decorate


def get_pixel_filter(name: str | PixelFilter) -> PixelFilter:
    """The filter registered for a variant name (a :class:`PixelFilter` passes through)."""
    if isinstance(name, PixelFilter):
        return name
    try:
        return PIXEL_FILTERS[name]
    except KeyError:
        raise PvbenchError(
            f"no pixel filter for variant '{name}'; known: {', '.join(sorted(PIXEL_FILTERS))}"
        ) from None


@register_pixel_filter("pvnet", needs_conf=False)
def _select_all(conf: Tensor | None, config: VotingConfig) -> Tensor | None:
    """PVNet: every object pixel votes."""
    return None


def threshold_with_floor(conf: Tensor, threshold: float, keep_fraction: float) -> Tensor:
    """``conf (K, M) >= threshold``, lowered per keypoint so that at least
    ``ceil(keep_fraction * M)`` pixels (the most confident) are kept.

    The papers filter by "a set threshold" whose value they do not give; a
    fixed threshold silences a keypoint whose predicted confidences all lie
    below it (a weakly trained network), so the floor keeps the best fraction.
    """
    keep = conf >= threshold
    m = conf.shape[1]
    n_floor = min(m, math.ceil(keep_fraction * m)) if keep_fraction > 0 else 0
    if n_floor == 0:
        return keep
    short = keep.sum(dim=1) < n_floor
    if bool(short.any()):
        kth = torch.topk(conf[short], n_floor, dim=1).values[:, -1:]
        keep[short] = conf[short] >= kth
    return keep


@register_pixel_filter("pvnet-vc", needs_conf=True)
def _select_confident(conf: Tensor | None, config: VotingConfig) -> Tensor | None:
    """PVNet-VC (spherical-robot paper III.A): keep pixels with conf >= vc_conf_threshold (with a floor)."""
    assert conf is not None
    return threshold_with_floor(conf, config.vc_conf_threshold, config.conf_keep_fraction)


@register_pixel_filter("cos-pvnet", needs_conf=True, distance_filter=True)
def _select_weighted(conf: Tensor | None, config: VotingConfig) -> Tensor | None:
    """CoS-PVNet (3.2 selection, 3.3 distance filter): keep weight >= cos_weight_threshold (with a floor)."""
    assert conf is not None
    return threshold_with_floor(conf, config.cos_weight_threshold, config.conf_keep_fraction)


# --------------------------------------------------------------------------- helpers

def _draw_uniform(shape: tuple[int, ...], generator: torch.Generator, device: torch.device) -> Tensor:
    """``U[0, 1)`` floats drawn on the generator's device, moved to ``device``."""
    return torch.rand(shape, generator=generator, device=generator.device).to(device)


def _randperm(n: int, generator: torch.Generator, device: torch.device) -> Tensor:
    """A random permutation of ``0..n-1`` (int64) drawn on the generator's device, moved to ``device``."""
    return torch.randperm(n, generator=generator, device=generator.device).to(device)


def _systematic(n: int, m: int, generator: torch.Generator, device: torch.device) -> Tensor:
    """``m`` of ``0..n-1`` (``m <= n``), increasing: every ``n / m``-th from a random start.

    Each index is drawn with probability ``m / n``; the sample is spread evenly
    over the (raster-ordered) pixels.
    """
    step = n / m
    start = float(_draw_uniform((1,), generator, device)[0]) * step
    pos = torch.arange(m, device=device, dtype=torch.float64).mul_(step).add_(start)
    return pos.to(torch.long).clamp_(max=n - 1)


def _first_valid(valid: Tensor, count: int) -> tuple[Tensor, Tensor]:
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


def _line_coefficients(px: Tensor, py: Tensor, vx: Tensor, vy: Tensor, tan_t: float) -> Tensor:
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


def _distance_coefficients(px: Tensor, py: Tensor, okf: Tensor) -> Tensor:
    """``(K, 4, P)`` with ``(hx, hy, 1, |h|^2) @ B = |h - p|^2`` (~1e30 where ``okf`` is 0)."""
    pp = px * px + py * py + (1.0 - okf) * 1e30
    return torch.stack([-2.0 * px, -2.0 * py, pp, torch.ones_like(pp)], 1)


def _homogeneous(h: Tensor, squared: bool = False) -> Tensor:
    """``(..., 2)`` -> ``(..., 3)`` ``(x, y, 1)``, or ``(..., 4)`` ``(x, y, 1, x^2 + y^2)``."""
    parts = [h, torch.ones_like(h[..., :1])]
    if squared:
        parts.append((h * h).sum(-1, keepdim=True))
    return torch.cat(parts, -1)


def _kernel(d: Tensor, rho: Tensor | float) -> Tensor:
    """Distance-filter weights from distances ``d (..., P)``, in place.

    ``exp(-((d - d_min) / rho)^2 / 2)``, ``d_min`` over the last dim.
    """
    d_min = d.amin(-1, keepdim=True)
    return d.sub_(d_min).div_(rho).square_().mul_(-0.5).exp_()


def _score(hyp: Tensor, A: Tensor, chunk: int, B: Tensor | None, rho: Tensor | None) -> Tensor:
    """Scores ``(K, H)`` float32 of hypotheses ``hyp (K, H, 2)`` against ``A (K, 3, 2P)``.

    Unweighted: inlier counts. With the distance filter (``B``, ``rho``): the
    sum of the kernel weights of the inliers.
    """
    p = A.shape[2] // 2
    h = hyp.shape[1]
    ht = _homogeneous(hyp, squared=B is not None)
    out = []
    for s in range(0, h, chunk):
        hc = ht[:, s : s + chunk]
        lin = torch.bmm(hc[..., :3], A)
        inl = torch.minimum(lin[..., :p], lin[..., p:]).gt_(0.0)
        if B is not None:
            inl.mul_(_kernel(torch.bmm(hc, B).clamp_min_(0.0).sqrt_(), rho))
        out.append(inl.sum(-1))
    return out[0] if len(out) == 1 else torch.cat(out, 1)


def _intersections(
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


class _Pool:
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


def _refine(h: Tensor, pool: _Pool, tan_t: float, iterations: int, rho: Tensor | None) -> tuple[Tensor, Tensor]:
    """Least-squares refinement of ``h (K, 2)`` float64 over the rays of ``pool``.

    Each iteration takes the inliers of the current estimate (weights 1, or the
    distance-filter kernel) and the step ``delta`` minimising
    ``sum_p w_p (n_p . (h + delta - p))^2``, ``n_p = (vy, -vx)`` the unit normal
    of ray ``p``: ``N delta = b``, ``N = sum w n n^T``, ``b = -sum w n c_p`` with
    the residual ``c_p = (h - p) x v_p = n_p . (h - p)``. Working from the
    residuals at the current estimate keeps float32 sums free of cancellation.
    Keeps the previous estimate where ``N`` is degenerate (fewer than 2
    inliers, or all inlier rays parallel). ``iterations = 0`` only counts.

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
        d = torch.hypot(dx, dy) if (rho is not None and iterations > 0) else None
        cross = torch.mul(dx, vy, out=pool.V[:, 2])
        cross.addcmul_(dy, vx, value=-1.0)  # (h - p) x v
        dot = dx.mul_(vx).addcmul_(dy, vy)  # (h - p) . v
        w = dot.mul_(tan_t).sub_(cross.abs()).gt_(0.0)  # (K, M) 0/1: cos > threshold
        count = w.sum(1)
        if iterations == 0:
            break
        if d is not None:
            if pool.okf is not None:
                d.add_((1.0 - pool.okf) * 1e30)
            w.mul_(_kernel(d, rho.view(-1, 1)))
        torch.mul(w, vx, out=Wb[:, 0])
        torch.mul(w, vy, out=Wb[:, 1])
        S = torch.bmm(Wb, pool.V.transpose(1, 2)).to(torch.float64)  # (K, 2, 3): sum w v_i (vx, vy, c)_j
        nxx, nxy, nyy = S[:, 1, 1], -S[:, 0, 1], S[:, 0, 0]
        bx, by = -S[:, 1, 2], S[:, 0, 2]
        det = nxx * nyy - nxy * nxy
        good = (count >= 2) & (det > 1e-10 * (nxx + nyy) ** 2) & torch.isfinite(det)
        safe = torch.where(good, det, torch.ones_like(det))
        delta = torch.stack([(nyy * bx - nxy * by) / safe, (nxx * by - nxy * bx) / safe], 1)
        h = torch.where(good.unsqueeze(1), h + delta, h)
    return h, count.round().to(torch.long)


def _weighted_cov(hyps: Tensor, scores: Tensor, mean: Tensor, ratio: float) -> tuple[Tensor, Tensor]:
    """Score-weighted ``(K, 2, 2)`` covariance around ``mean`` and weighted mean ``(K, 2)``.

    Hypotheses with a score < ``ratio`` times the best (or <= 0) get weight 0.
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


# --------------------------------------------------------------------------- voting


def _check_inputs(mask: Tensor, vertex: Tensor, conf: Tensor | None) -> int:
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
            (required by ``pvnet-vc`` and ``cos-pvnet``; ignored by ``pvnet``).
        config: :class:`VotingConfig`.
        generator: the only source of randomness (a CPU generator gives the same
            draws for data on any device).
        variant: name in :data:`PIXEL_FILTERS` or a :class:`PixelFilter`.

    Returns:
        :class:`KeypointVotes` on ``vertex``'s device.

    Raises:
        PvbenchError: on wrong shapes, an unknown variant, or a variant that
            needs ``conf`` without it.
    """
    flt = get_pixel_filter(variant)
    k = _check_inputs(mask, vertex, conf)
    if flt.needs_conf and conf is None:
        raise PvbenchError(f"variant '{flt.name}' filters pixels by 'conf', but no conf was given")
    device = vertex.device
    width = mask.shape[1]
    flat = mask.reshape(-1).to(device)
    idx = (flat if flat.dtype == torch.bool else flat != 0).nonzero().squeeze(1)
    n_mask = int(idx.numel())
    if n_mask < config.min_pixels:
        why = "empty mask" if n_mask == 0 else f"mask has {n_mask} pixel(s) (< min_pixels {config.min_pixels})"
        return _invalid_votes(k, device, n_mask, [why] * k)

    # ---- the pool: the mask's pixels in raster order (a systematic sample if more than max_refine_pixels)
    m = n_mask if config.max_refine_pixels is None else min(n_mask, config.max_refine_pixels)
    if m < n_mask:
        idx = idx[_systematic(n_mask, m, generator, device)]
    vec = vertex.reshape(2 * k, -1).index_select(1, idx).to(torch.float32).view(k, 2, m)
    vx, vy = vec[:, 0], vec[:, 1]
    nsq = vx * vx
    nsq.addcmul_(vy, vy)
    okf: Tensor | None = None  # (K, M) 0/1 float where some pixel does not vote; None: all vote
    lo, hi = (float(v) for v in torch.aminmax(nsq))  # one pass: NaN propagates into hi
    if not (math.isfinite(hi) and math.isfinite(lo)):
        okf = torch.isfinite(nsq).to(torch.float32)
        vx, vy = torch.nan_to_num(vx, 0.0, 0.0, 0.0), torch.nan_to_num(vy, 0.0, 0.0, 0.0)
        nsq = torch.nan_to_num(nsq, 0.0, 0.0, 0.0)
        lo = float(nsq.amin())
    if lo <= 1e-30:
        nz = (nsq > 1e-30).to(torch.float32)
        okf = nz if okf is None else okf.mul_(nz)
    keep = flt.select(conf.reshape(k, -1).index_select(1, idx).to(torch.float32) if flt.needs_conf else None, config)
    if keep is not None:
        kf = keep.to(torch.float32)
        okf = kf if okf is None else okf.mul_(kf)
    # unit vectors (zero where a pixel does not vote), rows 0-1 of the pool's V
    V = vx.new_empty(k, 3, m)
    inv = nsq.add_(1e-30).rsqrt_()
    if okf is not None:
        inv.mul_(okf)
        n_used = okf.sum(1).round().to(torch.long)
    else:
        n_used = torch.full((k,), m, dtype=torch.long, device=device)
    vx = torch.mul(vx, inv, out=V[:, 0])
    vy = torch.mul(vy, inv, out=V[:, 1])
    # pixel coordinates relative to the image centre (integers, exact in float32)
    height = mask.shape[0]
    ox, oy = width // 2, height // 2
    fidx = idx.to(torch.float64)
    yy = torch.floor(fidx / width)
    xs = fidx.sub_(yy * width).sub_(ox).to(torch.float32)
    ys = yy.sub_(oy).to(torch.float32)
    origin = torch.tensor([float(ox), float(oy)], dtype=torch.float64, device=device)

    reasons = [""] * k
    n_used_l = n_used.tolist()
    for kk, n in enumerate(n_used_l):
        if n < config.min_pixels:
            what = "after the NaN/zero-vector check" if not flt.needs_conf else f"after the '{flt.name}' filter"
            reasons[kk] = f"{n} voting pixels {what} (< min_pixels {config.min_pixels})"
    if all(reasons):
        return _invalid_votes(k, device, n_mask, reasons, n_used)
    active = torch.tensor([not r for r in reasons], device=device)

    # ---- the scoring sample: P voting pool pixels per keypoint
    P = m if config.max_pixels is None else min(m, config.max_pixels)
    if okf is None:
        cols = _systematic(m, P, generator, device) if P < m else torch.arange(m, device=device)
        spx, spy = xs[cols].expand(k, P), ys[cols].expand(k, P)
        svx, svy = vx.index_select(1, cols), vy.index_select(1, cols)
        n_score = torch.full((k,), P, dtype=torch.long, device=device)
        sokf = torch.ones(k, P, device=device)
    else:
        # a shared random sample large enough for P usable pixels of the sparsest active keypoint
        frac = min(n / m for n, r in zip(n_used_l, reasons) if not r)
        q = min(m, math.ceil(P / max(frac, 1e-9)))
        cand = _randperm(m, generator, device)[:q]
        cols_q, n_score = _first_valid(okf.index_select(1, cand) > 0, P)
        cols = cand[cols_q]  # (K, P)
        sokf = (torch.arange(P, device=device).unsqueeze(0) < n_score.unsqueeze(1)).to(torch.float32)
        spx, spy = xs[cols], ys[cols]
        svx, svy = torch.gather(vx, 1, cols) * sokf, torch.gather(vy, 1, cols) * sokf
    spx, spy, svx, svy = (t.contiguous() for t in (spx, spy, svx, svy))
    tan_t = math.tan(math.acos(config.inlier_threshold))
    A = _line_coefficients(spx, spy, svx, svy, tan_t)
    B = rho = None
    if flt.distance_filter:
        rho = torch.full((k, 1, 1), config.df_sigma_scale * math.sqrt(n_mask / math.pi), device=device)
        B = _distance_coefficients(spx, spy, sokf)

    H = config.n_hypotheses
    chunk = max(1, config.chunk_elements // max(1, k * P))
    n_pair = torch.clamp(n_score, min=2).to(torch.float32).unsqueeze(1)
    last = (n_pair - 1).long()
    hyps_rounds: list[Tensor] = []
    scores_rounds: list[Tensor] = []
    best_key = torch.full((k,), -math.inf, dtype=torch.float64, device=device)
    best_h = torch.zeros(k, 2, dtype=torch.float32, device=device)
    best_score = torch.zeros(k, dtype=torch.float32, device=device)
    n_valid_hyp = torch.zeros(k, dtype=torch.long, device=device)
    log_miss = math.log1p(-config.confidence) if config.confidence < 1.0 else -math.inf
    n_score_f = n_score.clamp_min(1).to(torch.float32)
    rounds = 0
    for r in range(config.max_rounds):
        rounds = r + 1
        u = _draw_uniform((2, k, H), generator, device)
        i = torch.minimum((u[0] * n_pair).long(), last)
        j = torch.minimum((u[1] * (n_pair - 1)).long(), last - 1)
        j = j + (j >= i).long()
        hyp, hyp_ok = _intersections(spx, spy, svx, svy, i, j, config.parallel_eps)
        hyp_ok &= active.unsqueeze(1)
        score = torch.where(hyp_ok, _score(hyp, A, chunk, B, rho), -1.0)
        hyps_rounds.append(hyp)
        scores_rounds.append(score)
        n_valid_hyp += hyp_ok.sum(1)
        # the first-drawn hypothesis wins ties, on every device: key = score * 2^24 - draw index
        order = torch.arange(r * H, (r + 1) * H, device=device, dtype=torch.float64)
        rk, ri = (score.to(torch.float64) * float(1 << 24) - order).max(1)
        better = rk > best_key
        best_key = torch.where(better, rk, best_key)
        best_h = torch.where(better.unsqueeze(1), hyp.gather(1, ri.view(k, 1, 1).expand(k, 1, 2)).squeeze(1), best_h)
        best_score = torch.where(better, score.gather(1, ri.view(k, 1)).squeeze(1), best_score)
        if rounds >= config.max_rounds:
            break
        # stopping rule, on the worst active keypoint: 1 - (1 - w^2)^n >= confidence
        if B is not None:
            d = torch.bmm(_homogeneous(best_h.unsqueeze(1), squared=True), B).clamp_min_(0.0).sqrt_()
            wmax = _kernel(d, rho).mul_(sokf.unsqueeze(1)).sum((1, 2))
            ratio = best_score / wmax.clamp_min(1e-12)
        else:
            ratio = best_score / n_score_f
        ratio = torch.where(active, ratio.clamp(0.0, 1.0), 1.0).to(torch.float64)
        miss = torch.log1p(-(ratio**2).clamp(max=1.0 - 1e-16)) * float(rounds * H)
        if bool((miss <= log_miss).all()):
            break

    found = active & (best_score > 0)
    for kk, f in enumerate(found.tolist()):
        if not f and not reasons[kk]:
            reasons[kk] = "no valid hypothesis (sampled rays parallel or diverging)"
    if not bool(found.any()):
        return _invalid_votes(k, device, n_mask, reasons, n_used, rounds)

    # ---- refinement: the first refine_iterations - 1 steps on the scoring sample, the last on the pool
    h0 = best_h.to(torch.float64)
    if config.refine_iterations > 1:
        Vs = svx.new_empty(k, 3, P)
        Vs[:, 0], Vs[:, 1] = svx, svy
        h0, _ = _refine(h0, _Pool(spx, spy, Vs, None if okf is None else sokf), tan_t, config.refine_iterations - 1, rho)
    pool = _Pool(xs, ys, V, okf)
    mean_c, counts = _refine(h0, pool, tan_t, min(config.refine_iterations, 1), rho)
    cov, hyp_mean_c = _weighted_cov(
        torch.cat(hyps_rounds, 1), torch.cat(scores_rounds, 1), mean_c, config.cov_min_score_ratio
    )
    origin = origin.to(device)
    fm = found.unsqueeze(1)
    return KeypointVotes(
        mean=torch.where(fm, mean_c + origin, torch.nan),
        cov=torch.where(fm.unsqueeze(2), cov, torch.nan),
        hyp_mean=torch.where(fm, hyp_mean_c + origin, torch.nan),
        valid=found,
        inlier_counts=torch.where(found, counts, 0),
        inlier_ratio=torch.where(found, counts.to(torch.float64) / n_used.clamp_min(1).to(torch.float64), 0.0),
        n_pixels_used=n_used,
        n_hypotheses=n_valid_hyp,
        n_pixels_mask=n_mask,
        n_rounds=rounds,
        reasons=tuple(reasons),
    )
