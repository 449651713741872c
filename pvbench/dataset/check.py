"""Dataset checks: files, intrinsics, units, keypoints and masks against the models.

Custom datasets often score ADD = 0 silently because of a wrong K, wrong units
or keypoints of the wrong object. :func:`check_dataset` reprojects every label
and compares it with the stored masks and keypoints, and says what is wrong,
naming the file and field.

Checks per target (errors unless noted):

* the object id is in the model set; ``R`` is a rotation; ``t_z > 0``;
* units: ``|t|`` smaller than half the model's diameter means the pose is in
  metres where BOP expects millimetres; a model diameter under 1 mm or over
  5 m is a model unit error;
* the model silhouette reprojected with the stored pose and K agrees with the
  full ``mask`` (IoU >= ``min_iou``);
* ``mask_visib`` lies inside ``mask``; ``scene_gt_info`` counts agree with the masks;
* stored 2D keypoints equal the reprojection of the model's 3D keypoints
  (within ``kp_tol`` px); when they do not, the objects whose keypoints they
  do match are named;
* depth (when present): the median visible depth is within a factor of 2 of
  ``t_z``, else the depth scale is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pvbench.dataset.labels import ImageLabel, Sample, TargetLabel, mask_name, scene_dir
from pvbench.dataset.models import ModelSet, plausible_diameter_problem
from pvbench.dataset.reader import BopDataset
from pvbench.errors import MeshError, PvbenchError
from pvbench.geometry.camera import project_points
from pvbench.geometry.raster import mask_iou, rasterize_silhouette
from pvbench.geometry.transforms import is_rotation


@dataclass
class Finding:
    """One problem: the file (and field) it concerns and what is wrong."""

    severity: str  # "error" | "warning"
    path: str
    message: str
    field: str | None = None

    def __str__(self) -> str:
        where = self.path + (f": field '{self.field}'" if self.field else "")
        return f"{self.severity}: {where}: {self.message}"


@dataclass
class CheckReport:
    """Result of :func:`check_dataset`."""

    root: Path
    split: str
    images: int = 0
    targets: int = 0
    findings: list[Finding] = field(default_factory=list)
    ious: list[float] = field(default_factory=list)
    kp_errors: list[float] = field(default_factory=list)
    plain_bop: bool = False

    @property
    def errors(self) -> list[Finding]:
        return [f for f in self.findings if f.severity == "error"]

    @property
    def warnings(self) -> list[Finding]:
        return [f for f in self.findings if f.severity == "warning"]

    @property
    def ok(self) -> bool:
        return not self.errors

    def error(self, path, message, field=None) -> None:
        self.findings.append(Finding("error", str(path), message, field))

    def warn(self, path, message, field=None) -> None:
        self.findings.append(Finding("warning", str(path), message, field))

    def summary(self, max_lines: int = 20) -> str:
        """A short human-readable report."""
        lines = [
            f"pvbench check {self.root} (split {self.split}): {self.images} images, {self.targets} targets"
            + (" (plain BOP: no pvbench files)" if self.plain_bop else "")
        ]
        if self.ious:
            lines.append(
                f"  mask vs reprojected model IoU: median {np.median(self.ious):.4f}, min {min(self.ious):.4f}"
            )
        if self.kp_errors:
            lines.append(f"  stored vs reprojected keypoints: max error {max(self.kp_errors):.2e} px")
        for f in self.findings[:max_lines]:
            lines.append(f"  {f}")
        if len(self.findings) > max_lines:
            lines.append(f"  ... and {len(self.findings) - max_lines} more")
        lines.append(
            f"{'OK' if self.ok else 'FAILED'}: {len(self.errors)} errors, {len(self.warnings)} warnings"
        )
        return "\n".join(lines)


@dataclass(frozen=True)
class CheckConfig:
    """Thresholds of :func:`check_dataset`."""

    min_iou: float = 0.9
    kp_tol: float = 1e-3
    max_images: int | None = None
    num_keypoints: int = 8


def check_dataset(root: str | Path, split: str | None = None, config: CheckConfig = CheckConfig()) -> CheckReport:
    """Check every image of a split (or ``max_images`` evenly spaced ones)."""
    ds = BopDataset(root, split)
    report = CheckReport(Path(root), ds.split, plain_bop=ds.manifest is None)
    usable = _check_models(ds.models, report)
    labels = ds.labels
    if config.max_images is not None and len(labels) > config.max_images:
        idx = np.linspace(0, len(labels) - 1, config.max_images).round().astype(int)
        labels = [labels[i] for i in idx]
    for lab in labels:
        _check_image(ds, lab, usable, report, config)
    return report


def _check_models(models: ModelSet, report: CheckReport) -> set[int]:
    usable = set()
    folder = models.folder or Path("<models>")
    for obj_id, info in models.infos.items():
        try:
            mesh = models.mesh(obj_id)
        except (MeshError, PvbenchError) as exc:
            report.error(folder / f"obj_{obj_id:06d}.ply", str(exc))
            continue
        problem = plausible_diameter_problem(mesh.diameter)
        if problem:
            report.error(folder / f"obj_{obj_id:06d}.ply", f"{info.name}: {problem}")
            continue
        if abs(info.diameter - mesh.diameter) > 0.01 * mesh.diameter:
            report.warn(
                folder / "models_info.json",
                f"diameter {info.diameter * 1000:.2f} mm differs from the mesh's {mesh.diameter * 1000:.2f} mm",
                f"{obj_id}.diameter",
            )
        usable.add(obj_id)
    return usable


def _check_image(ds: BopDataset, lab: ImageLabel, usable: set[int], report: CheckReport, cfg: CheckConfig) -> None:
    report.images += 1
    sdir = scene_dir(ds.root, lab.split, lab.scene_id)
    cam_file = sdir / "scene_camera.json"
    for problem in lab.camera.validate():
        report.error(cam_file, problem, f"{lab.im_id}.cam_K")
    if not 1e-3 <= lab.depth_scale <= 100:
        report.error(cam_file, f"depth_scale {lab.depth_scale} is implausible (expected 0.001 to 100 mm per unit)", f"{lab.im_id}.depth_scale")
    try:
        sample = ds.load(lab)
    except PvbenchError as exc:
        report.error(getattr(exc, "path", sdir), str(exc).split(": ", 1)[-1] if hasattr(exc, "path") else str(exc))
        return
    h, w = sample.rgb.shape[:2]
    if (w, h) != (lab.camera.width, lab.camera.height):
        report.error(lab.rgb_path, f"image is {w}x{h} but the camera says {lab.camera.width}x{lab.camera.height}")
        return
    for gt_id, t in enumerate(lab.targets):
        report.targets += 1
        _check_target(ds, sample, gt_id, t, usable, report, cfg, sdir)


def _check_target(ds, sample: Sample, gt_id: int, t: TargetLabel, usable, report: CheckReport, cfg: CheckConfig, sdir: Path) -> None:
    lab = sample.label
    gt_file, f = sdir / "scene_gt.json", f"{lab.im_id}[{gt_id}]"
    if t.obj_id not in ds.models:
        report.error(gt_file, f"object id {t.obj_id} has no model ({ds.models.describe()})", f"{f}.obj_id")
        return
    if t.obj_id not in usable:
        return
    name = ds.models.info(t.obj_id).name
    mesh = ds.models.mesh(t.obj_id)
    if not is_rotation(t.T_m2c[:3, :3], atol=1e-4):
        report.error(gt_file, "cam_R_m2c is not a rotation matrix", f"{f}.cam_R_m2c")
        return
    tz, tn = t.T_m2c[2, 3], np.linalg.norm(t.T_m2c[:3, 3])
    if tz <= 0:
        report.error(gt_file, f"the {name} is behind the camera (t_z = {tz * 1000:.4g} mm)", f"{f}.cam_t_m2c")
        return
    if tn < 0.5 * mesh.diameter:
        report.error(
            gt_file,
            f"translation |t| = {tn * 1000:.4g} mm is less than half the {name}'s diameter "
            f"({mesh.diameter * 1000:.1f} mm): cam_t_m2c looks like metres where BOP expects millimetres",
            f"{f}.cam_t_m2c",
        )
        return
    mask, visib = sample.masks[gt_id], sample.masks_visib[gt_id]
    mfile = sdir / "mask" / mask_name(lab.im_id, gt_id)
    sil = rasterize_silhouette(lab.camera.K, t.T_m2c, mesh.vertices, mesh.faces, lab.camera.width, lab.camera.height)
    iou = mask_iou(sil, mask)
    report.ious.append(iou)
    if iou < cfg.min_iou:
        report.error(
            mfile,
            f"the {name}'s model reprojected with the stored pose and K covers {int(sil.sum())} px, the mask "
            f"{int(mask.sum())} px, IoU {iou:.3f} < {cfg.min_iou}: wrong K, pose or units?",
        )
    outside = int((visib & ~mask).sum())
    if outside > max(5, 0.01 * visib.sum()):
        report.error(sdir / "mask_visib" / mask_name(lab.im_id, gt_id), f"{outside} visible pixels lie outside the full mask")
    _check_info(t, visib, sdir, f, report)
    _check_keypoints(ds, lab, t, name, sdir, f, report, cfg)
    _check_depth(sample, t, visib, sdir, name, report)


def _check_info(t: TargetLabel, visib: np.ndarray, sdir: Path, f: str, report: CheckReport) -> None:
    if t.px_count_all == 0 and t.px_count_visib == 0 and t.bbox_obj == (-1, -1, -1, -1):
        return  # no scene_gt_info for this target
    info_file = sdir / "scene_gt_info.json"
    if t.px_count_visib != int(visib.sum()):
        report.error(info_file, f"px_count_visib is {t.px_count_visib} but mask_visib has {int(visib.sum())} px", f"{f}.px_count_visib")
    if t.px_count_all > 0 and abs(t.visib_fract - t.px_count_visib / t.px_count_all) > 1e-3:
        report.error(info_file, f"visib_fract {t.visib_fract:.4f} != px_count_visib / px_count_all", f"{f}.visib_fract")


def _check_keypoints(ds, lab: ImageLabel, t: TargetLabel, name: str, sdir: Path, f: str, report: CheckReport, cfg: CheckConfig) -> None:
    if t.keypoints_2d is None:
        return
    pv_file = sdir / "scene_pvbench.json"
    field_ = f"{lab.im_id}.targets[{f.split('[')[1]}.keypoints_2d"
    n = len(t.keypoints_2d)
    if n < 2:
        report.error(pv_file, f"{n} keypoints stored; expected the centre plus the FPS keypoints", field_)
        return
    ref = project_points(lab.camera.K, t.T_m2c, ds.models.keypoints(t.obj_id, n - 1))
    err = float(np.abs(ref - t.keypoints_2d).max())
    report.kp_errors.append(err)
    if err <= cfg.kp_tol:
        return
    matches = []
    for other in ds.models.infos:
        if other != t.obj_id:
            alt = project_points(lab.camera.K, t.T_m2c, ds.models.keypoints(other, n - 1))
            if np.abs(alt - t.keypoints_2d).max() <= cfg.kp_tol:
                matches.append(ds.models.info(other).name)
    hint = f"; they match the keypoints of {', '.join(matches)}" if matches else ""
    report.error(
        pv_file,
        f"stored 2D keypoints of the {name} differ from the reprojection of its 3D keypoints by up to {err:.3g} px{hint}",
        field_,
    )


def _check_depth(sample: Sample, t: TargetLabel, visib: np.ndarray, sdir: Path, name: str, report: CheckReport) -> None:
    depth = sample.depth_m()
    if depth is None:
        return
    vals = depth[visib & (depth > 0)]
    if len(vals) < 20:
        return
    med, tz = float(np.median(vals)), float(t.T_m2c[2, 3])
    if not 0.5 <= med / tz <= 2.0:
        report.error(
            sdir / "depth" / f"{sample.label.im_id:06d}.png",
            f"median depth on the visible {name} is {med * 1000:.1f} mm but its pose puts it at {tz * 1000:.1f} mm: "
            f"wrong depth_scale ({sample.label.depth_scale})?",
        )
