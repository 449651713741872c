"""ONNX export of a trained network, and an onnxruntime stand-in for the torch network.

:func:`export_onnx` writes the network of a checkpoint as one ONNX file whose
metadata (the ``pvbench`` entry of ``metadata_props``, a JSON string) holds
everything that turns an image into a pose without pvbench's training code:

* ``meta``: the checkpoint's metadata (variant, objects, model and training
  settings, :class:`~pvbench.pvnet.data.InputSpec`: input scale and
  normalisation);
* ``inputs`` / ``outputs``: the tensor names and layouts: ``image``
  ``(N, 3, H, W)`` float32, RGB scaled to [0, 1] then ``(x - mean) / std``,
  ``H`` and ``W`` multiples of 8 (any size unless the export fixed one);
  ``seg`` ``(N, C + 1, H, W)`` logits, ``vertex`` ``(N, 2KC, H, W)`` unit
  vectors ``(x, y)`` per keypoint, ``conf`` ``(N, KC, H, W)`` for variants
  with a confidence head;
* ``keypoints_3d`` (metres, model frame, per object id), ``diameters`` and
  ``box_corners`` (the 3D box, for drawing);
* ``camera``: the pinhole convention the poses use (OpenCV: x right, y down,
  z forward; ``K`` comes with each image);
* ``pipeline``: ``two-stage`` (the whole image at ``meta.input.input_scale``,
  then a square crop of ``object_crop.size`` pixels in which the object's
  projected diameter is ``object_fraction`` of the side) or ``full``;
* ``voting``: the variant's pixel filter, its settings
  (:class:`~pvbench.pvnet.voting.VotingConfig`) and PnP's.

``--int8`` quantises statically (onnxruntime's ``quantize_static``, QDQ,
per-channel int8 weights, uint8 activations) with the network inputs that
the torch predictor builds from calibration images of a dataset, so both
passes of the two-stage pipeline are calibrated on what they will see.

:class:`OnnxNetwork` runs such a file with onnxruntime and answers like the
torch network (a dict of tensors), so :class:`~pvbench.pvnet.predict.Predictor`
votes and solves the same way whichever runtime gives the outputs.

onnx and onnxruntime are the ``deploy`` extra (``pip install pvbench[deploy]``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from pvbench.errors import PvbenchError

#: the metadata entry and its format version
METADATA_KEY = "pvbench"
FORMAT = "pvbench-onnx/1"
OPSET = 17
CAMERA_CONVENTION = ("OpenCV pinhole: x right, y down, z forward (metres); pixel (0, 0) is the centre of the "
                     "top-left pixel; K is the image's 3x3 intrinsic matrix")

__all__ = ["CAMERA_CONVENTION", "FORMAT", "OnnxNetwork", "export_onnx", "is_onnx_file", "read_metadata"]


def _need_deploy(what: str) -> None:
    import importlib.util

    if importlib.util.find_spec("onnxruntime") is None or importlib.util.find_spec("onnx") is None:
        raise PvbenchError(f"{what} needs onnx and onnxruntime: pip install 'pvbench[deploy]'")


def is_onnx_file(path: str | Path) -> bool:
    """Whether ``path`` names an ONNX file (by its suffix)."""
    return Path(path).suffix.lower() == ".onnx"


class _Outputs(nn.Module):
    """The network with its dict of outputs as a tuple in :attr:`names` order (ONNX has no dicts)."""

    def __init__(self, net: nn.Module, names: tuple[str, ...]):
        super().__init__()
        self.net, self.names = net, names

    def forward(self, image: Tensor) -> tuple[Tensor, ...]:
        out = self.net(image)
        return tuple(out[n] for n in self.names)


def _output_names(net: nn.Module) -> tuple[str, ...]:
    names = getattr(net, "output_names", None)
    if names is not None:  # the network's outputs, in its order
        return tuple(names)
    return ("seg", "vertex", "conf") if getattr(net, "conf_range", None) is not None else ("seg", "vertex")


def _example_size(meta) -> tuple[int, int]:
    crop = meta.train_config.get("object_crop")
    if crop:
        return int(crop["size"]), int(crop["size"])
    h = int(round(480 * meta.input.input_scale / 8)) * 8 or 8
    w = int(round(640 * meta.input.input_scale / 8)) * 8 or 8
    return h, w


def build_metadata(predictor, int8: bool, fixed_hw: tuple[int, int] | None) -> dict[str, Any]:
    """The export's metadata (see the module docstring) from a torch :class:`Predictor`."""
    from pvbench import __version__

    names = _output_names(predictor.model)
    conf_range = getattr(predictor.model, "conf_range", None)
    return {
        "format": FORMAT,
        "pvbench_version": __version__,
        "meta": predictor.meta.to_dict(),
        "inputs": {"image": {"shape": ["N", 3, fixed_hw[0] if fixed_hw else "H", fixed_hw[1] if fixed_hw else "W"],
                             "dtype": "float32", "layout": "NCHW",
                             "normalisation": "RGB / 255, then (x - mean) / std per channel",
                             "mean": list(predictor.meta.input.mean), "std": list(predictor.meta.input.std),
                             "multiple": 8}},
        "outputs": list(names),
        "conf_range": list(conf_range) if conf_range is not None else None,
        "keypoints_3d": {str(i): np.asarray(kp, dtype=float).tolist() for i, kp in predictor.keypoints_3d.items()},
        "diameters": {str(i): float(d) for i, d in predictor.diameters.items()},
        "box_corners": {str(i): np.asarray(c, dtype=float).tolist() for i, c in predictor.corners.items()},
        "units": "metres (keypoints_3d, diameters, box_corners, poses)",
        "camera": CAMERA_CONVENTION,
        "pipeline": predictor.pipeline,
        "object_crop": predictor.meta.train_config.get("object_crop"),
        "voting": {"filter": predictor.filter.name, "config": dataclasses.asdict(predictor.voting),
                   "pnp": dataclasses.asdict(predictor.pnp), "pnp_method": predictor.method},
        "int8": bool(int8),
    }


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The ``pvbench`` metadata of an exported file (a clear error for any other file)."""
    _need_deploy("reading an ONNX export")
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise PvbenchError(f"{path}: ONNX file not found")
    try:
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        raise PvbenchError(f"{path}: not a readable ONNX model ({type(exc).__name__}: {str(exc)[:200]})") from None
    return _metadata_of(session, path)


def _metadata_of(session, path: Path) -> dict[str, Any]:
    raw = session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
    if raw is None:
        raise PvbenchError(f"{path}: an ONNX model without pvbench's metadata (export it with pvbench export)")
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise PvbenchError(f"{path}: malformed pvbench metadata ({exc})") from None
    if meta.get("format") != FORMAT:
        raise PvbenchError(f"{path}: pvbench metadata of format {meta.get('format')!r}; this pvbench reads {FORMAT!r}")
    return meta


class OnnxNetwork:
    """An exported network on onnxruntime, called like the torch network.

    ``net(image)`` with ``image`` a ``(N, 3, H, W)`` float tensor returns
    ``{"seg"[, "amodal"], "vertex"[, "conf"]}`` float32 CPU tensors. ``threads``: intra-op
    threads (default: onnxruntime's, one per core).
    """

    def __init__(self, path: str | Path, threads: int | None = None):
        _need_deploy("--runtime onnx")
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise PvbenchError(f"{self.path}: ONNX file not found")
        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = int(threads)
            options.inter_op_num_threads = 1
        if os.environ.get("PVBENCH_ORT_SPIN", "0") != "1":
            # the pool's threads sleep after a run instead of spinning: voting follows on the same cores
            options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:
            raise PvbenchError(f"{self.path}: not a readable ONNX model ({type(exc).__name__}: {str(exc)[:200]})") from None
        self.metadata = _metadata_of(self.session, self.path)
        self.names = tuple(self.metadata["outputs"])
        shape = self.session.get_inputs()[0].shape
        self.fixed_hw = tuple(shape[2:]) if all(isinstance(s, int) for s in shape[2:]) else None
        conf = self.metadata.get("conf_range")
        self.conf_range = tuple(conf) if conf is not None else None

    def __call__(self, image: Tensor) -> dict[str, Tensor]:
        if image.ndim != 4 or image.shape[1] != 3:
            raise PvbenchError(f"{self.path}: network input must be (N, 3, H, W), got {tuple(image.shape)}")
        hw = tuple(int(s) for s in image.shape[2:])
        if self.fixed_hw is not None and hw != self.fixed_hw:
            raise PvbenchError(f"{self.path}: exported for {self.fixed_hw[0]}x{self.fixed_hw[1]} inputs, got "
                               f"{hw[0]}x{hw[1]} (export again without --fixed-size, or give images of that size)")
        x = np.ascontiguousarray(image.detach().cpu().float().numpy())
        outs = self.session.run(list(self.names), {"image": x})
        return {n: torch.from_numpy(o) for n, o in zip(self.names, outs)}


def export_onnx(checkpoint: str | Path, out: str | Path, *, int8: bool = False, calibrate: str | Path | None = None,
                calibration_images: int = 32, fixed_size: tuple[int, int] | None = None, opset: int = OPSET,
                seed: int = 0) -> dict[str, Any]:
    """Export ``checkpoint`` to ``out`` (an ``.onnx`` file); returns the metadata written.

    Args:
        int8: quantise statically with ``calibration_images`` images of the
            dataset ``calibrate`` (a BOP folder; the test split if it has one,
            else train), fed through the torch predictor so that both passes
            see their real inputs.
        fixed_size: ``(H, W)``: a graph for that input size only (onnxruntime
            plans it once); default: any size that is a multiple of 8.

    Nothing is written at ``out`` unless the export succeeds (a temporary
    file is renamed into place).
    """
    _need_deploy("pvbench export")
    import onnx

    from .predict import Predictor

    out = Path(out)
    if not is_onnx_file(out):
        raise PvbenchError(f"--out {out}: expected a file name ending in .onnx")
    if int8 and calibrate is None:
        raise PvbenchError("--int8 needs --calibrate DATASET: images to calibrate the activations' ranges on")
    if fixed_size is not None and any(int(s) < 8 or int(s) % 8 for s in fixed_size):
        raise PvbenchError(f"--fixed-size must be HxW, multiples of 8, got {fixed_size}")
    predictor = Predictor(checkpoint, device="cpu")
    net = predictor.model.eval()
    names = _output_names(net)
    h, w = fixed_size or _example_size(predictor.meta)
    example = torch.zeros(1, 3, int(h), int(w))
    out.parent.mkdir(parents=True, exist_ok=True)
    metadata = build_metadata(predictor, int8, tuple(fixed_size) if fixed_size else None)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        fp32 = Path(tmp) / "fp32.onnx"
        dynamic = None if fixed_size else {"image": {0: "N", 2: "H", 3: "W"}, **{n: {0: "N", 2: "H", 3: "W"} for n in names}}
        wrapper = _Outputs(net, names).eval()
        import warnings

        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # the TorchScript exporter's tracer and deprecation warnings
            # the TorchScript-based exporter: it needs no onnxscript and handles these plain CNNs exactly
            torch.onnx.export(wrapper, (example,), str(fp32), input_names=["image"], output_names=list(names),
                              dynamic_axes=dynamic, opset_version=opset, dynamo=False, do_constant_folding=True)
        model_path = fp32
        if int8:
            model_path = _quantise(fp32, Path(tmp), predictor, Path(calibrate), calibration_images, seed)
        model = onnx.load(str(model_path))
        entry = model.metadata_props.add()
        entry.key, entry.value = METADATA_KEY, json.dumps(metadata)
        model.producer_name = "pvbench"
        onnx.checker.check_model(model)
        part = Path(tmp) / "final.onnx"
        onnx.save(model, str(part))
        os.replace(part, out)
    return metadata


def _calibration_inputs(predictor, dataset: Path, count: int, seed: int) -> list[np.ndarray]:
    """The network inputs the torch predictor builds for ``count`` images of ``dataset`` (every pass)."""
    from pvbench.dataset.images import read_rgb
    from pvbench.dataset.reader import BopDataset

    splits = [s for s in ("test", "train") if (dataset / s).is_dir()]
    if not splits:
        raise PvbenchError(f"--calibrate {dataset}: not a BOP dataset (no test/ or train/ split)")
    source = BopDataset(dataset, splits[0])
    labels = [lab for lab in source.labels if lab.rgb_path is not None]
    if not labels:
        raise PvbenchError(f"--calibrate {dataset}: the {splits[0]} split has no images")
    order = np.random.default_rng(seed).permutation(len(labels))[:count]
    seen: list[np.ndarray] = []
    torch_net = predictor.model

    def recording(x: Tensor):
        seen.append(np.ascontiguousarray(x.detach().cpu().float().numpy()))
        return torch_net(x)

    predictor.model = recording
    try:
        for i in order:
            lab = labels[int(i)]
            predictor.predict(read_rgb(lab.rgb_path), lab.camera)
    finally:
        predictor.model = torch_net
    return seen


def _quantise(fp32: Path, tmp: Path, predictor, dataset: Path, count: int, seed: int) -> Path:
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if not isinstance(count, int) or count < 1:
        raise PvbenchError(f"--calibration-images must be a positive integer, got {count!r}")
    inputs = _calibration_inputs(predictor, dataset, count, seed)

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.items = iter(inputs)

        def get_next(self):
            x = next(self.items, None)
            return None if x is None else {"image": x}

    pre = tmp / "pre.onnx"
    quant_pre_process(str(fp32), str(pre), skip_symbolic_shape=True)
    q = tmp / "int8.onnx"
    quantize_static(str(pre), str(q), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8)
    return q
