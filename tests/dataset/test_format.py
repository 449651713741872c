"""Dataset writer / reader: exact round trip, atomic writes, errors naming file and field."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pvbench.dataset import BopDataset, SceneWriter
from pvbench.dataset.atomic import atomic_write_bytes, is_temporary, remove_stale_temporaries
from pvbench.dataset.jsonio import Millimetres, dumps, mm_to_m
from pvbench.dataset.manifest import config_hash, manifest_hash, read_manifest
from pvbench.errors import DatasetError
from pvbench.dataset.synthetic import make_dataset


@pytest.fixture()
def dataset(tmp_path, models):
    samples = make_dataset(tmp_path / "ds", models, [9, 6], n_images=3, seed=7)
    return tmp_path / "ds", samples


def test_write_read_round_trips_every_field_exactly(dataset):
    root, samples = dataset
    ds = BopDataset(root, "train")
    assert len(ds) == len(samples)
    for written, lab in zip(samples, ds.labels):
        w = written.label
        assert (lab.split, lab.scene_id, lab.im_id) == (w.split, w.scene_id, w.im_id)
        assert lab.camera == w.camera
        assert lab.depth_scale == w.depth_scale
        assert lab.environment == w.environment and lab.seed == w.seed and lab.extra == w.extra
        assert len(lab.targets) == len(w.targets)
        for a, b in zip(lab.targets, w.targets):
            assert a.obj_id == b.obj_id
            assert np.array_equal(a.T_m2c, b.T_m2c), "pose must round-trip bit for bit (mm <-> m)"
            assert tuple(a.bbox_obj) == tuple(b.bbox_obj) and tuple(a.bbox_visib) == tuple(b.bbox_visib)
            assert (a.px_count_all, a.px_count_valid, a.px_count_visib) == (b.px_count_all, b.px_count_valid, b.px_count_visib)
            assert a.visib_fract == b.visib_fract
            assert np.array_equal(a.keypoints_2d, b.keypoints_2d)
            assert a.occlusion_requested == b.occlusion_requested and a.occlusion_measured == b.occlusion_measured
        s = ds.load(lab)
        assert np.array_equal(s.rgb, written.rgb) and np.array_equal(s.depth, written.depth)
        for m1, m2 in zip(s.masks + s.masks_visib, written.masks + written.masks_visib):
            assert m1.dtype == bool and np.array_equal(m1, m2)
    # models: keypoints and info survive the round trip
    for obj_id in (6, 9):
        from pvbench.dataset.models import open_models

        ref = open_models()
        assert np.array_equal(ds.models.keypoints(obj_id), ref.keypoints(obj_id))
        assert ds.models.info(obj_id).diameter == ref.info(obj_id).diameter


def test_millimetre_conversion_is_exact_for_awkward_values():
    rng = np.random.default_rng(0)
    values = list(rng.uniform(-3, 3, 2000)) + [0.1, 1e-5, 123.456789, -0.0, 5e-324, 1.7976931348623157e308 / 1e4]
    for v in values:
        text = Millimetres(v).to_json()
        from decimal import Decimal

        assert mm_to_m(Decimal(text), None, "x") == v


def test_rewriting_records_gives_identical_bytes(dataset):
    root, _ = dataset
    sdir = root / "train" / "000000"
    before = {p.name: p.read_bytes() for p in sdir.glob("*.json")}
    w = SceneWriter(root, "train", 0)  # loads existing records, as a resumed run does
    assert w.image_ids() == {0, 1, 2}
    w.flush()
    assert {p.name: p.read_bytes() for p in sdir.glob("*.json")} == before


def test_manifest(dataset):
    root, _ = dataset
    m = read_manifest(root)
    assert m["seed"] == 7 and m["format_version"] == 1 and m["config_hash"] == config_hash(m["config"])
    assert "numpy" in m["libraries"]
    assert len(manifest_hash(root)) == 16


def test_atomic_write_leaves_no_partial_file(tmp_path, monkeypatch):
    target = tmp_path / "a" / "f.bin"
    atomic_write_bytes(target, b"old")

    class Boom(Exception):
        pass

    import pvbench.dataset.atomic as atomic

    def failing_replace(src, dst):
        raise Boom()

    monkeypatch.setattr(atomic.os, "replace", failing_replace)
    with pytest.raises(Boom):
        atomic_write_bytes(target, b"new contents")
    monkeypatch.undo()
    assert target.read_bytes() == b"old"
    assert [p.name for p in target.parent.iterdir()] == ["f.bin"]
    stray = target.parent / ".f.bin.tmp-1-2"
    stray.write_bytes(b"half")
    assert is_temporary(stray) and not is_temporary(target)
    assert remove_stale_temporaries(tmp_path) == 1 and target.exists()


def test_missing_file_is_named(dataset):
    root, _ = dataset
    (root / "train" / "000000" / "scene_camera.json").unlink()
    with pytest.raises(DatasetError, match=r"scene_camera\.json: file not found"):
        BopDataset(root, "train")


def test_missing_mask_is_named(dataset):
    root, _ = dataset
    victim = root / "train" / "000000" / "mask_visib" / "000001_000001.png"
    victim.unlink()
    ds = BopDataset(root, "train")
    ds.load(0)
    with pytest.raises(DatasetError, match=r"000001_000001\.png: mask file not found"):
        ds.load(1)


def test_truncated_png_is_named(dataset):
    root, _ = dataset
    victim = root / "train" / "000000" / "rgb" / "000002.png"
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])
    ds = BopDataset(root, "train")
    with pytest.raises(DatasetError, match=r"rgb/000002\.png: rgb PNG is truncated"):
        ds.load(2)
    victim.write_bytes(data[:-12] + b"\0" * 12)  # IEND gone
    with pytest.raises(DatasetError, match=r"000002\.png"):
        ds.load(2)


def test_malformed_json_is_named_with_position(dataset):
    root, _ = dataset
    p = root / "train" / "000000" / "scene_gt.json"
    p.write_text(p.read_text()[:-10])
    with pytest.raises(DatasetError, match=r"scene_gt\.json: malformed JSON at line \d+ column \d+"):
        BopDataset(root, "train")


@pytest.mark.parametrize(
    "edit, field",
    [
        (lambda gt: gt["1"][0].update(cam_t_m2c=[1.0, 2.0]), r"field '1\[0\]\.cam_t_m2c': expected a list of 3 numbers, got 2 values"),
        (lambda gt: gt["0"][1].pop("obj_id"), r"field '0\[1\]\.obj_id': missing"),
        (lambda gt: gt["2"][0].update(cam_R_m2c=["a"] * 9), r"field '2\[0\]\.cam_R_m2c\[0\]': expected a number"),
        (lambda gt: gt["2"][0].update(obj_id=6.5), r"field '2\[0\]\.obj_id': expected an integer"),
    ],
)
def test_malformed_fields_are_named(dataset, edit, field):
    root, _ = dataset
    p = root / "train" / "000000" / "scene_gt.json"
    gt = json.loads(p.read_text())
    edit(gt)
    p.write_text(json.dumps(gt))
    with pytest.raises(DatasetError, match=field):
        BopDataset(root, "train")


def test_inconsistent_scene_files(dataset):
    root, _ = dataset
    p = root / "train" / "000000" / "scene_gt_info.json"
    info = json.loads(p.read_text())
    info["1"] = info["1"][:1]
    p.write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"scene_gt_info\.json: field '1': expected 2 entries"):
        BopDataset(root, "train")


def test_plain_bop_dataset_without_pvbench_files(dataset):
    root, samples = dataset
    for name in ("scene_pvbench.json",):
        (root / "train" / "000000" / name).unlink()
    (root / "pvbench_manifest.json").unlink()
    (root / "models" / "pvbench_models.json").unlink()
    (root / "camera.json").unlink()
    ds = BopDataset(root)  # the only split
    assert ds.manifest is None and ds.split == "train"
    lab = ds.labels[0]
    assert lab.targets[0].keypoints_2d is None and lab.seed is None
    assert (lab.camera.width, lab.camera.height) == (640, 480)
    assert ds.models.info(9).name == "duck"  # LINEMOD's name for id 9
    # keypoints computed from the model agree with what pvbench stored
    np.testing.assert_allclose(ds.keypoints_2d(lab, 0), samples[0].label.targets[0].keypoints_2d, atol=1e-9)


def test_unknown_split_and_missing_root(tmp_path, dataset):
    root, _ = dataset
    with pytest.raises(DatasetError, match="split 'test' not found; the dataset has: train"):
        BopDataset(root, "test")
    with pytest.raises(DatasetError, match="dataset folder not found"):
        BopDataset(tmp_path / "nope")


def test_json_layout_is_one_line_per_image():
    text = dumps({"0": [{"a": 1.5}], "1": []})
    assert text == '{\n  "0": [{"a": 1.5}],\n  "1": []\n}\n'
    with pytest.raises(ValueError):
        dumps({"x": float("nan")})
