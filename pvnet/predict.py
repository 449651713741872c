"""Prediction: image -> network -> voting -> PnP -> pose, with timings.

:class:`Predictor` loads a checkpoint safely (``weights_only``), prepares the
image exactly as training did (:func:`pvbench.pvnet.data.prepare_input`), runs
the network, votes the keypoints with the variant's pixel filter and solves
the pose with uncertainty-driven PnP (or plain PnP). Keypoints and their
covariances are reported in the original image's pixels. A target without an
acceptable pose comes back with ``ok = False`` and the reason.

Example:
    >>> p = Predictor("workspace/models/pvnet-duck-tiny")            # doctest: +SKIP
    >>> [pred.as_dict() for pred in p.predict(rgb, LINEMOD_CAMERA)]   # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from pvbench.dataset.models import ModelSet, open_models
from pvbench.errors import PvbenchError
from pvbench.geometry.camera import Camera
from pvbench.geometry.transforms import make_transform

from .checkpoint import CheckpointMeta, load_model
from .contour import REFINEMENTS, ContourConfig, fit_translation
from .joint import JointConfig, fit_pose, surface_points
from .search import SearchConfig, search_pose
from .crops import CropSpec, apply_affine, crop_affine, invert_affine, projected_diameter, warp_image, warp_labels
from .data import normalize_image, prepare_input
from .pnp import PnPConfig, solve_pnp
from .filters import get_pixel_filter
from .voting import VotingConfig, vote_keypoints


@dataclass
class Prediction:
    """The pose of one object in one image (metres, original-image pixels).

    Attributes:
        name, obj_id: the object.
        ok: the pose passed every check; else ``reason`` says why not.
        R, t: ``(3, 3)``, ``(3,)``: a finite pose in front of the camera, also
            when the reprojection bound did not accept it (None without a pose).
        keypoints: ``(K, 2)`` voted keypoints, NaN where a keypoint has no estimate.
        covariances: ``(K, 2, 2)`` px^2.
        mask: ``(h, w)`` bool predicted object mask at the network's resolution.
        timings_ms: ``prepare``, ``network``, ``voting``, ``pnp`` (and ``refine`` where a refinement runs).
        n_pixels_used: ``(K,)`` pixels that voted for each keypoint (after the pixel filter).
        t_pnp: PnP's translation (``t`` before a refinement; None without a pose).
        refinement: what the pose refinement did (:meth:`ContourFit.as_dict` or
            :meth:`JointFit.as_dict`, with ``kind``), None without one.
        R_pnp: PnP's rotation (``R`` before a ``joint`` refinement; None without a pose).
        crops: a two-stage model's crop placements in pass order, each ``(centre (2,), projected
            diameter)`` in image pixels: the first placed by the whole-image pass (or a prior), each
            later one by the pass before; empty for a whole-image model or where no crop was placed.
    """

    name: str
    obj_id: int
    ok: bool
    reason: str
    R: np.ndarray | None
    t: np.ndarray | None
    keypoints: np.ndarray
    covariances: np.ndarray
    mask: np.ndarray
    timings_ms: dict[str, float] = field(default_factory=dict)
    n_pixels_used: np.ndarray | None = None
    t_pnp: np.ndarray | None = None
    refinement: dict | None = None
    R_pnp: np.ndarray | None = None
    crops: tuple = ()

    @property
    def has_pose(self) -> bool:
        """A pose exists (accepted by PnP's bound or not: every pose is scored)."""
        return self.R is not None and self.t is not None

    @property
    def T_m2c(self) -> np.ndarray | None:
        """``(4, 4)`` model-to-camera pose, ``None`` without a pose."""
        return make_transform(self.R, self.t) if self.has_pose else None

    def as_dict(self) -> dict:
        """JSON-ready values."""

        def clean(a):
            return None if a is None else np.where(np.isfinite(a), a, np.nan).tolist()

        return {
            "object": self.name, "obj_id": self.obj_id, "pose_found": self.has_pose, "pose_accepted": self.ok,
            "reason": self.reason,
            "R": clean(self.R), "t_m": clean(self.t), "keypoints_2d": clean(self.keypoints),
            "keypoint_covariances_px2": clean(self.covariances), "timings_ms": self.timings_ms,
            "voting_pixels": None if self.n_pixels_used is None else [int(n) for n in self.n_pixels_used],
            "t_pnp_m": clean(self.t_pnp), "R_pnp": clean(self.R_pnp), "refinement": self.refinement,
            "crops": [{"centre_px": clean(np.asarray(c, np.float64)), "diameter_px": float(d)} for c, d in self.crops],
        }


def _split_object(outputs: dict, c: int, k: int, num_classes: int) -> dict:
    """Single-object outputs (2-channel seg) of object ``c`` from a C-object network."""
    seg = outputs["seg"][0]
    if num_classes == 1:
        one = {"seg": seg}
    else:
        others = torch.cat([seg[: c + 1], seg[c + 2 :]], dim=0).amax(dim=0, keepdim=True)
        one = {"seg": torch.cat([others, seg[c + 1 : c + 2]], dim=0)}
    one["vertex"] = outputs["vertex"][0, 2 * k * c : 2 * k * (c + 1)]
    if "amodal" in outputs:
        one["amodal"] = outputs["amodal"][0, c]
    if "conf" in outputs:
        one["conf"] = outputs["conf"][0, k * c : k * (c + 1)]
    return one


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


#: what runs the network: torch (checkpoints) or onnxruntime (files of ``pvbench export``)
RUNTIMES = ("torch", "onnx")


class Predictor:
    """A trained model ready to predict poses.

    Args:
        checkpoint: ``checkpoint.pt`` or its folder.
        device: ``"cpu"``, ``"cuda"``; default CUDA when available.
        models: where the objects' 3D keypoints come from; default: the
            training set's ``models/`` when it still exists, else the bundled models.
        voting, pnp: settings; ``method``: ``"uncertainty"`` or ``"plain"`` PnP.
        seed: voting's seed (each call reseeds, so results do not depend on call order).
        pixel_filter: vote with this registered pixel filter (``plain``,
            ``pvnet-vc``, ``cos-pvnet``) instead of the variant's own; a filter
            that needs a ``conf`` output the network lacks is refused.
        also_filters: further filters :meth:`predict_all` votes with on the
            same network outputs (ablations); the main filter and those the
            network cannot feed (no ``conf``) are left out.
        pipeline: ``"auto"`` (a model trained on object-centric crops runs in
            two stages, any other on the whole image), ``"two-stage"`` or
            ``"full"`` (one pass over the whole image at the model's input scale).
        runtime: ``"torch"`` (``checkpoint`` is a checkpoint) or ``"onnx"``
            (``checkpoint`` is an ``.onnx`` file of ``pvbench export``, run by
            onnxruntime on the CPU; its metadata gives the settings and the
            keypoints). Voting and PnP are the same for both.
        threads: onnxruntime's intra-op threads (default: one per core).
        precision: ``"fp32"``, or ``"bf16"`` (torch: the network under bf16 autocast, as training runs it).
        first_pass_scale: the whole-image pass's input scale in two-stage mode
            (default: the model's, at which training objects have their crop
            size); smaller is faster, as the crops still run at the training scale.
        second_passes: crops per object in two-stage mode, each placed by the
            previous pass (1: the first pass places the only crop; the
            default 2 re-centres it on the first crop's pose, which lowered
            the keypoint error and doubled ADD on the recipe's probe, see
            docs/results.md).
        first_pass_mask: which of the whole-image pass's object pixels vote
            for the crop's placement in two-stage mode: ``"all"``;
            ``"largest"``, the largest 8-connected region of the predicted
            mask; ``"voted"``, of its four largest regions the one whose
            pixels' vectors agree most (the largest sum of voting inliers over
            the keypoints); or ``"verified"``, a crop for each of those four
            regions and the one whose own pass votes most consistently (the
            same sum; up to three more network passes). False positives
            elsewhere in a cluttered scene then do not move the crop. The
            crop passes always vote with their whole mask.
        refine: ``"none"`` (PnP's pose); ``"contour"``: a two-stage
            model's translation refined by the last crop's predicted mask
            outline (:mod:`pvbench.pvnet.contour`, settings ``contour``), the
            rotation staying PnP's; ``"joint"``: rotation and translation
            fitted to the voted keypoints and that outline together, then
            the contour fit again (:mod:`pvbench.pvnet.joint`, settings
            ``joint``); ``"search"``: the joint fit, then joint fits from
            other rotations, the pose kept whose silhouette agrees best with
            the predicted mask (:mod:`pvbench.pvnet.search`, settings
            ``search``). PnP's pose is kept in ``Prediction.R_pnp`` / ``t_pnp``.
        choice_mask: the mask the rotation search's choice scores its candidates
            against: ``"auto"`` (the network's amodal mask where it predicts one,
            ``--amodal``, else its visible mask), ``"visible"`` or ``"amodal"``
            (refused for a network without that output). The fits always follow
            the visible mask's outline.

    Two stages (:mod:`pvbench.pvnet.crops`): the first pass runs on the whole
    image at the model's input scale and votes with the main filter; each
    object's centre (its voted centre keypoint, else the centroid of its mask)
    and projected diameter (from the first pose's depth, else 1.1 x the larger
    side of its mask's box) place a crop at the training scale; a pass on that
    crop places the next one the same way (``second_passes``), and the last
    gives the keypoints, the pose and the mask (warped back into the image).
    Every filter votes on the same last-pass outputs.
    """

    def __init__(self, checkpoint: str | Path, device: str | None = None, models: ModelSet | None = None,
                 voting: VotingConfig = VotingConfig(), pnp: PnPConfig = PnPConfig(),
                 method: str = "uncertainty", seed: int = 0, pixel_filter: str | None = None,
                 also_filters: tuple[str, ...] = (), pipeline: str = "auto", second_passes: int = 2,
                 runtime: str = "torch", threads: int | None = None, precision: str = "fp32",
                 first_pass_scale: float | None = None, first_pass_mask: str = "all", refine: str = "none",
                 contour: ContourConfig = ContourConfig(), joint: JointConfig = JointConfig(),
                 search: SearchConfig = SearchConfig(), choice_mask: str = "auto"):
        from .export import is_onnx_file

        if runtime not in RUNTIMES:
            raise PvbenchError(f"unknown runtime '{runtime}'; known: {', '.join(RUNTIMES)}")
        self.runtime = runtime
        if precision not in ("fp32", "bf16") or (precision == "bf16" and runtime != "torch"):
            raise PvbenchError(f"precision must be fp32, or bf16 with the torch runtime; got {precision!r} ({runtime})")
        self.precision = precision
        exported = {}
        if runtime == "onnx":
            if not is_onnx_file(checkpoint):
                raise PvbenchError(f"{checkpoint}: --runtime onnx needs an exported .onnx file "
                                   f"(pvbench export --checkpoint MODEL_DIR --out model.onnx)")
            if device not in (None, "cpu"):
                raise PvbenchError(f"--runtime onnx runs on the CPU, not on {device!r}")
            from .export import OnnxNetwork

            self.device = torch.device("cpu")
            self.model = OnnxNetwork(checkpoint, threads=threads)
            exported = self.model.metadata
            self.meta = CheckpointMeta.from_dict(exported["meta"], checkpoint)
        else:
            if is_onnx_file(checkpoint):
                raise PvbenchError(f"{checkpoint}: an ONNX export; run it with --runtime onnx (torch reads checkpoint.pt "
                                   f"or its model folder)")
            self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
            self.model, self.meta = load_model(checkpoint, device=self.device)
        self.checkpoint = Path(checkpoint)
        self.voting, self.pnp, self.method, self.seed = voting, pnp, method, seed
        self.filter = get_pixel_filter(pixel_filter or self.meta.variant)
        if self.filter.needs_conf and getattr(self.model, "conf_range", None) is None:
            raise PvbenchError(f"{checkpoint}: pixel filter '{self.filter.name}' needs the 'conf' output, "
                               f"which a '{self.meta.variant}' network does not have")
        has_conf = getattr(self.model, "conf_range", None) is not None
        extra = [get_pixel_filter(n) for n in dict.fromkeys(also_filters)]
        #: the filters :meth:`predict_all` votes with, the main one first
        self.filters = (self.filter, *(f for f in extra if f.name != self.filter.name and (has_conf or not f.needs_conf)))
        crop = self.meta.train_config.get("object_crop")
        if pipeline not in PIPELINES:
            raise PvbenchError(f"unknown pipeline '{pipeline}'; known: {', '.join(PIPELINES)}")
        if pipeline == "two-stage" and not crop:
            raise PvbenchError(f"{checkpoint}: pipeline 'two-stage' needs a model trained on object-centric crops "
                               f"(pvbench train --object-crop SIDE)")
        #: the crop of the second pass, or None for one whole-image pass
        self.crop = CropSpec.from_dict(crop) if crop and pipeline != "full" else None
        self.pipeline = "two-stage" if self.crop is not None else "full"
        if not isinstance(second_passes, int) or second_passes < 1:
            raise PvbenchError(f"second_passes must be a positive integer, got {second_passes!r}")
        self.second_passes = second_passes
        if first_pass_mask not in FIRST_PASS_MASKS:
            raise PvbenchError(f"unknown first_pass_mask {first_pass_mask!r}; known: {', '.join(FIRST_PASS_MASKS)}")
        self.first_pass_mask = first_pass_mask
        if refine not in REFINEMENTS:
            raise PvbenchError(f"unknown refine {refine!r}; known: {', '.join(REFINEMENTS)}")
        if refine != "none" and self.crop is None:
            raise PvbenchError(f"{checkpoint}: refine '{refine}' fits the outline of a second-pass crop's mask; it needs "
                               f"the two-stage pipeline of a model trained on object-centric crops (--object-crop)")
        self.refine, self.contour, self.joint, self.search = refine, contour, joint, search
        outputs = exported["outputs"] if exported else getattr(self.model, "output_names", ())
        if choice_mask not in CHOICE_MASKS:
            raise PvbenchError(f"unknown choice_mask {choice_mask!r}; known: {', '.join(CHOICE_MASKS)}")
        if choice_mask == "amodal" and "amodal" not in outputs:
            raise PvbenchError(f"{checkpoint}: choice_mask 'amodal' needs a network that predicts amodal masks "
                               f"(pvbench train --amodal)")
        #: the rotation search chooses by the amodal mask (else by the visible one)
        self.choice_amodal = "amodal" in outputs and choice_mask != "visible"
        self._surfaces: dict[int, np.ndarray] = {}
        #: the whole-image pass's input (the model's own scale unless ``first_pass_scale`` is given)
        self.first_input = self.meta.input
        if first_pass_scale is not None:
            if self.crop is None:
                raise PvbenchError("first_pass_scale sets the whole-image pass of a two-stage model; this model runs "
                                   "in one pass at the scale it was trained at")
            if not (isinstance(first_pass_scale, (int, float)) and 0.05 <= first_pass_scale <= 2.0):
                raise PvbenchError(f"first_pass_scale must be in [0.05, 2], got {first_pass_scale!r}")
            self.first_input = dataclasses.replace(self.meta.input, input_scale=float(first_pass_scale))
        self.models = models or _training_models(self.meta)
        k = self.meta.num_keypoints
        #: per object id: 3D keypoints (K, 3), diameter, and the 3D box's corners (8, 3) for overlays
        self.keypoints_3d, self.diameters, self.corners = {}, {}, {}
        for ref in self.meta.objects:
            if exported and models is None:  # the export carries its keypoints: no model set needed
                self.keypoints_3d[ref.id] = np.asarray(exported["keypoints_3d"][str(ref.id)], dtype=np.float64)
                self.diameters[ref.id] = float(exported["diameters"][str(ref.id)])
                self.corners[ref.id] = np.asarray(exported["box_corners"][str(ref.id)], dtype=np.float64)
                continue
            if ref.id not in self.models:
                raise PvbenchError(f"{checkpoint}: object {ref.name} (id {ref.id}) is not in the model set ({self.models.describe()})")
            self.keypoints_3d[ref.id] = self.models.keypoints(ref.id, k - 1)
            self.diameters[ref.id] = self.models.info(ref.id).diameter
            self.corners[ref.id] = np.asarray(self.models.mesh(ref.id).corners, dtype=np.float64)
        if self.refine != "none":  # the fit rasterises each object's mesh: fail now, not at the first image
            for ref in self.meta.objects:
                try:
                    mesh = self.models.mesh(ref.id)
                except PvbenchError as exc:
                    raise PvbenchError(f"{checkpoint}: refine '{self.refine}' needs the mesh of {ref.name}: {exc}") from None
                if self.refine in ("joint", "search"):
                    self._surfaces[ref.id] = surface_points(mesh.vertices, mesh.faces, joint.samples)

    @property
    def variant(self) -> str:
        return self.meta.variant

    @property
    def label(self) -> str:
        """The method label of this predictor in results and tables (:func:`method_label`)."""
        return self.label_for(self.filter.name)

    def label_for(self, pixel_filter: str, stage: str | None = None) -> str:
        """The method label of this model voted with ``pixel_filter``, for the poses of refinement ``stage``
        (None: the predictor's own ``refine``; ``"none"``: PnP's poses; ``"contour"`` under ``joint``: the
        joint fit's first stage)."""
        stage = self.refine if stage is None else stage
        label = method_label(self.meta.variant, str(self.meta.train_config.get("strategy", "full")), pixel_filter,
                             bool(self.meta.model_config.get("amodal", False)))
        own = "two-stage" if self.meta.train_config.get("object_crop") else "full"
        label = label if self.pipeline == own else f"{label}:{self.pipeline}"
        if self.first_input.input_scale != self.meta.input.input_scale:
            label += f":first{self.first_input.input_scale:g}"
        if self.pipeline == "two-stage" and self.first_pass_mask != "all":
            label += f":first-{self.first_pass_mask}"
        if stage != "none":
            label += f":{stage}"
            if stage == "search" and self.meta.model_config.get("amodal") and not self.choice_amodal:
                label += ":visible-choice"  # an amodal network's search choosing by its visible mask
        if self.runtime == "onnx":
            label += ":onnx-int8" if self.model.metadata.get("int8") else ":onnx"
        elif self.precision == "bf16":
            label += ":bf16"
        return label

    def predict(self, rgb: np.ndarray, camera: Camera, prior: dict[int, np.ndarray] | None = None) -> list[Prediction]:
        """Poses of the model's objects in ``rgb`` (H, W, 3) uint8, taken with ``camera``.

        ``prior``: ``{obj_id: (4, 4) T_m2c}``, a pose expected for an object (a
        tracker's prediction from earlier frames). A two-stage model then places
        that object's first crop from it instead of from a whole-image pass, which
        runs only for objects without a usable prior (none, behind the camera, or
        centred outside the image). Tracking this way costs the crop passes only.
        """
        return self.predict_all(rgb, camera, self.filters[:1], prior=prior)[self.filter.name]

    @torch.inference_mode()
    def predict_all(self, rgb: np.ndarray, camera: Camera, filters: tuple | None = None,
                    prior: dict[int, np.ndarray] | None = None) -> dict[str, list[Prediction]]:
        """``{filter name: poses}`` for each of ``filters`` (default :attr:`filters`), from one network run.

        Each prediction's ``timings_ms`` holds the shared preparation and
        network times and its own filter's voting and PnP times. ``prior``: as
        :meth:`predict`.
        """
        if (rgb.shape[1], rgb.shape[0]) != (camera.width, camera.height):
            raise PvbenchError(f"image is {rgb.shape[1]}x{rgb.shape[0]} but the camera is {camera.width}x{camera.height}")
        if prior and self.crop is None:
            raise PvbenchError(f"{self.checkpoint}: a pose prior places crops; it needs a two-stage model "
                               f"(trained with --object-crop)")
        placed = {}
        for c, ref in enumerate(self.meta.objects):
            T = (prior or {}).get(ref.id)
            place = self._prior_placement(np.asarray(T, np.float64), camera, ref.id) if T is not None else None
            if place is not None:
                placed[c] = place
        shared = {"prepare": 0.0, "network": 0.0}
        k = self.meta.num_keypoints
        if len(placed) < self.meta.num_classes:
            t0 = time.perf_counter()
            prep = prepare_input(rgb, self.first_input, self.device)
            t1 = time.perf_counter()
            raw = self._network(prep.image)
            outputs = {name: prep.unpad(v) for name, v in raw.items()}
            _sync(self.device)
            t2 = time.perf_counter()
            shared = {"prepare": 1000 * (t1 - t0), "network": 1000 * (t2 - t1)}
            views = [_View(_split_object(outputs, c, k, self.meta.num_classes), prep.to_original,
                           np.array([prep.original_hw[1] / prep.input_hw[1], prep.original_hw[0] / prep.input_hw[0]]),
                           None) for c in range(self.meta.num_classes)]
        else:
            views = [_View({}, None, np.ones(2), "placed by the prior") for _ in range(self.meta.num_classes)]
        if self.crop is not None:
            for i in range(self.second_passes):  # each pass is placed by the previous one (the first: by a prior)
                views = [self._crop_view(rgb, c, placed[c], shared) if i == 0 and c in placed
                         else view if view.failed else self._second_pass(rgb, camera, c, view, shared)
                         for c, view in enumerate(views)]
        return {f.name: self._poses(views, camera, f, shared) for f in (filters or self.filters)}

    def _network(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """The network's float32 outputs on ``x`` (under bf16 autocast for ``precision="bf16"``)."""
        if self.precision == "bf16":
            with torch.autocast(self.device.type, dtype=torch.bfloat16):
                return {k: v.float() for k, v in self.model(x).items()}
        return self.model(x)

    def _vote_and_solve(self, view: _View, obj_id: int, camera: Camera, flt, mask: torch.Tensor | None = None):
        """``(mask, votes, keypoints, covariances, pose, (voting ms, pnp ms))``; keypoints and covariances in image pixels.

        ``mask``: the pixels that vote (default: the view's predicted mask).
        """
        if mask is None:
            mask = view.outputs["seg"][1] > view.outputs["seg"][0]
        gen = torch.Generator(device="cpu").manual_seed(self.seed)
        ta = time.perf_counter()
        votes = vote_keypoints(mask, view.outputs["vertex"], view.outputs.get("conf") if flt.needs_conf else None,
                               self.voting, gen, variant=flt)
        tb = time.perf_counter()
        # PnP in the original image's pixels and K (the acceptance bound is in those pixels)
        kps = view.to_original(votes.mean)
        cov = votes.cov.detach().cpu().double().numpy() * np.outer(view.scale, view.scale)[None]
        pose = solve_pnp(self.keypoints_3d[obj_id], kps, camera.K, cov=cov, valid=votes.valid.cpu().numpy(),
                         method=self.method, config=self.pnp)
        tc = time.perf_counter()
        return mask, votes, kps, cov, pose, (1000 * (tb - ta), 1000 * (tc - tb))

    def _second_pass(self, rgb: np.ndarray, camera: Camera, c: int, first: _View, shared: dict[str, float]) -> _View:
        """The crop around object ``c`` placed by the first pass, and the network's outputs on it."""
        ta = time.perf_counter()
        ref = self.meta.objects[c]
        candidates = [None]
        if self.first_pass_mask != "all" and first.crop_to_image is None:
            seg = first.outputs["seg"]
            candidates = mask_regions(seg[1] > seg[0], 1 if self.first_pass_mask == "largest" else 4)
        solved = [self._vote_and_solve(first, ref.id, camera, self.filter, region) for region in candidates]
        if self.first_pass_mask == "voted":
            solved = [max(solved, key=lambda r: float(r[1].inlier_counts.sum()))]
        places = [_crop_placement(mask.cpu().numpy(), votes.valid.cpu().numpy(), kps, pose, camera,
                                  self.diameters[ref.id], first.scale, first.to_original)
                  for mask, votes, kps, _, pose, _ in solved]
        places = [pl for pl in places if pl is not None]
        tb = time.perf_counter()
        shared["first_pass_voting"] = shared.get("first_pass_voting", 0.0) + 1000 * (tb - ta)
        if not places:
            return dataclasses.replace(first, failed="the first pass found no object pixel")
        views = [self._crop_view(rgb, c, pl, shared, first.placements) for pl in places]
        if len(views) == 1:
            return views[0]
        # "verified": the crop whose own pass votes most consistently (its pixels at the training scale)
        tc = time.perf_counter()
        scores = [float(self._vote_and_solve(v, ref.id, camera, self.filter)[1].inlier_counts.sum()) for v in views]
        shared["first_pass_voting"] += 1000 * (time.perf_counter() - tc)
        return views[int(np.argmax(scores))]

    def _prior_placement(self, T: np.ndarray, camera: Camera, obj_id: int) -> tuple[np.ndarray, float] | None:
        """``(centre, projected diameter)`` of a prior pose, or None when it is no use (behind, outside)."""
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise PvbenchError(f"a pose prior must be a finite 4x4 matrix, got shape {T.shape}")
        X = T[:3, :3] @ self.keypoints_3d[obj_id][0] + T[:3, 3]
        if X[2] <= 1e-3:
            return None
        u = camera.K[0, 0] * X[0] / X[2] + camera.K[0, 2]
        v = camera.K[1, 1] * X[1] / X[2] + camera.K[1, 2]
        if not (0 <= u < camera.width and 0 <= v < camera.height):
            return None
        return np.array([u, v]), projected_diameter(camera.K, self.diameters[obj_id], float(X[2]))

    def _crop_view(self, rgb: np.ndarray, c: int, place: tuple[np.ndarray, float], shared: dict[str, float],
                   history: tuple = ()) -> _View:
        """The network's outputs on the crop of object ``c`` at ``place`` = ``(centre, projected diameter)``
        (``history``: the placements of the crops before it)."""
        tb = time.perf_counter()
        m, s = crop_affine(place[0], place[1], self.crop)
        patch = warp_image(rgb, m, s, self.crop.size, self.meta.input.fill_rgb())
        x = normalize_image(patch, self.meta.input)[None].to(self.device)
        if self.device.type == "cpu":
            x = x.contiguous(memory_format=torch.channels_last)
        tc = time.perf_counter()
        raw = self._network(x)
        _sync(self.device)
        td = time.perf_counter()
        shared["prepare"] += 1000 * (tc - tb)
        shared["network"] += 1000 * (td - tc)
        inv = invert_affine(m)
        return _View(_split_object(raw, c, self.meta.num_keypoints, self.meta.num_classes),
                     lambda p, inv=inv: apply_affine(_numpy(p), inv), np.array([1.0 / s, 1.0 / s]), None,
                     crop_to_image=inv, image_hw=rgb.shape[:2],
                     placements=(*history, (np.asarray(place[0], np.float64).copy(), float(place[1]))))

    def _refine_time(self, ms: float) -> dict[str, float]:
        """``{"refine": ms}`` for a refining predictor (its predictions' timings), else nothing."""
        return {"refine": ms} if self.refine != "none" else {}

    def _poses(self, views: list[_View], camera: Camera, flt, shared: dict[str, float]) -> list[Prediction]:
        """Vote with ``flt`` and solve PnP for every object (one view each)."""
        out = []
        k = self.meta.num_keypoints
        for c, ref in enumerate(self.meta.objects):
            view = views[c]
            if view.failed:
                out.append(Prediction(ref.name, ref.id, False, view.failed, None, None, np.full((k, 2), np.nan),
                                      np.full((k, 2, 2), np.nan), np.zeros((camera.height, camera.width), bool),
                                      {**shared, "voting": 0.0, "pnp": 0.0, **self._refine_time(0.0)},
                                      np.zeros(k, np.int64), crops=view.placements))
                continue
            mask, votes, kps, cov, pose, (t_vote, t_pnp) = self._vote_and_solve(view, ref.id, camera, flt)
            if not pose.ok and votes.reason and pose.n_keypoints < self.pnp.min_keypoints:
                pose = dataclasses.replace(pose, reason=f"{pose.reason}; {votes.reason}")
            mask_np = mask.cpu().numpy()
            if view.crop_to_image is not None:  # the crop's mask, back in the image
                mask_np = warp_labels(mask_np.astype(np.uint8), view.crop_to_image, 0,
                                      size_wh=(camera.width, camera.height)) > 0
            R_fit, t_fit, refinement, t_refine = pose.R, pose.t, None, 0.0
            if self.refine != "none" and pose.R is not None and view.crop_to_image is not None:
                ta = time.perf_counter()
                mesh = self.models.mesh(ref.id)
                seg = view.outputs["seg"].detach().float().cpu()
                logit = seg[1] - seg[0]
                to_view = invert_affine(view.crop_to_image)
                if self.refine in ("joint", "search"):
                    fit = fit_pose(pose.R, pose.t, camera.K, to_view, logit, mesh.vertices, mesh.faces,
                                   self.keypoints_3d[ref.id], kps, cov, self.contour, self.joint,
                                   self._surfaces[ref.id], self.pnp)
                    if self.refine == "search":
                        fit = search_pose(fit, 1000 * (time.perf_counter() - ta), camera.K, to_view, logit,
                                          mesh.vertices, mesh.faces, self.keypoints_3d[ref.id], kps, cov,
                                          self.contour, self.joint, self._surfaces[ref.id], self.pnp, self.search,
                                          view.outputs["amodal"].detach().float().cpu() if self.choice_amodal else None)
                    R_fit = fit.R
                else:
                    fit = fit_translation(pose.R, pose.t, camera.K, to_view, logit,
                                          mesh.vertices, mesh.faces, self.contour)
                amodal = self.choice_amodal and self.refine == "search"
                refinement = {"kind": self.refine, **({"choice_mask": "amodal"} if amodal else {}), **fit.as_dict()}
                t_fit, t_refine = fit.t, 1000 * (time.perf_counter() - ta)
            out.append(Prediction(
                ref.name, ref.id, bool(pose.ok), pose.reason if not pose.ok else "", R_fit, t_fit, kps, cov,
                mask_np, {**shared, "voting": t_vote, "pnp": t_pnp, **self._refine_time(t_refine)},
                votes.n_pixels_used.cpu().numpy(),
                pose.t, refinement, pose.R, view.placements,
            ))
        return out


@dataclass
class _View:
    """One object's network outputs and how their pixels map to the image's.

    Attributes:
        outputs: ``seg`` (2, h, w), ``vertex``, optional ``conf`` of the object.
        to_original: points in the outputs' pixels -> image pixels.
        scale: ``(sx, sy)`` image pixels per output pixel (for covariances).
        failed: why there is no estimate (None when there are outputs to vote on).
        crop_to_image: the 2x3 map of a second-pass crop back to the image (None: whole image).
        image_hw: the image's size.
        placements: the ``(centre, projected diameter)`` of this crop and of the crops before it, first first.
    """

    outputs: dict
    to_original: object
    scale: np.ndarray
    failed: str | None
    crop_to_image: np.ndarray | None = None
    image_hw: tuple[int, int] | None = None
    placements: tuple = ()


def _numpy(points) -> np.ndarray:
    return points.detach().cpu().double().numpy() if isinstance(points, torch.Tensor) else np.asarray(points, np.float64)


def _crop_placement(mask: np.ndarray, valid: np.ndarray, keypoints: np.ndarray, pose, camera: Camera,
                    diameter: float, scale: np.ndarray, to_original=None) -> tuple[np.ndarray, float] | None:
    """``(centre, projected diameter)`` in image pixels from a first pass, or None without an object pixel.

    Centre: the voted centre keypoint (row 0) when it has an estimate, else the
    mask's centroid. Diameter: from the first pose's depth when there is a pose
    in front of the camera, else 1.1 x the larger side of the mask's box.
    ``scale``: image pixels per mask pixel; ``to_original``: mask pixels ->
    image pixels (default: the whole-image map at ``scale``).
    """
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    if valid[0] and np.all(np.isfinite(keypoints[0])):
        centre = keypoints[0]
    else:
        c = np.array([[xs.mean(), ys.mean()]])
        centre = (to_original(c) if to_original is not None else (c + 0.5) * scale - 0.5)[0]
    if pose.t is not None and np.isfinite(pose.t[2]) and pose.t[2] > 0:
        extent = projected_diameter(camera.K, diameter, float(pose.t[2]))
    else:
        extent = 1.1 * max((xs.max() - xs.min() + 1) * scale[0], (ys.max() - ys.min() + 1) * scale[1])
    return np.asarray(centre, np.float64), float(extent)


PIPELINES = ("auto", "two-stage", "full")
#: which object pixels of a two-stage model's whole-image pass place its crop
FIRST_PASS_MASKS = ("all", "largest", "voted", "verified")
#: the masks the rotation search can choose by (:class:`Predictor`'s ``choice_mask``)
CHOICE_MASKS = ("auto", "visible", "amodal")


def mask_regions(mask: torch.Tensor, limit: int) -> list[torch.Tensor]:
    """The ``limit`` largest 8-connected regions of a boolean ``(H, W)`` mask, largest first.

    ``[mask]`` itself when it has at most one region (an empty mask included).
    """
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.cpu().numpy().astype(np.uint8), connectivity=8)
    if n <= 2:  # the background and at most one region
        return [mask]
    order = 1 + np.argsort(-stats[1:, cv2.CC_STAT_AREA], kind="stable")[:limit]
    return [torch.from_numpy(labels == i).to(mask.device) for i in order]


def method_label(variant: str, strategy: str, pixel_filter: str, amodal: bool = False) -> str:
    """``variant``, plus ``+strategy`` when trained otherwise than the variant's own
    way (``pvnet+vc-head``: the control that gets pvnet-vc's extra last-layer
    training), plus ``+amodal`` for a network that also predicts amodal masks
    (``--amodal``), plus ``/filter`` when voting with another filter than the
    variant's own (``pvnet-vc/plain``)."""
    from .registry import get_variant

    entry = get_variant(variant)
    label = variant if strategy == entry.strategy else f"{variant}+{strategy}"
    if amodal:
        label += "+amodal"
    own = get_pixel_filter(variant).name
    return label if pixel_filter == own else f"{label}/{pixel_filter}"


def _training_models(meta: CheckpointMeta) -> ModelSet:
    root = meta.data.get("root")
    if isinstance(root, list):  # trained on several datasets: their models are the same
        root = root[0] if root else None
    if root:
        for name in ("models", "models_eval"):
            folder = Path(root) / name
            if (folder / "models_info.json").is_file():
                return ModelSet.load(folder)
    return open_models()
