"""``pvbench bench vote``: keypoint voting and PnP time and accuracy.

For each mask size (default 500, 2,000, 10,000 and 30,000 pixels) it builds a
synthetic scene: an ellipsoid (semi-axes 50 x 35 x 25 mm) seen by the LINEMOD
camera at the distance that makes its visible mask that large, with a vertical
occluder over its right third, and 9 keypoints (the centre and 8 surface points
spread like FPS keypoints), some of which fall outside the visible mask. Its
ground-truth vector field is degraded with angular noise and outlier pixels
(:func:`pvbench.pvnet.oracle.gt_vector_field`).

It then times, over ``--repeats`` runs with fresh seeds, and reports medians of:

* voting (:func:`pvbench.pvnet.voting.vote_keypoints`, default settings),
* PnP: plain (EPnP + LM) and uncertainty-driven (EPnP + whitened LM),
* the total: voting + uncertainty-driven PnP,
* the keypoint error (max over the 9 keypoints, px) against an exhaustive
  reference on the same field: all pixels score ``--ref-hypotheses`` hypotheses
  and the least squares of the same number of iterations runs on all pixels;
  also against the true keypoints.

``--json FILE`` writes the same table as JSON (written to a temporary file,
then renamed). Timings depend on the machine and its load: the header says
the device, the number of torch threads and the load average. On a machine
whose cores are busy with other work, torch's intra-op threads wait for each
other at every parallel operation and a call can take tens of times longer
than with ``--threads 1``; compare both there. ``total CPU ms`` (process CPU
time) is the work done, inflated by spinning threads when more than one runs.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

DEFAULT_SIZES = (500, 2000, 10000, 30000)
_AXES_M = (0.05, 0.035, 0.025)


@dataclass(frozen=True)
class VoteBenchOptions:
    """What ``pvbench bench vote`` measures (its options, parsed).

    Attributes:
        sizes: mask sizes, pixels (each in 50..200,000).
        repeats: timed runs per size; warmup: untimed runs per size first.
        noise_deg: angular noise std of the field, degrees.
        outliers: fraction of pixels with random vectors.
        variant: pixel filter (``pvnet``, ``pvnet-vc``, ``cos-pvnet``).
        ref_hypotheses: hypotheses of the exhaustive reference.
        device: ``cpu`` or ``cuda``.
        threads: torch CPU threads (None: torch's default).
        seed: base seed.
        json: also write the table as JSON here (None: do not).
    """

    sizes: tuple[int, ...] = DEFAULT_SIZES
    repeats: int = 30
    warmup: int = 3
    noise_deg: float = 3.0
    outliers: float = 0.2
    variant: str = "pvnet"
    ref_hypotheses: int = 4096
    device: str = "cpu"
    threads: int | None = None
    seed: int = 0
    json: Path | None = None


def _check_sizes(sizes: tuple[int, ...]) -> list[int]:
    from pvbench.errors import PvbenchError

    if not sizes or any(s < 50 or s > 200_000 for s in sizes):
        raise PvbenchError(f"--sizes must be in 50..200000 pixels, got '{','.join(map(str, sizes))}'")
    return list(sizes)


def keypoints_3d():
    """(9, 3) the centre and 8 surface points of the ellipsoid, metres."""
    import numpy as np

    dirs = np.array(
        [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0.6, 0.6, 0.5], [-0.6, -0.5, 0.6],
         [0.5, -0.6, -0.6], [-0.5, 0.6, -0.6]], dtype=np.float64,
    )
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    scale = 1.0 / np.sqrt(((dirs / np.asarray(_AXES_M)) ** 2).sum(1))
    return np.vstack([np.zeros(3), dirs * scale[:, None]])


def _pose(z: float):
    import cv2
    import numpy as np

    from pvbench.geometry.transforms import make_transform

    R = cv2.Rodrigues(np.array([0.4, -0.6, 0.3]))[0]
    return make_transform(R, [0.01, -0.005, z])


def _visible_mask(T, K, width: int, height: int):
    """Silhouette of the ellipsoid under pose ``T``, minus an occluder over its right third."""
    import numpy as np

    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.linalg.inv(K) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    R, t = T[:3, :3], T[:3, 3]
    axes = np.asarray(_AXES_M)[:, None]
    d = (R.T @ rays) / axes
    o = (-R.T @ t)[:, None] / axes
    a, b, c = (d * d).sum(0), 2 * (d * o).sum(0), (o * o).sum() - 1.0
    sil = (b * b - 4 * a * c >= 0).reshape(height, width)
    if not sil.any():
        return sil
    cols = np.nonzero(sil.any(0))[0]
    cut = int(np.ceil(cols[0] + 0.68 * (cols[-1] - cols[0])))
    sil[:, cut:] = False
    return sil


def make_scene(n_pixels: int, width: int = 640, height: int = 480):
    """(T_m2c (4, 4), mask (H, W) bool, keypoints_3d (9, 3), K (3, 3)) with about ``n_pixels`` visible."""
    from pvbench.geometry.camera import LINEMOD_CAMERA

    K = LINEMOD_CAMERA.K
    z = 0.5
    for _ in range(8):
        mask = _visible_mask(_pose(z), K, width, height)
        z *= math.sqrt(max(int(mask.sum()), 1) / n_pixels)
    T = _pose(z)
    return T, _visible_mask(T, K, width, height), keypoints_3d(), K


def _load_average() -> float | None:
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):  # pragma: no cover - not on every platform
        return None


def _median(values: list[float]) -> float:
    import numpy as np

    return float(np.median(values)) if values else math.nan


def measure(opts: VoteBenchOptions) -> dict[str, Any]:
    """Run the benchmark; returns the table as a dict (what ``--json`` writes)."""
    import numpy as np
    import torch

    from pvbench.errors import PvbenchError
    from pvbench.geometry.camera import project_points
    from pvbench.pvnet.oracle import gt_vector_field, oracle_outputs
    from pvbench.pvnet.pnp import PnPConfig, solve_pose
    from pvbench.pvnet.voting import VotingConfig, get_pixel_filter, vote_keypoints

    sizes = _check_sizes(opts.sizes)
    if opts.repeats < 1 or opts.warmup < 0:
        raise PvbenchError("--repeats must be >= 1 and --warmup >= 0")
    if opts.threads is not None:
        if opts.threads < 1:
            raise PvbenchError("--threads must be >= 1")
        torch.set_num_threads(opts.threads)
    if opts.device.startswith("cuda") and not torch.cuda.is_available():
        raise PvbenchError("--device cuda: no CUDA device is available")
    device = torch.device(opts.device)
    flt = get_pixel_filter(opts.variant)
    cfg = VotingConfig()
    ref_cfg = VotingConfig(
        n_hypotheses=opts.ref_hypotheses, max_pixels=None, max_refine_pixels=None, max_rounds=1,
        refine_iterations=cfg.refine_iterations,
    )
    pnp_cfg = PnPConfig()
    sync = (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)

    load_start = _load_average()
    rows = []
    for si, n in enumerate(sizes):
        T, mask_np, X, K = make_scene(n)
        kp = project_points(K, T, X)
        field = gt_vector_field(
            torch.from_numpy(mask_np), kp, angular_noise_deg=opts.noise_deg, outlier_fraction=opts.outliers,
            generator=torch.Generator().manual_seed(opts.seed * 1000 + si), device=device,
        )
        out = oracle_outputs(field, flt.name)
        conf = out["conf"][0] if "conf" in out else None
        ref = vote_keypoints(
            field.mask, field.vertex, conf, ref_cfg, torch.Generator().manual_seed(opts.seed * 1000 + 999), variant=flt
        )
        ref_mean = ref.mean.cpu()
        t_vote, t_plain, t_unc, t_total, c_total, err_ref, err_gt, ok = [], [], [], [], [], [], [], []
        inside = int(sum(
            0 <= round(u) < mask_np.shape[1] and 0 <= round(v) < mask_np.shape[0] and mask_np[round(v), round(u)]
            for u, v in kp
        ))
        for r in range(opts.warmup + opts.repeats):
            g = torch.Generator().manual_seed(opts.seed * 1000 + si * 100_003 + r + 1)
            sync()
            t0, c0 = time.perf_counter(), time.process_time()
            votes = vote_keypoints(field.mask, field.vertex, conf, cfg, g, variant=flt)
            sync()
            t1, c1 = time.perf_counter(), time.process_time()
            plain = solve_pose(X, votes, K, method="plain", config=pnp_cfg)
            t2, c2 = time.perf_counter(), time.process_time()
            unc = solve_pose(X, votes, K, method="uncertainty", config=pnp_cfg)
            t3, c3 = time.perf_counter(), time.process_time()
            if r < opts.warmup:
                continue
            c_total.append((c1 - c0 + c3 - c2) * 1e3)
            t_vote.append((t1 - t0) * 1e3)
            t_plain.append((t2 - t1) * 1e3)
            t_unc.append((t3 - t2) * 1e3)
            t_total.append((t1 - t0 + t3 - t2) * 1e3)
            mean = votes.mean.cpu()
            err_ref.append(float((mean - ref_mean).norm(dim=1).max()))
            err_gt.append(float(np.abs(mean.numpy() - kp).max()))
            ok.append(bool(plain.ok and unc.ok))
        rows.append({
            "pixels": int(mask_np.sum()),
            "keypoints_in_mask": inside,
            "vote_ms": _median(t_vote),
            "vote_ms_min": float(min(t_vote)),
            "pnp_plain_ms": _median(t_plain),
            "pnp_uncertainty_ms": _median(t_unc),
            "total_ms": _median(t_total),
            "total_ms_min": float(min(t_total)),
            "total_ms_p90": float(np.percentile(t_total, 90)),
            "total_cpu_ms": _median(c_total),
            "kp_err_vs_ref_px_median": _median(err_ref),
            "kp_err_vs_ref_px_max": float(max(err_ref)),
            "kp_err_vs_gt_px_median": _median(err_gt),
            "pose_ok_fraction": float(np.mean(ok)),
            "rounds_ref": ref.n_rounds,
        })
    return {
        "benchmark": "vote",
        "device": str(device) if device.type != "cuda" else f"cuda ({torch.cuda.get_device_name(device)})",
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "variant": flt.name,
        "num_keypoints": 9,
        "noise_deg": opts.noise_deg,
        "outlier_fraction": opts.outliers,
        "repeats": opts.repeats,
        "voting_config": {k: v for k, v in cfg.__dict__.items()},
        "reference_config": {k: v for k, v in ref_cfg.__dict__.items()},
        "load_average_1min": [load_start, _load_average()],
        "cpu_count": os.cpu_count(),
        "notes": "times are medians in ms (wall clock; total_cpu_ms: process CPU time, which counts "
        "every thread, spinning included); total = voting + uncertainty-driven PnP; "
        "kp errors are the max over keypoints, in px",
        "rows": rows,
    }


def format_table(result: dict[str, Any]) -> str:
    """The table as text."""
    load = result.get("load_average_1min") or [None, None]
    load_txt = (
        f", 1-min load average {load[0]:.2f} -> {load[1]:.2f} on {result['cpu_count']} CPUs"
        if None not in load else ""
    )
    head = (
        f"pvbench bench vote: device {result['device']}, {result['torch_threads']} torch threads{load_txt}, "
        f"torch {result['torch_version']}, variant {result['variant']}, K={result['num_keypoints']}, "
        f"field noise {result['noise_deg']:g} deg + {100 * result['outlier_fraction']:g}% outliers, "
        f"{result['repeats']} repeats (medians)"
    )
    cols = [
        ("pixels", "pixels", "{:d}"), ("kp in mask", "keypoints_in_mask", "{:d}"), ("vote ms", "vote_ms", "{:.2f}"),
        ("PnP plain ms", "pnp_plain_ms", "{:.3f}"), ("PnP unc. ms", "pnp_uncertainty_ms", "{:.3f}"),
        ("total ms", "total_ms", "{:.2f}"), ("total min", "total_ms_min", "{:.2f}"),
        ("total p90", "total_ms_p90", "{:.2f}"), ("total CPU ms", "total_cpu_ms", "{:.2f}"),
        ("err vs ref px", "kp_err_vs_ref_px_median", "{:.3f}"), ("max vs ref", "kp_err_vs_ref_px_max", "{:.3f}"),
        ("err vs GT px", "kp_err_vs_gt_px_median", "{:.2f}"), ("pose ok", "pose_ok_fraction", "{:.2f}"),
    ]
    cells = [[c[0] for c in cols]] + [[fmt.format(row[key]) for _, key, fmt in cols] for row in result["rows"]]
    widths = [max(len(r[i]) for r in cells) for i in range(len(cols))]
    lines = [head, ""]
    for j, r in enumerate(cells):
        lines.append("  ".join(s.rjust(w) for s, w in zip(r, widths)))
        if j == 0:
            lines.append("  ".join("-" * w for w in widths))
    lines.append("")
    lines.append(
        "total = voting + uncertainty-driven PnP; errors: max over the keypoints; reference: all pixels, "
        f"{result['reference_config']['n_hypotheses']} hypotheses, least squares on all pixels"
    )
    return "\n".join(lines)


def write_json_atomic(path: str | os.PathLike, data: dict[str, Any]) -> None:
    """Write ``data`` as JSON to ``path`` via a temporary file in the same folder and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=2)
            fh.write("\n")
        os.chmod(tmp, 0o644)  # mkstemp makes it 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def run(opts: VoteBenchOptions) -> dict[str, Any]:
    """Measure, print the table, write the JSON when asked; the table as a dict."""
    result = measure(opts)
    print(format_table(result))
    if opts.json:
        write_json_atomic(opts.json, result)
        print(f"wrote {opts.json}")
    return result
