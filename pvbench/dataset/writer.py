"""Writing datasets in BOP format plus pvbench's own files.

Image files are written as soon as a sample is added; the scene's JSON files
(``scene_gt.json``, ``scene_camera.json``, ``scene_gt_info.json``,
``scene_pvbench.json``) on :meth:`SceneWriter.flush`, atomically and sorted by
image id, so the bytes do not depend on the order in which images were added.
An image counts as written only once its JSON records are on disk: a run killed
between the two leaves image files that a resumed run overwrites with identical
bytes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pvbench.dataset import images
from pvbench.dataset.atomic import atomic_write_bytes
from pvbench.dataset.jsonio import mm, read_json, write_json
from pvbench.dataset.labels import ImageLabel, Sample, TargetLabel, mask_name, scene_dir
from pvbench.geometry.camera import Camera
from pvbench.geometry.raster import mask_bbox

SCENE_FILES = ("scene_gt.json", "scene_camera.json", "scene_gt_info.json", "scene_pvbench.json")


def gt_info(
    mask: np.ndarray, mask_visib: np.ndarray, depth: np.ndarray | None = None, px_count_all: int | None = None
) -> dict:
    """BOP ``scene_gt_info`` fields from a target's masks.

    Args:
        mask: (H, W) bool full mask inside the image.
        mask_visib: (H, W) bool visible mask.
        depth: (H, W) raw depth (0 = invalid), or None (every pixel valid).
        px_count_all: pixels of the whole projection including beyond the image
            border (BOP counts truncation as occlusion); defaults to
            ``mask.sum()`` when the renderer cannot see past the border.
    """
    n_all = int(mask.sum()) if px_count_all is None else int(px_count_all)
    valid = mask if depth is None else mask & (depth > 0)
    n_visib = int(mask_visib.sum())
    return {
        "bbox_obj": mask_bbox(mask),
        "bbox_visib": mask_bbox(mask_visib),
        "px_count_all": n_all,
        "px_count_valid": int(valid.sum()),
        "px_count_visib": n_visib,
        "visib_fract": float(n_visib / n_all) if n_all > 0 else 0.0,
    }


def write_camera_json(root: str | Path, camera: Camera, depth_scale: float) -> None:
    """BOP's dataset-level ``camera.json``."""
    write_json(
        Path(root) / "camera.json",
        {
            "cx": camera.cx, "cy": camera.cy, "fx": camera.fx, "fy": camera.fy,
            "width": camera.width, "height": camera.height, "depth_scale": float(depth_scale),
        },
    )


def encode_sample_files(sample: Sample) -> list[tuple[str, bytes]]:
    """A sample's image files (rgb, depth, masks) as ``(path relative to the dataset root, PNG bytes)``.

    The bytes :func:`write_sample_files` writes; a worker that cannot reach the
    output folder (a Ray task on another node) returns these to the process that can.
    """
    lab = sample.label
    if len(sample.masks) != len(lab.targets) or len(sample.masks_visib) != len(lab.targets):
        raise ValueError(f"image {lab.im_id}: {len(lab.targets)} targets but {len(sample.masks)} masks")
    d = scene_dir(Path("."), lab.split, lab.scene_id)
    files = [((d / "rgb" / f"{lab.im_id:06d}.png").as_posix(), images.encode_rgb(sample.rgb))]
    if sample.depth is not None:
        files.append(((d / "depth" / f"{lab.im_id:06d}.png").as_posix(), images.encode_depth(sample.depth)))
    for gt_id, (m, mv) in enumerate(zip(sample.masks, sample.masks_visib)):
        files.append(((d / "mask" / mask_name(lab.im_id, gt_id)).as_posix(), images.encode_mask(m)))
        files.append(((d / "mask_visib" / mask_name(lab.im_id, gt_id)).as_posix(), images.encode_mask(mv)))
    return files


def write_encoded_files(root: str | Path, files: list[tuple[str, bytes]]) -> None:
    """Write :func:`encode_sample_files`' output under ``root``, each file atomically."""
    root = Path(root)
    for rel, data in files:
        if Path(rel).is_absolute() or ".." in Path(rel).parts:
            raise ValueError(f"sample file path {rel!r} is not inside the dataset")
        atomic_write_bytes(root / rel, data)


def write_sample_files(root: str | Path, sample: Sample) -> None:
    """Write a sample's image files (rgb, depth, masks) atomically; no JSON records.

    Used by render workers; the process that owns the scene writes the records.
    """
    write_encoded_files(root, encode_sample_files(sample))


class SceneWriter:
    """Writes the images of one scene and keeps its JSON records.

    Existing records of the scene are kept (so a resumed run appends); an
    ``add`` of an existing image id replaces its record.
    """

    def __init__(self, root: str | Path, split: str, scene_id: int):
        self.root = Path(root)
        self.split = split
        self.scene_id = int(scene_id)
        self.dir = scene_dir(self.root, split, scene_id)
        self.records: dict[str, dict[int, object]] = {name: {} for name in SCENE_FILES}
        self._load_existing()

    def _load_existing(self) -> None:
        for name in SCENE_FILES:
            path = self.dir / name
            if path.exists():
                raw = read_json(path)
                if isinstance(raw, dict):
                    self.records[name] = {int(k): v for k, v in raw.items()}

    def image_ids(self) -> set[int]:
        """Ids of images whose records are complete in every scene file."""
        ids = set(self.records["scene_gt.json"])
        for name in SCENE_FILES[1:]:
            ids &= set(self.records[name])
        return ids

    def add(self, sample: Sample) -> None:
        """Write the sample's images now; its records on the next :meth:`flush`."""
        write_sample_files(self.root, sample)
        self.add_records(sample.label)

    def add_records(self, lab: ImageLabel) -> None:
        """Record a label whose image files are already on disk."""
        i = lab.im_id
        self.records["scene_gt.json"][i] = [_gt_record(t) for t in lab.targets]
        self.records["scene_camera.json"][i] = {"cam_K": lab.camera.K.reshape(9), "depth_scale": float(lab.depth_scale)}
        self.records["scene_gt_info.json"][i] = [_info_record(t) for t in lab.targets]
        self.records["scene_pvbench.json"][i] = _pvbench_record(lab)

    def flush(self) -> None:
        """Write the four scene JSON files atomically, sorted by image id."""
        for name in SCENE_FILES:
            recs = self.records[name]
            write_json(self.dir / name, {str(k): recs[k] for k in sorted(recs)})


def _gt_record(t: TargetLabel) -> dict:
    T = np.asarray(t.T_m2c, dtype=np.float64)
    return {"cam_R_m2c": T[:3, :3].reshape(9), "cam_t_m2c": mm(T[:3, 3]), "obj_id": int(t.obj_id)}


def _info_record(t: TargetLabel) -> dict:
    return {
        "bbox_obj": [int(v) for v in t.bbox_obj],
        "bbox_visib": [int(v) for v in t.bbox_visib],
        "px_count_all": int(t.px_count_all),
        "px_count_valid": int(t.px_count_valid),
        "px_count_visib": int(t.px_count_visib),
        "visib_fract": float(t.visib_fract),
    }


def _opt_float(x: float | None) -> float | None:
    return None if x is None else float(x)


def _pvbench_record(lab: ImageLabel) -> dict:
    return {
        "seed": None if lab.seed is None else int(lab.seed),
        "environment": lab.environment,
        "width": int(lab.camera.width),
        "height": int(lab.camera.height),
        "targets": [
            {
                "keypoints_2d": None if t.keypoints_2d is None else np.asarray(t.keypoints_2d, dtype=np.float64),
                "occlusion_requested": _opt_float(t.occlusion_requested),
                "occlusion_measured": _opt_float(t.occlusion_measured),
            }
            for t in lab.targets
        ],
        "extra": lab.extra,
    }
