"""``pvbench bench infer``: image in, pose out, per runtime and thread count, with each runtime's accuracy.

For one trained model it exports an ONNX fp32 and an ONNX int8 file
(:mod:`pvbench.pvnet.export`; int8 calibrated on images of the model's
training set, or ``--calibrate``), then for each runtime

* ``torch-fp32``: the checkpoint in torch, float32;
* ``torch-bf16``: the same under bf16 autocast (as training runs it);
* ``onnx-fp32`` / ``onnx-int8``: onnxruntime on the exported files;

and each thread count (torch's intra-op threads, onnxruntime's intra-op
threads; default 1 and 2: one thread stands in for a Pi-class board):

* **end to end at the model's input** (the pipeline it was trained for: for
  the ``cpu`` profile two stages, the whole image at its scale then 96x96
  crops): ``--count`` images of the first protocol, one at a time, timed from
  the PNG file to the pose; the median and where it goes: decode,
  preprocess, network, voting (every pass's) and PnP; frames per second is
  1000 / the median total ms;
* **tracking**: the same images with a pose prior (the label's pose, standing
  in for a tracker's prediction, as the docking loop's filter gives one)
  placing the crop, so the whole-image pass is skipped;
* **network alone at 640x480** (one 1x3x480x640 pass, as a full-image model
  runs): the median ms and its frames per second.

``--refine contour|joint|search`` (two-stage models) adds the pose refinement
of ``pvbench predict --refine`` to the pipeline: its time is a stage of its
own (``refine``, in the end-to-end and tracking totals), and the accuracy is
that of the refined poses (the ``cpu`` profile's benchmark scores
``search``). The refinement is numpy / scipy on one core whatever the runtime.

Accuracy (2 threads): every target of each protocol (default ``lm``, ``lmo``,
from ``$PVBENCH_WORKSPACE/protocols/<protocol>/<object>``) predicted with each
runtime and scored as ``pvbench evaluate`` scores (ADD(-S) < 0.1 d, 2D
projection < 5 px); the difference to ``torch-fp32``, and the median and
90th percentile of the largest distance between a runtime's keypoints and
torch fp32's per target (a first pass that moves by a fraction of a pixel
moves the crop, so single targets can differ by many pixels). An int8 model that loses more than :data:`INT8_ADD_TOLERANCE` points
of ADD(-S) on a protocol is marked.

Timings depend on the machine and its load (run nothing else beside it);
the header says the CPU and the load average.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pvbench.errors import PvbenchError

RUNTIMES = ("torch-fp32", "torch-bf16", "onnx-fp32", "onnx-int8")
#: ADD(-S) points an int8 model may lose before the table marks it
INT8_ADD_TOLERANCE = 2.0
STAGES = ("decode", "prepare", "network", "voting", "pnp", "refine")


@dataclass(frozen=True)
class InferBenchOptions:
    """What ``pvbench bench infer`` measures.

    Attributes:
        model: a trained model folder.
        protocols: protocol names, scored for accuracy; the first one's images are timed.
        protocols_dir: where the protocols' datasets are (default ``$PVBENCH_WORKSPACE/protocols``).
        runtimes: of :data:`RUNTIMES`.
        threads: thread counts to time.
        count: images timed per runtime and thread count (after ``warmup``).
        accuracy: score each protocol's targets per runtime (off: speed only).
        accuracy_count: score only the first this many images of each protocol (None: every image).
        calibrate: the int8 calibration dataset (default: the model's training set).
        refine: the pose refinement after PnP (:data:`pvbench.pvnet.contour.REFINEMENTS`; ``"none"``: PnP's pose).
        json: also write the results here.
    """

    model: Path
    protocols: tuple[str, ...] = ("lm", "lmo")
    protocols_dir: Path | None = None
    runtimes: tuple[str, ...] = RUNTIMES
    threads: tuple[int, ...] = (1, 2)
    count: int = 30
    warmup: int = 3
    accuracy: bool = True
    accuracy_count: int | None = None
    calibrate: Path | None = None
    refine: str = "none"
    json: Path | None = None

    def check(self) -> None:
        if not (self.model / "checkpoint.pt").is_file():
            raise PvbenchError(f"--model {self.model}: expected a trained model folder (with checkpoint.pt)")
        unknown = [r for r in self.runtimes if r not in RUNTIMES]
        if unknown:
            raise PvbenchError(f"--runtimes: unknown {', '.join(unknown)}; known: {', '.join(RUNTIMES)}")
        if not self.threads or any(t < 1 for t in self.threads):
            raise PvbenchError(f"--threads must be positive whole numbers, got {self.threads}")
        if self.count < 1:
            raise PvbenchError(f"--count must be at least 1, got {self.count}")
        if self.accuracy_count is not None and self.accuracy_count < 1:
            raise PvbenchError(f"--accuracy-count must be at least 1, got {self.accuracy_count}")
        from pvbench.pvnet.contour import REFINEMENTS

        if self.refine not in REFINEMENTS:
            raise PvbenchError(f"--refine: unknown {self.refine!r}; known: {', '.join(REFINEMENTS)}")


def _protocol_sets(opts: InferBenchOptions, obj: str) -> dict[str, Path]:
    from pvbench.workspace import protocol_dir

    out = {}
    for name in opts.protocols:
        folder = opts.protocols_dir / name / obj if opts.protocols_dir else protocol_dir(name, obj)
        if not (folder / "test").is_dir():
            raise PvbenchError(f"protocol {name}: no dataset at {folder} (pvbench evaluate --protocols {name} renders it)")
        out[name] = folder
    return out


def _calibration_set(opts: InferBenchOptions, meta) -> Path:
    if opts.calibrate is not None:
        return opts.calibrate
    root = meta.data.get("root")
    root = root[0] if isinstance(root, list) and root else root
    if not root or not Path(root).is_dir():
        raise PvbenchError(f"{opts.model}: its training set is gone; give --calibrate DATASET for the int8 export")
    return Path(root)


def _predictor(opts: InferBenchOptions, runtime: str, threads: int, files: dict[str, Path]):
    import torch

    from pvbench.pvnet.predict import Predictor

    torch.set_num_threads(threads)
    if runtime.startswith("torch"):
        return Predictor(opts.model, device="cpu", precision=runtime.split("-")[1], refine=opts.refine)
    return Predictor(files[runtime], runtime="onnx", threads=threads, refine=opts.refine)


def _time_one(predictor, path: Path, camera, prior=None) -> tuple[dict[str, float], Any]:
    from pvbench.dataset.images import read_rgb

    t0 = time.perf_counter()
    rgb = read_rgb(path)
    t1 = time.perf_counter()
    pred = predictor.predict(rgb, camera, prior=prior)[0]
    t2 = time.perf_counter()
    tm = pred.timings_ms
    out = {"decode": 1000 * (t1 - t0), "prepare": tm.get("prepare", 0.0), "network": tm.get("network", 0.0),
           "voting": tm.get("voting", 0.0) + tm.get("first_pass_voting", 0.0), "pnp": tm.get("pnp", 0.0),
           "refine": tm.get("refine", 0.0)}
    out["total"] = 1000 * (t2 - t0)
    return out, pred


def _network_640(predictor, repeats: int) -> float:
    import torch

    x = torch.zeros(1, 3, 480, 640)
    times = []
    with torch.inference_mode():
        for i in range(repeats + 2):
            t = time.perf_counter()
            predictor._network(x)
            if i >= 2:
                times.append(1000 * (time.perf_counter() - t))
    return float(np.median(times))


def _accuracy(predictor, sets: dict[str, Path], count: int | None = None
              ) -> tuple[dict[str, dict[str, float]], dict[tuple, np.ndarray]]:
    from pvbench.benchmark.evaluate import model_points, score
    from pvbench.dataset.images import read_rgb
    from pvbench.dataset.reader import BopDataset

    acc, keypoints = {}, {}
    for name, folder in sets.items():
        ds = BopDataset(folder, "test")
        rows = []
        for lab in ds.labels[:count]:
            rgb = read_rgb(lab.rgb_path)
            preds = {p.obj_id: p for p in predictor.predict(rgb, lab.camera)}
            for gt_id, t in enumerate(lab.targets):
                p = preds.get(t.obj_id)
                if p is None:
                    continue
                info = ds.models.info(t.obj_id)
                s = score(p.R, p.t, t.T_m2c, lab.camera.K, model_points(ds.models.mesh(t.obj_id).vertices),
                          info.diameter, info.symmetric)
                rows.append(s)
                keypoints[(name, lab.scene_id, lab.im_id, gt_id)] = p.keypoints
        acc[name] = {"targets": len(rows), "add": 100 * float(np.mean([r["add_pass"] for r in rows])),
                     "proj": 100 * float(np.mean([r["proj_pass"] for r in rows]))}
    return acc, keypoints


def measure(opts: InferBenchOptions) -> dict[str, Any]:
    import torch

    from pvbench.dataset.reader import BopDataset
    from pvbench.pvnet.checkpoint import load_checkpoint
    from pvbench.pvnet.export import export_onnx

    opts.check()
    meta = load_checkpoint(opts.model).meta
    if meta.num_classes != 1:
        raise PvbenchError(f"{opts.model}: bench infer times single-object models; this one predicts {meta.num_classes}")
    sets = _protocol_sets(opts, meta.objects[0].name)
    first = BopDataset(next(iter(sets.values())), "test")
    timed = [(lab.rgb_path, lab.camera, {t.obj_id: t.T_m2c for t in lab.targets})
             for lab in first.labels[: opts.count + opts.warmup]]
    result: dict[str, Any] = {"model": str(opts.model), "variant": meta.variant, "object": meta.objects[0].name,
                              "cpu": _cpu_name(), "load_average": os.getloadavg()[0], "torch": torch.__version__,
                              "refine": opts.refine,
                              "timed_images": len(timed) - min(opts.warmup, len(timed) - 1), "rows": [],
                              "accuracy": {}}
    import onnxruntime

    result["onnxruntime"] = onnxruntime.__version__
    with tempfile.TemporaryDirectory() as tmp:
        files = {}
        if "onnx-fp32" in opts.runtimes:
            files["onnx-fp32"] = Path(tmp) / "fp32.onnx"
            export_onnx(opts.model, files["onnx-fp32"])
        if "onnx-int8" in opts.runtimes:
            files["onnx-int8"] = Path(tmp) / "int8.onnx"
            export_onnx(opts.model, files["onnx-int8"], int8=True, calibrate=_calibration_set(opts, meta))
        result["file_mb"] = {k: round(v.stat().st_size / 1e6, 2) for k, v in files.items()}
        threads_before = torch.get_num_threads()
        try:
            for runtime in opts.runtimes:
                for threads in opts.threads:
                    p = _predictor(opts, runtime, threads, files)
                    skip = min(opts.warmup, len(timed) - 1)
                    runs = [_time_one(p, path, cam)[0] for path, cam, _ in timed][skip:]
                    med = {k: float(np.median([r[k] for r in runs])) for k in (*STAGES, "total")}
                    row = {"runtime": runtime, "threads": threads, "pipeline": p.pipeline,
                           "fps": 1000.0 / med["total"], "ms": med}
                    if p.crop is not None:  # tracking: a prior (here the label's pose) places the crop
                        tracked = [_time_one(p, path, cam, prior)[0] for path, cam, prior in timed][skip:]
                        row["tracking_ms"] = float(np.median([r["total"] for r in tracked]))
                        row["tracking_fps"] = 1000.0 / row["tracking_ms"]
                    net640 = _network_640(p, 5)
                    row.update(network_640x480_ms=net640, network_640x480_fps=1000.0 / net640)
                    result["rows"].append(row)
            if opts.accuracy:
                ref_kp: dict = {}
                # torch fp32 first: the others' keypoints are compared with its
                for runtime in sorted(opts.runtimes, key=lambda r: r != "torch-fp32"):
                    p = _predictor(opts, runtime, max(opts.threads), files)
                    acc, kps = _accuracy(p, sets, opts.accuracy_count)
                    if runtime == "torch-fp32":
                        ref_kp = kps
                    d = [float(np.nanmax(np.abs(kps[k] - ref_kp[k]))) for k in kps if k in ref_kp
                         and np.isfinite(kps[k] - ref_kp[k]).any()]
                    result["accuracy"][runtime] = {**acc, "keypoint_diff_px_median": float(np.median(d)) if d else None,
                                                   "keypoint_diff_px_p90": float(np.percentile(d, 90)) if d else None}
        finally:
            torch.set_num_threads(threads_before)
    base = result["accuracy"].get("torch-fp32")
    for runtime, acc in result["accuracy"].items():
        for name in sets:
            if base is not None:
                acc[name]["add_change"] = acc[name]["add"] - base[name]["add"]
                acc[name]["proj_change"] = acc[name]["proj"] - base[name]["proj"]
                acc[name]["over_tolerance"] = runtime == "onnx-int8" and acc[name]["add_change"] < -INT8_ADD_TOLERANCE
    return result


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or "unknown CPU"


def format_tables(result: dict[str, Any]) -> str:
    """The speed table and the accuracy table, Markdown."""
    refine = result.get("refine", "none")
    refined = refine != "none"
    lines = [f"### Inference, {result['variant']} ({result['object']}), image file in, pose out"
             + (f", refined ({refine})" if refined else ""),
             "",
             f"_{result['cpu']}, load average {result['load_average']:.2f}, torch {result['torch']}, "
             f"onnxruntime {result.get('onnxruntime', '-')}; medians over {result['timed_images']} images_",
             "",
             "| runtime | threads | end to end fps | total ms | decode | prepare | network | voting | PnP | "
             + ("refine | " if refined else "") + "tracking fps (ms) | network alone at 640x480: ms (fps) |",
             "|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if refined else "")]
    for r in result["rows"]:
        m = r["ms"]
        track = f"{r['tracking_fps']:.1f} ({r['tracking_ms']:.1f})" if "tracking_fps" in r else "-"
        ref = f"{m.get('refine', 0.0):.1f} | " if refined else ""
        lines.append(f"| {r['runtime']} | {r['threads']} | {r['fps']:.1f} | {m['total']:.1f} | {m['decode']:.1f} | "
                     f"{m['prepare']:.1f} | {m['network']:.1f} | {m['voting']:.1f} | {m['pnp']:.1f} | {ref}{track} | "
                     f"{r['network_640x480_ms']:.0f} ({r['network_640x480_fps']:.1f}) |")
    pipeline = result["rows"][0]["pipeline"] if result["rows"] else "-"
    lines += ["", f"_end to end: the model's own pipeline ({pipeline}), file to pose; network: every pass's network "
                  "time; voting: every pass's voting; tracking: the same with a pose prior placing the crop (here "
                  "the label's pose, standing in for a tracker's prediction), so the whole-image pass is skipped"
              + (f"; refine: the pose refinement `{refine}` after PnP, in both totals" if refined else "") + "_"]
    if result["accuracy"]:
        protos = list(next(iter(result["accuracy"].values())).keys())
        protos = [p for p in protos if isinstance(result["accuracy"][next(iter(result["accuracy"]))][p], dict)]
        head = "| runtime | " + " | ".join(f"{p} ADD(-S) % | {p} 2D proj. %" for p in protos) + \
               " | keypoints vs torch fp32, median / 90th percentile px |"
        lines += ["", head, "|" + "---|" * (2 + 2 * len(protos))]
        for runtime, acc in result["accuracy"].items():
            cells = []
            for p in protos:
                a = acc[p]
                mark = " **(loses > 2 points)**" if a.get("over_tolerance") else ""
                ch = f" ({a['add_change']:+.1f})" if "add_change" in a and runtime != "torch-fp32" else ""
                chp = f" ({a['proj_change']:+.1f})" if "proj_change" in a and runtime != "torch-fp32" else ""
                cells += [f"{a['add']:.1f}{ch}{mark}", f"{a['proj']:.1f}{chp}"]
            kd = "-" if acc["keypoint_diff_px_median"] is None or runtime == "torch-fp32" else \
                f"{acc['keypoint_diff_px_median']:.3f} / {acc['keypoint_diff_px_p90']:.2f}"
            lines.append(f"| {runtime} | " + " | ".join(cells) + f" | {kd} |")
        n = {p: next(iter(result["accuracy"].values()))[p]["targets"] for p in protos}
        lines += ["", "_accuracy at the largest thread count, " + ", ".join(f"{p}: {n[p]} targets" for p in protos)
                  + (f", poses refined by `{refine}`" if refined else ", PnP's poses")
                  + f"; (change against torch fp32, points); an int8 model losing more than {INT8_ADD_TOLERANCE:g} "
                  "points of ADD(-S) is marked_"]
    return "\n".join(lines)


def run(opts: InferBenchOptions) -> dict[str, Any]:
    """Measure, print the tables, write the JSON when asked."""
    result = measure(opts)
    print(format_tables(result))
    if opts.json:
        from pvbench.dataset.atomic import atomic_write_text

        atomic_write_text(opts.json, json.dumps(result, indent=2) + "\n")
        print(f"wrote {opts.json}")
    return result
